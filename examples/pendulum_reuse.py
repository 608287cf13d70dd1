"""Reuse laa-rl's network and age transforms on a plain TorchRL env: gymnasium's Pendulum.

The transforms take their keys as arguments, so any env works: here the packet is
Pendulum's ``"observation"`` ``(cos theta, sin theta, theta_dot)`` and the whole
observation is the "state" group (there is no control part in it).

    python examples/pendulum_reuse.py [--steps 20] [--p 0.3] [--q 0.5] [--seed 0]
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, GymEnv, InitTracker, TransformedEnv
from torchrl.envs.utils import RandomPolicy, check_env_specs

from laa_rl.network import average_age
from laa_rl.transforms import AgeTransform, NetworkTransform


def make_pendulum(p: float, q: float, seed: int) -> TransformedEnv:
    """``GymEnv("Pendulum-v1")`` behind a Geo/Geo/1 network and the age layer."""
    env = TransformedEnv(
        GymEnv("Pendulum-v1"),
        Compose(
            NetworkTransform(p, q, in_keys=["observation"], diagnostics=True, seed=seed),
            AgeTransform(in_keys=["observation"], seed=seed + 1),
            InitTracker(),
        ),
    )
    env.set_seed(seed)
    return env


def main(argv: list[str] | None = None) -> TensorDictBase:
    """Checks the specs, runs one rollout, prints the ages; returns the rollout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--p", type=float, default=0.3)
    parser.add_argument("--q", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    # Create the env and check its specs
    torch.manual_seed(args.seed)
    env = make_pendulum(args.p, args.q, args.seed)
    check_env_specs(env)

    # Roll out random torques
    rollout = env.rollout(args.steps, RandomPolicy(env.action_spec))
    nxt = rollout["next"]
    print(f"Pendulum-v1 behind a FCFS Geo/Geo/1 network, p={args.p}, q={args.q}")
    print(" slot  delivered  stamp  queue  age  noisy_age")
    for t in range(args.steps):
        print(
            f"{int(nxt['slot'][t]):5d}  {bool(nxt['delivered'][t])!s:>9}  "
            f"{int(nxt['delivered_stamp'][t]):5d}  {int(nxt['queue_length'][t]):5d}  "
            f"{float(nxt['age'][t, 0]):3.0f}  {float(nxt['noisy_age'][t, 0]):9.2f}"
        )
    mean_age = float(nxt["age"][:, 0].mean())
    print(
        f"mean age {mean_age:.2f} slots over {args.steps} slots; "
        f"long-run mean {average_age(args.p, args.q):.2f}"
    )
    return rollout


if __name__ == "__main__":
    main()
