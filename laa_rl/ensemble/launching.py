"""What ``hydra/launcher=ensemble`` decides before it trains: its options, the devices, the
groups of a sweep's jobs, each group's run directories; and the task a grouped job runs.

The launcher itself (Hydra's plugin surface) is ``hydra_plugins/laa_rl_ensemble_launcher``;
the rules live here, where tests reach them without a sweep.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from laa_rl.ensemble.grouping import COLLECT_MODES, MEMBER_SETTINGS, batch_key, unbatchable_reason
from laa_rl.figures.metrics_table import table_from_metrics
from laa_rl.runs.jobs import rerun_changes, run, start_clean
from laa_rl.runs.validate import validate_config
from laa_rl.storage.rundir import RunLock, record_config
from laa_rl.train import TrainResult

log = logging.getLogger(__name__)

ALONE_NO_PARTNER = (
    "no other job of this sweep differs from it only in "
    f"{', '.join(MEMBER_SETTINGS)} with an episode plan on the same clock"
)


def check_launcher_options(collect: str, max_models: int) -> tuple[str, int]:
    """``(collect, max_models)`` checked: ``ValueError`` naming the option and its range."""
    if collect not in COLLECT_MODES:
        raise ValueError(f"hydra.launcher.collect={collect!r} is not one of {COLLECT_MODES}")
    if isinstance(max_models, bool) or not isinstance(max_models, int) or max_models < 1:
        raise ValueError(f"hydra.launcher.max_models={max_models!r} must be an integer >= 1")
    return collect, max_models


def check_devices(cfgs: Sequence[DictConfig]) -> None:
    """``ValueError`` naming a job's ``device`` that this machine does not have."""
    for cfg in cfgs:
        name = str(cfg.get("device", "cpu"))
        try:
            device = torch.device(name)
        except RuntimeError as err:
            raise ValueError(f"device={name!r} is not a torch device ({err})") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device={name!r}: torch sees no CUDA device here; use device=cpu")
        if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
            raise ValueError(
                f"device={name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )


def plan_groups(
    cfgs: Sequence[DictConfig], max_models: int
) -> tuple[list[list[int]], dict[int, str]]:
    """``(groups, alone)``: lists of job positions trained together (each of at least two,
    at most ``max_models``), and ``{position: why it runs alone}`` for the others."""
    buckets: dict[tuple, list[int]] = {}
    alone: dict[int, str] = {}
    for i, cfg in enumerate(cfgs):
        reason = unbatchable_reason(cfg)
        if reason:
            alone[i] = reason
            continue
        try:
            validate_config(cfg)
        except Exception as err:  # the job itself reports it, as a lone run would
            alone[i] = f"its config is refused ({err})"
            continue
        buckets.setdefault(batch_key(cfg), []).append(i)
    groups = []
    for positions in buckets.values():
        for start in range(0, len(positions), max_models):
            chunk = positions[start : start + max_models]
            if len(chunk) > 1:
                groups.append(chunk)
            else:
                alone[chunk[0]] = ALONE_NO_PARTNER if max_models > 1 else "max_models=1"
    return groups, alone


def prepare_group(cfg: DictConfig, run_dir: Path, locks: ExitStack) -> None:
    """Own ``run_dir`` for the ensemble (held in ``locks``), refuse a rerun that changes its
    model and move an earlier run aside on a fresh start (as :func:`laa_rl.runs.jobs.run` does),
    record ``.hydra/``."""
    locks.enter_context(RunLock(run_dir))
    rerun_changes(cfg, run_dir)
    start_clean(cfg, run_dir)
    record_config(run_dir, cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))


def ensemble_task(result: TrainResult | BaseException) -> Callable[[DictConfig], float]:
    """The task of a job trained in an ensemble: :func:`laa_rl.runs.jobs.run` (what
    ``scripts/run.py`` runs) with ``result`` as its training; returns the LAA's RMSE."""

    def task(cfg: DictConfig) -> float:
        hydra_cfg = HydraConfig.get()
        run_dir = Path(hydra_cfg.runtime.output_dir)

        def trained(_cfg: DictConfig, _run_dir: Path) -> TrainResult:
            if isinstance(result, BaseException):
                raise result
            return result

        metrics = run(cfg, run_dir, overrides=list(hydra_cfg.overrides.task), train_fn=trained)
        print(table_from_metrics(metrics))
        print(f"results in {run_dir}")
        return float(metrics["settings"][0]["estimators"]["laa"]["rmse_total"])

    return task
