"""Where one env step of the full laa-rl stack spends its time (a diagnostic, not a test).

Times each layer of ``env.step_and_maybe_reset`` on the same warm tensordicts, in
microseconds per step, next to TorchRL's ``PendulumEnv`` measured in the same run:

* ``action rand``: the benchmark's random controls (``full_action_spec.rand()``);
* ``system._step``: the base env alone;
* one row per transform ``_step`` (``NetworkTransform``, ``AgeTransform``, ``InitTracker``);
* ``TransformedEnv.step``: the above plus TorchRL's step plumbing (inverse transforms,
  ``_complete_done``, ``_step_proc_data``);
* ``step_mdp + maybe_reset``: the rest of ``step_and_maybe_reset``.

    python benchmarks/bench.py profile [--batch 1024 16384] [--system linear_vehicle]
        [--steps 200] [--threads 1] [--cprofile]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from collections.abc import Callable

import torch
from torchrl.envs.custom import PendulumEnv

from laa_rl.envs import make_env

NETWORK = {"mode": "fixed", "p": 0.1, "q": 0.3}


def _us(fn: Callable[[], object], steps: int) -> float:
    """Best-of-5 CPU microseconds per call of ``fn`` over ``steps`` calls (after warm-up).

    Process CPU time, not wall time: on a shared machine it leaves out the time the
    process waits for a core (run with ``--threads 1`` so it is also one core's time).
    """
    for _ in range(10):
        fn()
    runs = []
    for _ in range(5):
        start = time.process_time()
        for _ in range(steps):
            fn()
        runs.append((time.process_time() - start) / steps * 1e6)
    return min(runs)


def breakdown(system: str, batch: int, steps: int) -> dict[str, float]:
    """Microseconds per step of each layer of the stack (see the module docstring)."""
    env = make_env({"name": system}, NETWORK, num_envs=batch, seed=0)
    spec = env.full_action_spec
    state = {"td": env.reset()}

    def full() -> None:
        td = state["td"]
        td.update(spec.rand())
        _, state["td"] = env.step_and_maybe_reset(td)

    rows = {"full step_and_maybe_reset": _us(full, steps)}
    td = state["td"]
    td.update(spec.rand())
    rows["action rand"] = _us(spec.rand, steps)
    rows["system._step"] = _us(lambda: env.base_env._step(td), steps)
    nxt = env.base_env._step(td)
    for transform in env.transform:
        # each transform sees what the previous ones wrote (its inputs)
        rows[f"{type(transform).__name__}._step"] = _us(
            lambda t=transform, seen=nxt: t._step(td, seen.copy()), steps
        )
        nxt = transform._step(td, nxt)
    rows["TransformedEnv.step"] = _us(lambda: env.step(td.exclude("next")), steps)
    stepped = env.step(td.exclude("next"))
    rows["step_mdp + maybe_reset"] = _us(lambda: env.maybe_reset(env._step_mdp(stepped)), steps)
    return rows


def pendulum_us(batch: int, steps: int) -> float:
    """Microseconds per ``step_and_maybe_reset`` of TorchRL's ``PendulumEnv``."""
    env = PendulumEnv(seed=0)
    spec = env.full_action_spec
    state = {"td": env.reset(env.gen_params(batch_size=[batch]))}

    def full() -> None:
        td = state["td"]
        td.update(spec.rand((batch,)))
        _, state["td"] = env.step_and_maybe_reset(td)

    return _us(full, steps)


def profile(system: str, batch: int, steps: int, top: int = 30) -> None:
    """cProfile of ``steps`` full steps, sorted by own time."""
    env = make_env({"name": system}, NETWORK, num_envs=batch, seed=0)
    spec = env.full_action_spec
    td = env.reset()
    for _ in range(10):
        td.update(spec.rand())
        _, td = env.step_and_maybe_reset(td)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        td.update(spec.rand())
        _, td = env.step_and_maybe_reset(td)
    prof.disable()
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 16384])
    parser.add_argument("--system", default="linear_vehicle")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--cprofile", action="store_true", help="also print a cProfile")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for batch in args.batch:
        rows = breakdown(args.system, batch, args.steps)
        pendulum = pendulum_us(batch, args.steps)
        print(f"\n{args.system}, batch {batch}: us/step (Pendulum full step: {pendulum:.0f})")
        for name, us in rows.items():
            print(f"  {name:<28} {us:8.0f}")
        if args.cprofile:
            profile(args.system, batch, args.steps)


if __name__ == "__main__":
    main()
