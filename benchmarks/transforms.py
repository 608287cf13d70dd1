"""Cost of laa-rl's transforms on a foreign env, as ratios of the bare env's rate.

TorchRL's :class:`~torchrl.envs.custom.PendulumEnv` with ``th`` and ``thdot`` stacked into
one ``"observation"`` vector (a thin subclass, :class:`StackedPendulumEnv`) is the foreign
env. In one run, at each batch size, it measures env-steps/s of:

* ``bare``: the env alone;
* ``TransformedEnv, no transform``: TorchRL's wrapper around it with an empty ``Compose``
  (the floor of any transform);
* ``StepCounter + InitTracker``: TorchRL's own pair of stateful transforms (the yardstick);
* ``Network + Age``: ``NetworkTransform(0.1, 0.3)`` + ``AgeTransform`` on ``"observation"``;
* ``full linear stack``: ``laa_rl.envs.make_env`` on the linear vehicle (system, network,
  age, ``InitTracker``), the project's own stack;

each as ``random action from the spec`` + ``env.step_and_maybe_reset`` (the collectors'
step). Every config is timed in CPU time (``time.process_time``, one torch thread), in
rounds that visit the configs in turn, keeping each config's best round, so a shared
machine's load affects every config alike. Read the ratios, not the absolute rates.

    python benchmarks/transforms.py [--batch 1024 1] [--seconds 0.5] [--rounds 5]
        [--variants] [--profile CONFIG]

``--models`` times ``NetworkTransform`` alone on each network model of
:mod:`laa_rl.network.models` against the default FCFS queue in the same rounds, and prints
each model's cost per step over the FCFS queue's: of the whole step, and of the transform
alone (the step's cost minus that of ``TransformedEnv`` with no transform).

``--variants`` adds the pair with one option changed (diagnostics keys, the per-slot noisy
age, no noisy age, no finiteness check), to show what each costs, and a stand-in that
writes the pair's ten keys with one trivial op each (the floor of any transform pair
writing that many keys).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, Transform, TransformedEnv
from torchrl.envs.custom import PendulumEnv

from laa_rl import network as models
from laa_rl.envs import make_env
from laa_rl.transforms import AgeTransform, NetworkTransform

NETWORK = {"mode": "fixed", "p": 0.1, "q": 0.3}


class StackedPendulumEnv(PendulumEnv):
    """``PendulumEnv`` that also writes ``"observation" = [th, thdot]`` (float ``[*B, 2]``)."""

    def _make_spec(self, td_params: TensorDictBase) -> None:
        super()._make_spec(td_params)
        self.observation_spec["observation"] = Unbounded(shape=(2,), dtype=torch.float32)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        return self._stack(super()._reset(tensordict, **kwargs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._stack(PendulumEnv._step(tensordict))

    @staticmethod
    def _stack(td: TensorDictBase) -> TensorDictBase:
        return td.set("observation", torch.stack([td.get("th"), td.get("thdot")], -1))


class KeysOnly(Transform):
    """Writes ``names`` (float ``[*B, 2]``, ``observation + 1`` each) at reset and step: a
    transform's cost of its keys alone."""

    def __init__(self, names: list[str]) -> None:
        super().__init__(in_keys=["observation"], out_keys=names)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._step(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        observation = next_tensordict.get("observation")
        for name in self.out_keys:
            next_tensordict.set(name, observation + 1)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        for name in self.out_keys:
            observation_spec[name] = Unbounded(shape=(*observation_spec.shape, 2))
        return observation_spec


def pendulum(*transforms, wrap: bool = True) -> EnvBase:
    env = StackedPendulumEnv(seed=0)
    return TransformedEnv(env, Compose(*transforms)) if wrap else env


CONFIGS: dict[str, Callable[[], EnvBase]] = {
    "bare": lambda: pendulum(wrap=False),
    "TransformedEnv, no transform": pendulum,
    "StepCounter + InitTracker": lambda: pendulum(StepCounter(), InitTracker()),
    "Network + Age": lambda: pendulum(
        NetworkTransform(0.1, 0.3, in_keys=["observation"], seed=0),
        AgeTransform(in_keys=["observation"], seed=1),
    ),
    "full linear stack": None,  # built per batch: make_env is batch-locked
}
#: what single options cost (``--variants``): the pair with one option changed
VARIANTS: dict[str, Callable[[], EnvBase]] = {
    "pair, diagnostics on (+3 keys)": lambda: pendulum(
        NetworkTransform(0.1, 0.3, in_keys=["observation"], diagnostics=True, seed=0),
        AgeTransform(in_keys=["observation"], seed=1),
    ),
    "pair, noisy age per slot": lambda: pendulum(
        NetworkTransform(0.1, 0.3, in_keys=["observation"], seed=0),
        AgeTransform(in_keys=["observation"], noisy_age_model="per_slot", seed=1),
    ),
    "pair, no noisy age": lambda: pendulum(
        NetworkTransform(0.1, 0.3, in_keys=["observation"], seed=0),
        AgeTransform(in_keys=["observation"], noisy_age=False, seed=1),
    ),
    "pair, check_finite off": lambda: pendulum(
        NetworkTransform(0.1, 0.3, in_keys=["observation"], check_finite=False, seed=0),
        AgeTransform(in_keys=["observation"], seed=1),
    ),
    "ten keys, no work": lambda: pendulum(
        KeysOnly([f"network_{i}" for i in range(4)]), KeysOnly([f"age_{i}" for i in range(6)])
    ),
}


TRACES = Path(__file__).resolve().parents[1] / "examples" / "traces"
GILBERT_ELLIOTT = {"good_to_bad": 0.05, "bad_to_good": 0.3, "loss_good": 0.01, "loss_bad": 0.5}
#: ``--models``: NetworkTransform alone, on each network model (p = 0.1, q = 0.3)
MODEL_CONFIGS: dict[str, Callable[[], models.NetworkModel | None]] = {
    "fcfs (default)": lambda: None,
    "fcfs buffer=8": lambda: models.FCFS(buffer=8),
    "fcfs loss=0.1": lambda: models.FCFS(loss=0.1),
    "lcfs_preemptive": models.LCFSPreemptive,
    "blocking": models.Blocking,
    "replace + Gilbert-Elliott": lambda: models.Replace(gilbert_elliott=GILBERT_ELLIOTT),
    "random_delay geometric": models.RandomDelay,
    "random_delay pmf": lambda: models.RandomDelay(distribution="pmf", pmf=[0.5, 0.3, 0.2]),
    "fixed_delay [1, 5]": lambda: models.FixedDelay(delay=[1, 5]),
    "trace (link.csv)": lambda: models.PacketTrace(path=str(TRACES / "link.csv"), dt=0.1),
    "fcfs, opportunity trace": lambda: models.FCFS(
        service_trace=str(TRACES / "opportunities.txt"), dt=0.1
    ),
}


def network_only(name: str) -> EnvBase:
    model = MODEL_CONFIGS[name]()
    return pendulum(NetworkTransform(0.1, 0.3, in_keys=["observation"], seed=0, model=model))


def stepper(name: str, batch: int) -> Callable[[], None]:
    """One ``step_and_maybe_reset`` with a random action, on a warm env of ``batch`` envs."""
    if name == "full linear stack":
        env = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=batch, seed=0)
        td, rand_shape = env.reset(), ()
    else:
        # batch-unlocked: batch from the reset's params
        env = network_only(name) if name in MODEL_CONFIGS else {**CONFIGS, **VARIANTS}[name]()
        td, rand_shape = env.reset(PendulumEnv.gen_params(batch_size=[batch])), (batch,)
    spec = env.full_action_spec
    state = {"td": td}

    def step() -> None:
        td = state["td"]
        td.update(spec.rand(rand_shape))
        _, state["td"] = env.step_and_maybe_reset(td)

    for _ in range(20):
        step()
    return step


def cpu_rate(step: Callable[[], None], batch: int, seconds: float) -> float:
    """Env-steps/s (slots x envs per CPU second) of ``step`` over about ``seconds``."""
    n_steps, start = 0, time.process_time()
    while (elapsed := time.process_time() - start) < seconds:
        for _ in range(10):
            step()
        n_steps += 10
    return n_steps * batch / elapsed


def measure(batch: int, seconds: float, rounds: int, names: list[str]) -> dict[str, float]:
    """Best rate of each config over ``rounds`` interleaved rounds."""
    steppers = {name: stepper(name, batch) for name in names}
    best = dict.fromkeys(names, 0.0)
    for _ in range(rounds):
        for name, step in steppers.items():
            best[name] = max(best[name], cpu_rate(step, batch, seconds))
    return best


def profile(name: str, batch: int, steps: int = 300, top: int = 25) -> None:
    """cProfile of ``steps`` steps of one config, sorted by own time."""
    step = stepper(name, batch)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        step()
    prof.disable()
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 1])
    parser.add_argument("--seconds", type=float, default=0.5, help="CPU seconds per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--variants", action="store_true", help="also time single options")
    parser.add_argument("--models", action="store_true", help="time each network model")
    parser.add_argument("--profile", choices=[*CONFIGS, *VARIANTS], help="cProfile one config")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.profile:
        for batch in args.batch:
            profile(args.profile, batch)
        return
    if args.models:
        for batch in args.batch:
            compare_models(batch, args.seconds, args.rounds)
        return
    print(f"torch {torch.__version__}, 1 thread; env-steps/s (ratio to the bare env)")
    names = [*CONFIGS, *(VARIANTS if args.variants else [])]
    print("| batch | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for batch in args.batch:
        rates = measure(batch, args.seconds, args.rounds, names)
        bare = rates["bare"]
        cells = " | ".join(f"{rate:,.0f} ({rate / bare:.2f}x)" for rate in rates.values())
        print(f"| {batch} | {cells} |")


def compare_models(batch: int, seconds: float, rounds: int) -> None:
    """Each model's cost per step over the default FCFS queue's (module docstring)."""
    floor = "TransformedEnv, no transform"
    rates = measure(batch, seconds, rounds, [floor, *MODEL_CONFIGS])
    cost = {name: 1 / rate for name, rate in rates.items()}
    fcfs = "fcfs (default)"
    print(f"batch {batch}: cost per step / the FCFS queue's (whole step; transform alone)")
    print("| model | env-steps/s | step cost ratio | transform cost ratio |")
    print("|---|---|---|---|")
    for name in MODEL_CONFIGS:
        alone = (cost[name] - cost[floor]) / (cost[fcfs] - cost[floor])
        print(f"| {name} | {rates[name]:,.0f} | {cost[name] / cost[fcfs]:.2f} | {alone:.2f} |")


if __name__ == "__main__":
    main()
