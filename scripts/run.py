"""Hydra entry point: train LAA by Algorithm 1, evaluate it against baselines, write results.

    python scripts/run.py                                   # the quick preset
    python scripts/run.py system=cartpole network.p=0.3 network.q=0.5
    python scripts/run.py +experiment=ablation_noage
    python scripts/run.py -m network.p=0.01,0.1,0.297        # sweep (multirun)
    python scripts/run.py -m +experiment=fixed +pq='glob(*)' # the paper's six (p, q) settings
    python scripts/run.py -m +pq='glob(*)' hydra/launcher=joblib   # in parallel, locally
    python scripts/run.py -m +pq='glob(*)' hydra/launcher=slurm    # Slurm via submitit
    python scripts/run.py hydra.run.dir=outputs/run1        # re-run the same line to resume
    python scripts/run.py +experiment=evaluate checkpoint=outputs/run1 eval=paper
    python scripts/run.py -m +experiment=fig3_known_control # one paper figure (conf/experiment)

The job itself is :func:`laa_rl.runs.jobs.run`: check the whole config, own the run directory,
train (or load the checkpoint), evaluate, write ``metrics.json``. Each run directory holds
``.hydra/`` (the effective config), ``checkpoint.pt`` (and ``checkpoint.prev.pt``),
``metrics.json`` (RMSE per estimator, total and per component with 95% CIs, per network
setting) and ``logs/`` (torchrl CSV logger by default). A failing job raises: in a multirun
the other jobs go on, and the sweep ends with a summary and a non-zero exit
(``laa_rl.runs.sweep.SweepReport``).
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import DictConfig

    from laa_rl.figures.metrics_table import table_from_metrics
    from laa_rl.runs.jobs import run
except ModuleNotFoundError as missing:  # a Python without the project's dependencies
    if (missing.name or "").startswith("laa_rl."):
        raise  # a module of the package itself: a bug, not the set-up
    sys.exit(
        f"scripts/run.py: {missing} in {sys.executable}: this Python lacks laa-rl's "
        "dependencies. Install them with `bash scripts/setup.sh`, then run "
        "`scripts/python scripts/run.py ...` (it picks the interpreter the set-up installed "
        "into)"
    )


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Train, evaluate, write ``metrics.json``; returns the LAA's RMSE (first setting)."""
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    metrics = run(cfg, run_dir, overrides=list(hydra_cfg.overrides.task))
    print(table_from_metrics(metrics))
    print(f"results in {run_dir}")
    return float(metrics["settings"][0]["estimators"]["laa"]["rmse_total"])


if __name__ == "__main__":
    main()
