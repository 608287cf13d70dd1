"""laa-rl benchmarks: ``python scripts/bench.py {env,filters,train} [options]``.

Each benchmark prints its table with a reference measured in the same run, so the numbers
read as ratios on whatever machine runs them (never as timed assertions in the tests):

* ``env``:     env-steps/s of the full stack vs TorchRL's ``PendulumEnv`` and gymnasium's
  vectorised CartPole, at batch 1, 64, 1024 and 16384;
* ``filters``: filter-steps/s of the batched KF / UKF vs a Python loop over filterpy;
* ``eval``:    wall time of one 200 x 40000 evaluation pass (LAA, hold, filters) vs the
  slot-by-slot path of the same evaluation;
* ``train``:   gradient updates/s and env-steps/s of the TorchRL training pipeline vs a
  plain PyTorch loop doing the same work.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

BENCHMARKS = {
    "env": "bench_env",
    "filters": "bench_filters",
    "eval": "bench_eval",
    "train": "bench_train",
}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in BENCHMARKS:
        names = ", ".join(BENCHMARKS)
        raise SystemExit(f"usage: bench.py {{{names}}} [options]  (got {argv[:1]})")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    module = importlib.import_module(BENCHMARKS[argv[0]])
    module.main(argv[1:])


if __name__ == "__main__":
    main()
