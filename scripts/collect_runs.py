"""Copy a multirun's small files into ``outputs/reference/runs/<experiment>/<setting>/`` and
index the models they hold in ``models.json`` beside ``runs/``.

    python scripts/collect_runs.py [multirun/reference] [outputs/reference/runs]
    python scripts/collect_runs.py multirun/unweighted outputs/reference/runs_unweighted \
        --metrics-only

Each run keeps ``metrics.json``, ``checkpoint.pt`` (weights + optimizer; train with
``train.save_buffer=false`` so it carries no replay buffer) and ``.hydra/config.yaml`` and
``overrides.yaml`` (not ``hydra.yaml``: machine paths), with the run's directory rewritten
as the collected one, relative to the repository; the folder name is the run's sweep
overrides (network, pq, estimator), without the budget ones.

``models.json`` lists every checkpoint under ``runs/`` (all systems, whatever multirun made
it) and the learning curves' long runs (``learning_curve/<run>/``): ``{"name", "system",
"network": {"mode": "fixed", "p", "q"} | {"mode": "varying"}, "use_age", "known_control",
"checkpoint"`` (relative to the repository root), ``"command"`` (the line that evaluates
it)``}``, read from each run's ``.hydra/config.yaml``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import yaml

BUDGET_PREFIXES = ("+experiment", "train", "eval", "hydra", "system")


def collect(src: Path, dst: Path, *, checkpoints: bool = True) -> list[Path]:
    """Copy every run of ``src/<experiment>/<job>/`` to ``dst/<experiment>/<setting>/``
    (``checkpoints=False``: its metrics and config only, for runs no user loads)."""
    written = []
    for metrics in sorted(src.glob("*/*/metrics.json")):
        run = metrics.parent
        overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
        system = next((o.split("=", 1)[1] for o in overrides if o.startswith("system=")), "")
        keep = [o for o in overrides if not o.startswith(BUDGET_PREFIXES)]
        name = "_".join(o.replace("=", "-").lstrip("+").replace("/", "-") for o in keep)
        out = dst / run.parent.name / "_".join(filter(None, [system, name or "default"]))
        out.mkdir(parents=True, exist_ok=True)
        (out / ".hydra").mkdir(exist_ok=True)
        if checkpoints:
            shutil.copy2(run / "checkpoint.pt", out / "checkpoint.pt")
        for file in ("metrics.json", ".hydra/config.yaml", ".hydra/overrides.yaml"):
            (out / file).write_text(relative_paths((run / file).read_text(), run, out))
        (out / ".hydra" / "hydra.yaml").unlink(missing_ok=True)  # machine paths only
        written.append(out)
    return written


def relative_paths(text: str, run: Path, out: Path) -> str:
    """``text`` with the run's absolute directory replaced by the collected one, relative to
    the repository root (the reference names no machine path)."""
    root = Path(__file__).resolve().parents[1]
    collected = out.resolve().relative_to(root).as_posix()
    return text.replace(str(run.resolve()), collected)


def model_entry(run: Path, root: Path) -> dict:
    """The ``models.json`` entry of one collected run directory."""
    cfg = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
    network = cfg["network"]
    if network["mode"] == "fixed":
        network = {"mode": "fixed", "p": float(network["p"]), "q": float(network["q"])}
    else:
        network = {"mode": "varying"}
    checkpoint = (run / "checkpoint.pt").resolve().relative_to(root.resolve()).as_posix()
    return {
        "name": f"{run.parent.name}/{run.name}",
        "system": cfg["system"]["name"],
        "network": network,
        "use_age": bool(cfg["estimator"]["use_age"]),
        "known_control": bool(cfg["age"]["known_control"]),
        "checkpoint": checkpoint,
        "command": f"python3 scripts/run.py +experiment=evaluate checkpoint={checkpoint}",
    }


#: the checkpoints ``models.json`` lists, relative to the folder that holds ``runs/``: the
#: figures' runs, then the learning curves' long runs (``learning_curve/varying_512k``)
INDEXED = ("runs/*/*/checkpoint.pt", "learning_curve/*/checkpoint.pt")


def write_index(runs: Path, root: Path) -> Path:
    """``models.json`` beside ``runs/``: every checkpoint of :data:`INDEXED`, in that order,
    each pattern's sorted by name."""
    ckpts = [ckpt for pattern in INDEXED for ckpt in sorted(runs.parent.glob(pattern))]
    entries = [model_entry(ckpt.parent, root) for ckpt in ckpts]
    path = runs.parent / "models.json"
    path.write_text(json.dumps(entries, indent=2) + "\n")
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", nargs="?", default="multirun/reference", type=Path)
    parser.add_argument("dst", nargs="?", default="outputs/reference/runs", type=Path)
    parser.add_argument(
        "--metrics-only",
        action="store_true",
        help="copy no checkpoint and write no models.json (an ablation's runs, not shipped)",
    )
    args = parser.parse_args(argv)
    for path in collect(args.src, args.dst, checkpoints=not args.metrics_only):
        print(path)
    if not args.metrics_only:
        print(write_index(args.dst, Path(__file__).resolve().parents[1]))


if __name__ == "__main__":
    main()
