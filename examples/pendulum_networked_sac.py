"""SAC on Pendulum-v1 when the observations arrive over a network (laa-rl's transforms).

Three agents learn the swing-up with TorchRL's ``SACLoss``, a ``Collector`` and a
``TensorDictReplayBuffer`` (as in TorchRL's ``sota-implementations/sac``), and differ only
in what their actor (the policy) sees:

* ``undelayed``: the observation ``(cos theta, sin theta, theta_dot)`` of this slot;
* ``delayed``: the last observation received through a FCFS Geo/Geo/1 network
  (``NetworkTransform``: a packet per slot w.p. ``p``, served w.p. ``q``), held between
  packets (``AgeTransform``'s ``received_measurement``), and the last ``history`` actions
  taken (``LastAction`` + ``CatFrames``);
* ``delayed + age``: the same, plus the age of the received observation (in slots).

The torque is applied at once; only the observation travels. A delayed observation alone
is not a state: what the pendulum does now depends on the torques applied since that
observation was taken, so the delayed agents see the last actions (the last ``age``
entries of ``past_actions`` came after the observation). The critics are used only in
training, in simulation, so they also read the true observation (an asymmetric
actor-critic): without it, the value of a stale observation was what the delayed agents
could not learn, and neither learned the swing-up at this budget. The actor, the policy
a networked controller runs, reads only what arrived. Each agent is evaluated with its
deterministic policy on its own evaluation env (other seeds); the mean returns are printed
(higher is better; a random policy scores about -1200, a good swing-up about -150).

    python examples/pendulum_networked_sac.py [--frames 6000] [--p 0.5] [--q 0.7] [--seeds 0 1]
    python examples/pendulum_networked_sac.py --tiny   # a smoke run of a few seconds

The returns measured at the default budget, per seed, and what each design choice gave are
in ``examples/README.md``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace

import torch
import tqdm
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import CatFrames, Compose, EnvBase, GymEnv, InitTracker, LastAction, RewardSum
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

from laa_rl.envs import NetworkedEnv
from laa_rl.network import average_age
from laa_rl.transforms import AgeTransform, NetworkTransform

#: agent name -> the keys its actor reads (the critics also read the true "observation")
AGENT_INPUTS = {
    "undelayed": ["observation"],
    "delayed": ["received_measurement", "past_actions"],
    "delayed + age": ["received_measurement", "past_actions", "age"],
}


@dataclass
class Budget:
    """How much each agent trains, how, and how it is evaluated."""

    frames: int = 6_000
    init_random_frames: int = 1_000
    frames_per_batch: int = 200
    utd_ratio: float = 1.0  # gradient updates per frame collected
    batch_size: int = 128
    hidden: int = 64
    lr: float = 1e-3
    history: int = 8  # actions the delayed agents see (the age exceeds 8 in ~1% of slots)
    eval_episodes: int = 5
    eval_steps: int = 200  # a whole Pendulum-v1 episode


TINY = Budget(200, 100, 100, 0.04, 32, 16, history=4, eval_episodes=1, eval_steps=20)


# ----------------------------------------------------------------------------- factories
def make_env(p: float, q: float, history: int) -> NetworkedEnv:
    """``Pendulum-v1`` behind the network and the age layer, plus the last ``history``
    actions taken (``"past_actions"``, the newest last, zeros before the episode)."""
    return NetworkedEnv(
        GymEnv("Pendulum-v1"),
        Compose(
            NetworkTransform(p, q, in_keys=["observation"]),
            AgeTransform(in_keys=["observation"], noisy_age=False),
            LastAction(),
            CatFrames(history, -1, in_keys=["last_action"], out_keys=["past_actions"]),
            InitTracker(),
            RewardSum(),
        ),
    )


class AgentNet(nn.Module):
    """An MLP over the concatenated inputs; an age input (last, ``[..., 2]``) enters as
    ``log1p`` of its state group's age, in slots."""

    def __init__(self, with_age: bool, hidden: int, out_features: int, head: nn.Module) -> None:
        super().__init__()
        self.with_age = with_age
        self.mlp = MLP(num_cells=[hidden, hidden], out_features=out_features)
        self.head = head

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.with_age:
            *inputs, age = inputs
            inputs = [*inputs, torch.log1p(age[..., :1])]
        return self.head(self.mlp(torch.cat(inputs, -1)))


def make_agent(env: EnvBase, in_keys: list[str], hidden: int) -> tuple[nn.Module, nn.Module]:
    """A tanh-Gaussian actor reading ``in_keys`` and a Q-value network reading the action,
    the true observation and ``in_keys``."""
    action_spec = env.action_spec_unbatched
    with_age = "age" in in_keys
    actor_net = AgentNet(with_age, hidden, 2 * action_spec.shape[-1], NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=in_keys, out_keys=["loc", "scale"]),
        spec=action_spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        default_interaction_type=InteractionType.RANDOM,
    )
    critic_keys = ["observation", *(key for key in in_keys if key != "observation")]
    qvalue = ValueOperator(
        AgentNet(with_age, hidden, 1, nn.Identity()), in_keys=["action", *critic_keys]
    )
    with torch.no_grad():  # initialise the lazy layers
        td = env.fake_tensordict()
        actor(td)
        qvalue(td)
    return actor, qvalue


# -------------------------------------------------------------------------- train / eval
def train(name: str, p: float, q: float, seed: int, budget: Budget) -> float:
    """Train one agent; return the mean return of its deterministic policy."""
    torch.manual_seed(seed)
    env, eval_env = make_env(p, q, budget.history), make_env(p, q, budget.history)
    env.set_seed(seed)
    eval_env.set_seed(seed + 1_000)
    actor, qvalue = make_agent(env, AGENT_INPUTS[name], budget.hidden)

    # Create the loss, the target updater and the optimizer
    loss_module = SACLoss(actor, qvalue, num_qvalue_nets=2, delay_qvalue=True)
    loss_module.make_value_estimator(gamma=0.99)
    target_updater = SoftUpdate(loss_module, eps=0.995)
    optimizer = group_optimizers(
        torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=budget.lr),
        torch.optim.Adam(loss_module.qvalue_network_params.flatten_keys().values(), lr=budget.lr),
        torch.optim.Adam([loss_module.log_alpha], lr=budget.lr),
    )

    # Create the collector and the replay buffer
    collector = Collector(
        env,
        actor,
        frames_per_batch=budget.frames_per_batch,
        total_frames=budget.frames,
        init_random_frames=budget.init_random_frames,
    )
    collector.set_seed(seed)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(budget.frames), batch_size=budget.batch_size
    )

    collected = 0
    updates_per_batch = max(1, round(budget.utd_ratio * budget.frames_per_batch))
    bar = tqdm.tqdm(total=budget.frames, desc=name, leave=False)
    for data in collector:
        buffer.extend(data.reshape(-1))
        collected += data.numel()
        bar.update(data.numel())
        if collected < budget.init_random_frames:
            continue
        for _ in range(updates_per_batch):
            losses = loss_module(buffer.sample())
            loss = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            target_updater.step()
    bar.close()
    collector.shutdown()
    return evaluate(eval_env, actor, budget)


def evaluate(env: EnvBase, actor: nn.Module, budget: Budget) -> float:
    """Mean return of the deterministic policy over ``budget.eval_episodes`` episodes."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(budget.eval_episodes):
            rollout = env.rollout(budget.eval_steps, actor, break_when_any_done=False)
            returns.append(float(rollout["next", "reward"].sum()))
    return sum(returns) / len(returns)


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Train and evaluate the three agents per seed; print and return their returns."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=Budget.frames, help="frames per agent")
    parser.add_argument("--p", type=float, default=0.5, help="packet generation probability")
    parser.add_argument("--q", type=float, default=0.7, help="service success probability")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--tiny", action="store_true", help="a few seconds' smoke run")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    budget = TINY if args.tiny else replace(Budget(), frames=args.frames)

    print(
        f"Pendulum-v1, observations over a FCFS Geo/Geo/1 network p={args.p}, q={args.q} "
        f"(mean age {average_age(args.p, args.q):.2f} slots); {budget.frames} frames per "
        f"agent, seeds {args.seeds}"
    )
    results = {}
    for name in AGENT_INPUTS:
        start = time.perf_counter()
        results[name] = [train(name, args.p, args.q, seed, budget) for seed in args.seeds]
        returns = " ".join(f"{r:7.1f}" for r in results[name])
        mean = sum(results[name]) / len(results[name])
        seconds = time.perf_counter() - start
        print(f"  {name:<14} mean return {mean:8.1f}   (per seed: {returns}; {seconds:.0f} s)")
    return results


if __name__ == "__main__":
    main()
