"""Env-steps/s of the full laa-rl stack vs TorchRL's PendulumEnv and gymnasium's CartPole.

Every env runs the same loop: random controls from the action spec, then
``env.step_and_maybe_reset`` (the step path TorchRL's collectors use). The reference envs
are measured in the same run, so read the ratios, not the absolute numbers.

    python benchmarks/bench.py env [--batch 1 64 1024 16384] [--seconds 1.5] [--threads 1]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs.custom import PendulumEnv

from laa_rl.envs import make_env

STACK_NETWORK = {"mode": "fixed", "p": 0.1, "q": 0.3}


def _rate(step: Callable[[], None], batch: int, seconds: float) -> float:
    """Env-steps/s (slots x envs per second) of ``step``, after a short warm-up."""
    for _ in range(10):
        step()
    n_steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(10):
            step()
        n_steps += 10
    return n_steps * batch / elapsed


def _torchrl_stepper(env, td, rand_shape: tuple[int, ...] = ()) -> Callable[[], None]:
    """``rand_shape`` is the batch the action spec lacks (PendulumEnv is batch-unlocked)."""
    state = {"td": td}
    spec = env.full_action_spec

    def step() -> None:
        td = state["td"]
        td.update(spec.rand(rand_shape))
        _, state["td"] = env.step_and_maybe_reset(td)

    return step


def stack_stepper(system: str, batch: int) -> Callable[[], None]:
    env = make_env({"name": system}, STACK_NETWORK, num_envs=batch, seed=0)
    return _torchrl_stepper(env, env.reset())


def pendulum_stepper(batch: int) -> Callable[[], None]:
    env = PendulumEnv(seed=0)
    td = env.reset(env.gen_params(batch_size=[batch]))
    return _torchrl_stepper(env, td, rand_shape=(batch,))


def gym_cartpole_stepper(batch: int) -> Callable[[], None]:
    env = gym.make_vec("CartPole-v1", num_envs=batch, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step() -> None:
        env.step(rng.integers(0, 2, size=batch))

    return step


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024, 16384])
    parser.add_argument("--seconds", type=float, default=1.5, help="timed seconds per cell")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's). On a shared machine use 1: ops on more "
        "than 32768 elements go multi-threaded and stall when another process holds a core",
    )
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    columns = {
        "stack linear": lambda b: stack_stepper("linear_vehicle", b),
        "stack cartpole": lambda b: stack_stepper("cartpole", b),
        "torchrl Pendulum": pendulum_stepper,
        "gym CartPole vec": gym_cartpole_stepper,
    }
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}; env-steps/s")
    print("| batch | " + " | ".join(columns) + " | linear / Pendulum |")
    print("|---" * (len(columns) + 2) + "|")
    for batch in args.batch:
        rates = {name: _rate(make(batch), batch, args.seconds) for name, make in columns.items()}
        ratio = rates["stack linear"] / rates["torchrl Pendulum"]
        cells = " | ".join(f"{rate:,.0f}" for rate in rates.values())
        print(f"| {batch} | {cells} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
