"""SAC on Pendulum-v1 when the observations arrive over a network (laa-rl's transforms).

Three agents learn the swing-up with TorchRL's ``SACLoss``, a ``Collector`` and a replay
buffer, and differ only in what their actor and critics see:

* ``undelayed``: the observation ``(cos theta, sin theta, theta_dot)`` of this slot;
* ``delayed``: the last observation received through a FCFS Geo/Geo/1 network
  (``NetworkTransform``: a packet per slot w.p. ``p``, served w.p. ``q``), held between
  packets (``AgeTransform``'s ``received_measurement``);
* ``delayed + age``: the same, plus its age (``log1p(age)``, in slots) as an extra input.

The torque is applied at once (only the observation travels). Each agent is evaluated
with its deterministic policy over a few episodes, and the returns are printed (higher is
better; a random policy scores about -1200, a good swing-up about -150 to -200).

    python examples/pendulum_networked_sac.py [--frames 6000] [--p 0.5] [--q 0.7] [--seed 0]
    python examples/pendulum_networked_sac.py --tiny   # a smoke run of a few seconds

The default budget is 6000 frames and 5000 updates per agent (``nice`` it on a shared
machine); the returns it measured are in ``benchmarks/README.md``. At that budget only the
undelayed agent learns the swing-up: the delayed ones, whose observation is no longer
Markov, need more frames (``--frames``).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch
import tqdm
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, EnvBase, GymEnv, InitTracker, RewardSum
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

from laa_rl.envs import NetworkedEnv
from laa_rl.network import average_age
from laa_rl.transforms import AgeTransform, NetworkTransform

#: agent name -> the keys its actor and critics read
AGENT_INPUTS = {
    "undelayed": ["observation"],
    "delayed": ["received_measurement"],
    "delayed + age": ["received_measurement", "age"],
}


@dataclass
class Budget:
    """How much each agent trains, and how it is evaluated."""

    frames: int = 6_000
    init_random_frames: int = 1_000
    frames_per_batch: int = 200
    updates_per_batch: int = 200
    batch_size: int = 128
    hidden: int = 64
    eval_episodes: int = 3
    eval_steps: int = 200


TINY = Budget(400, 200, 100, 4, 32, 16, 1, 20)


# ----------------------------------------------------------------------------- factories
def make_env(p: float, q: float) -> NetworkedEnv:
    """``Pendulum-v1`` behind the network and the age layer (``NetworkedEnv``: its
    ``set_seed`` reaches the transforms too)."""
    return NetworkedEnv(
        GymEnv("Pendulum-v1"),
        Compose(
            NetworkTransform(p, q, in_keys=["observation"]),
            AgeTransform(in_keys=["observation"], noisy_age=False),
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
    """A tanh-Gaussian actor and a Q-value network reading ``in_keys``."""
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
    qvalue = ValueOperator(
        AgentNet(with_age, hidden, 1, nn.Identity()), in_keys=["action", *in_keys]
    )
    with torch.no_grad():  # initialise the lazy layers
        td = env.fake_tensordict()
        actor(td)
        qvalue(td)
    return actor, qvalue


# -------------------------------------------------------------------------- train / eval
def train(name: str, p: float, q: float, seed: int, budget: Budget) -> float:
    """Train one agent; return its mean evaluation return."""
    torch.manual_seed(seed)
    env = make_env(p, q)
    env.set_seed(seed)
    actor, qvalue = make_agent(env, AGENT_INPUTS[name], budget.hidden)

    # Create the loss, the target updater and the optimizer
    loss_module = SACLoss(actor, qvalue, num_qvalue_nets=2, delay_qvalue=True)
    loss_module.make_value_estimator(gamma=0.99)
    target_updater = SoftUpdate(loss_module, eps=0.995)
    optimizer = group_optimizers(
        torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=1e-3),
        torch.optim.Adam(loss_module.qvalue_network_params.flatten_keys().values(), lr=1e-3),
        torch.optim.Adam([loss_module.log_alpha], lr=1e-3),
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
    bar = tqdm.tqdm(total=budget.frames, desc=name, leave=False)
    for data in collector:
        buffer.extend(data.reshape(-1))
        collected += data.numel()
        bar.update(data.numel())
        if collected < budget.init_random_frames:
            continue
        for _ in range(budget.updates_per_batch):
            losses = loss_module(buffer.sample())
            loss = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            target_updater.step()
    bar.close()
    collector.shutdown()
    return evaluate(env, actor, budget)


def evaluate(env: EnvBase, actor: nn.Module, budget: Budget) -> float:
    """Mean return of the deterministic policy over ``budget.eval_episodes`` episodes."""
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(budget.eval_episodes):
            rollout = env.rollout(budget.eval_steps, actor, break_when_any_done=False)
            returns.append(float(rollout["next", "reward"].sum()))
    return sum(returns) / len(returns)


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Train and evaluate the three agents; print and return their mean returns."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=Budget.frames, help="frames per agent")
    parser.add_argument("--p", type=float, default=0.5, help="packet generation probability")
    parser.add_argument("--q", type=float, default=0.7, help="service success probability")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tiny", action="store_true", help="a few seconds' smoke run")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    budget = TINY if args.tiny else Budget(frames=args.frames)

    print(
        f"Pendulum-v1, observations over a FCFS Geo/Geo/1 network p={args.p}, q={args.q} "
        f"(mean age {average_age(args.p, args.q):.1f} slots); {budget.frames} frames per agent"
    )
    results = {}
    for name in AGENT_INPUTS:
        start = time.perf_counter()
        results[name] = train(name, args.p, args.q, args.seed, budget)
        seconds = time.perf_counter() - start
        print(f"  {name:<14} mean return {results[name]:8.1f}   ({seconds:.0f} s)")
    return results


if __name__ == "__main__":
    main()
