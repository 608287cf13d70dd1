"""Copy a multirun's small files into ``outputs/reference/runs/<experiment>/<setting>/``.

    python scripts/collect_runs.py [multirun/reference] [outputs/reference/runs]

Each run keeps ``metrics.json``, ``checkpoint.pt`` (weights + optimizer; train with
``train.save_buffer=false`` so it carries no replay buffer) and ``.hydra/``; the folder name
is the run's sweep overrides (network, pq, estimator), without the budget ones.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import yaml

BUDGET_PREFIXES = ("+experiment", "train", "eval", "hydra", "system")


def collect(src: Path, dst: Path) -> list[Path]:
    written = []
    for metrics in sorted(src.glob("*/*/metrics.json")):
        run = metrics.parent
        overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
        system = next((o.split("=", 1)[1] for o in overrides if o.startswith("system=")), "")
        keep = [o for o in overrides if not o.startswith(BUDGET_PREFIXES)]
        name = "_".join(o.replace("=", "-").lstrip("+").replace("/", "-") for o in keep)
        out = dst / run.parent.name / "_".join(filter(None, [system, name or "default"]))
        out.mkdir(parents=True, exist_ok=True)
        for file in ("metrics.json", "checkpoint.pt"):
            shutil.copy2(run / file, out / file)
        shutil.copytree(run / ".hydra", out / ".hydra", dirs_exist_ok=True)
        written.append(out)
    return written


if __name__ == "__main__":
    src = Path(sys.argv[1] if len(sys.argv) > 1 else "multirun/reference")
    dst = Path(sys.argv[2] if len(sys.argv) > 2 else "outputs/reference/runs")
    for path in collect(src, dst):
        print(path)
