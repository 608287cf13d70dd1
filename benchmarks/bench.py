"""laa-rl benchmarks: ``python benchmarks/bench.py {env,filters,eval,train,profile} [options]``.

Each benchmark prints its table with a reference measured in the same run, so the numbers
read as ratios on whatever machine runs them (never as timed assertions in the tests):

* ``env``:     env-steps/s of the full stack vs TorchRL's ``PendulumEnv`` and gymnasium's
  vectorised CartPole, at batch 1, 64, 1024 and 16384;
* ``filters``: filter-steps/s of the batched KF / UKF vs a Python loop over filterpy;
* ``eval``:    wall time of one 200 x 40000 evaluation pass (LAA, hold, filters) vs the
  slot-by-slot path of the same evaluation;
* ``train``:   gradient updates/s and env-steps/s of the TorchRL training pipeline vs a
  plain PyTorch loop doing the same work;
* ``profile``: where one env step of the stack spends its time, layer by layer, next to
  ``PendulumEnv``'s whole step (a diagnostic, ``benchmarks/profile_env.py``).

Each name runs the ``main(argv)`` of its script, ``benchmarks/bench_<name>.py`` (``profile``:
``benchmarks/profile_env.py``). The figures
measured on this project's machine are in ``benchmarks/README.md``.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

HERE = Path(__file__).resolve().parent
BENCHMARKS = {
    "env": "bench_env.py",
    "filters": "bench_filters.py",
    "eval": "bench_eval.py",
    "train": "bench_train.py",
    "ensemble": "bench_ensemble.py",
    "profile": "profile_env.py",
}


def load_benchmark(name: str) -> ModuleType:
    """The benchmark script ``name`` (a key of :data:`BENCHMARKS`) loaded as a module."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", HERE / BENCHMARKS[name])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in BENCHMARKS:
        names = ", ".join(BENCHMARKS)
        raise SystemExit(f"usage: bench.py {{{names}}} [options]  (got {argv[:1]})")
    load_benchmark(argv[0]).main(argv[1:])


if __name__ == "__main__":
    main()
