"""Hydra entry point: train LAA by Algorithm 1, evaluate it against baselines, write results.

    python scripts/run.py                                   # quick preset (a few minutes)
    python scripts/run.py system=cartpole network.p=0.3 network.q=0.5
    python scripts/run.py +experiment=ablation_noage
    python scripts/run.py -m network.p=0.01,0.1,0.297        # sweep (multirun)
    python scripts/run.py -m +experiment=fixed +pq='glob(*)' # the paper's six (p, q) settings
    python scripts/run.py -m +pq='glob(*)' hydra/launcher=joblib   # in parallel, locally
    python scripts/run.py -m +pq='glob(*)' hydra/launcher=slurm    # Slurm via submitit
    python scripts/run.py hydra.run.dir=outputs/run1        # re-run the same line to resume
    python scripts/run.py +experiment=evaluate checkpoint=outputs/run1/checkpoint.pt eval=paper
    python scripts/run.py -m +experiment=fig3_known_control # one paper figure (conf/experiment)

Each run directory holds ``.hydra/`` (the composed config), ``checkpoint.pt``,
``metrics.json`` (RMSE per estimator, total and per component with 95% CIs, per network
setting) and ``logs/`` (torchrl CSV logger by default).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from laa_rl.evaluate import config_for_checkpoint, evaluate_config, table_from_metrics
from laa_rl.train import (
    NonFiniteLossError,
    load_checkpoint,
    load_model,
    make_laa,
    make_train_env,
    system_dims,
    train,
    write_json,
)


def load_for_eval(cfg: DictConfig):
    """The LAA of ``eval.checkpoint`` (``train.enabled=false``) and the config to evaluate it
    with: the checkpoint's own system/network/age/estimator/train/seed, this command's eval
    (``laa_rl.evaluate.config_for_checkpoint``); the weights are checked against it."""
    if not cfg.eval.checkpoint:
        raise ValueError(
            "train.enabled=false needs eval.checkpoint=<path to checkpoint.pt> "
            "(or +experiment=evaluate checkpoint=<path>)"
        )
    cfg = config_for_checkpoint(cfg, load_checkpoint(cfg.eval.checkpoint).get("config"))
    env = make_train_env(cfg, num_envs=1, seed=int(cfg.seed))
    laa = make_laa(cfg, *system_dims(env))
    load_model(cfg.eval.checkpoint, cfg, laa)
    return laa, {"checkpoint": str(cfg.eval.checkpoint)}, cfg


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Train (or load ``eval.checkpoint``), evaluate, write ``run_dir/metrics.json``.

    The body of :func:`main` without Hydra, so tests can call it on a composed config.
    Raises ``NonFiniteLossError`` when training diverges.
    """
    # Train (Algorithm 1)
    if cfg.train.enabled:
        result = train(cfg, run_dir)
        laa = result.model
        train_info = {
            "counters": vars(result.counters),
            "seconds": result.seconds,
            "resumed": result.resumed,
            "network": OmegaConf.to_container(cfg.network),
        }
    else:
        laa, train_info, cfg = load_for_eval(cfg)

    # Evaluate (all estimators on the same held-out episodes)
    metrics = evaluate_config(cfg, laa.eval())
    metrics["train"] = train_info
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / "metrics.json", metrics)
    return metrics


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Train, evaluate, write ``metrics.json``; returns the LAA's RMSE (first setting)."""
    # Create run directory
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    try:
        metrics = run(cfg, run_dir)
    except NonFiniteLossError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    print(table_from_metrics(metrics))
    print(f"results in {run_dir}")
    return float(metrics["settings"][0]["estimators"]["laa"]["rmse_total"])


if __name__ == "__main__":
    main()
