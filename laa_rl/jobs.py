"""One job of ``scripts/run.py`` on a composed config, without Hydra::

    # Check        the whole config (laa_rl.validate), before any work
    # Own          the run directory (laa_rl.rundir.RunLock); refuse a rerun that changes
                   the model-defining settings of its checkpoint (allow_config_change=true)
    # Record       .hydra/config.yaml: the effective config of the run
    # Train        Algorithm 1 (laa_rl.train.train), or load eval.checkpoint
    # Evaluate     every estimator on the same held-out episodes (laa_rl.evaluate)
    # Write        metrics.json (strict JSON)

Evaluating a checkpoint (``train.enabled=false``, ``+experiment=evaluate``): the
model-defining sections come from the config stored in the checkpoint
(:func:`laa_rl.evaluate.config_for_checkpoint`) and are what ``.hydra/config.yaml`` and
``metrics.json`` record; an override on the command line that contradicts them (say
``system=linear_vehicle`` for a cartpole checkpoint) is refused, naming the settings.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from laa_rl.checkpoint import apply_model, checkpoint_file, load_checkpoint, resume_checkpoint
from laa_rl.evaluate import config_for_checkpoint, evaluate_config
from laa_rl.factories import make_laa, make_train_env, system_dims
from laa_rl.rundir import (
    MODEL_SECTIONS,
    ConfigChangedError,
    RunLock,
    changed_settings,
    describe_changes,
    record_config,
    write_json,
)
from laa_rl.train import TrainResult, train
from laa_rl.validate import validate_config

log = logging.getLogger(__name__)


def run(
    cfg: DictConfig,
    run_dir: str | Path,
    overrides: Sequence[str] = (),
    *,
    train_fn: Callable[[DictConfig, Path], TrainResult] = train,
) -> dict:
    """Check, own ``run_dir``, train (or load ``eval.checkpoint``), evaluate, write
    ``run_dir/metrics.json``; returns the metrics.

    ``overrides`` are the command line's (Hydra's ``hydra.overrides.task``): when a
    checkpoint is evaluated, a model-defining one that contradicts it is refused.
    ``train_fn(cfg, run_dir)`` trains (:func:`laa_rl.train.train`; the ensemble launcher
    passes the result of the run's model trained in an ensemble).
    Raises ``ValueError`` for a bad setting (before any work), ``ConfigChangedError``,
    ``CheckpointError``, ``RunDirectoryBusyError`` and ``NonFiniteLossError``.
    """
    run_dir = Path(run_dir)
    # Check the whole config before any work
    ckpt = None
    if not cfg.train.enabled:
        cfg, ckpt = checkpoint_config(cfg, overrides)
    validate_config(cfg)
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))

    # Own the run directory, then record what runs in it
    with RunLock(run_dir):
        changes = rerun_changes(cfg, run_dir) if cfg.train.enabled else []
        record_config(run_dir, cfg)

        # Train (Algorithm 1), or load the checkpoint
        if cfg.train.enabled:
            result = train_fn(cfg, run_dir)
            laa, info = result.model, train_info(cfg, result, changes)
        else:
            laa = model_from_checkpoint(cfg, ckpt)
            info = {"checkpoint": str(cfg.eval.checkpoint)}

        # Evaluate (all estimators on the same held-out episodes)
        metrics = evaluate_config(cfg, laa.eval())
        metrics["train"] = info
        write_json(run_dir / "metrics.json", metrics)
    return metrics


def train_info(cfg: DictConfig, result: TrainResult, changes: list) -> dict:
    """The ``train`` entry of ``metrics.json``: counters (``updates``: gradient steps
    taken), wall seconds, resumed or not, the training network, changed settings."""
    info = {
        "updates": result.counters.updates,
        "counters": vars(result.counters),
        "seconds": result.seconds,
        "resumed": result.resumed,
        "network": OmegaConf.to_container(cfg.network, resolve=True),
        "checkpoint": None if result.checkpoint is None else str(result.checkpoint),
    }
    if changes:
        info["config_changes"] = [{"setting": k, "before": a, "now": b} for k, a, b in changes]
    if result.counters.updates == 0:
        info["warnings"] = ["no gradient update was made: the LAA is untrained (hold-like)"]
        log.warning("training made no gradient update: the 'laa' in metrics.json is untrained")
    return info


def rerun_changes(cfg: DictConfig, run_dir: Path) -> list:
    """The model-defining settings that differ from those of ``run_dir``'s checkpoint
    (``[]`` when there is none or ``train.resume=false``); ``ConfigChangedError`` naming
    them unless ``allow_config_change=true``."""
    if cfg.train.resume not in ("auto", True):
        return []
    found = resume_checkpoint(run_dir, mmap=True, quiet=True)
    stored = None if found is None else found[1].get("config")
    if stored is None:
        return []
    changes = changed_settings(stored, cfg)
    if changes and not cfg.get("allow_config_change", False):
        raise ConfigChangedError(
            f"run directory {run_dir} holds a model trained with other settings:\n"
            f"{describe_changes(changes, 'run directory', 'this command')}\n"
            "A rerun would resume that model. Use another hydra.run.dir for a new model, "
            "train.resume=false to train afresh here (overwriting its checkpoint), or "
            "allow_config_change=true to go on training the stored model with these settings"
        )
    return changes


# --------------------------------------------------------------------------- evaluation
def checkpoint_config(cfg: DictConfig, overrides: Sequence[str] = ()) -> tuple[DictConfig, dict]:
    """The effective config to evaluate ``eval.checkpoint`` with and the loaded checkpoint.

    The checkpoint's model-defining sections, this command's ``eval`` (and the rest);
    ``eval.checkpoint`` is the file (a run directory gives its ``checkpoint.pt``).
    ``ConfigChangedError`` when an override in ``overrides`` contradicts the checkpoint.
    """
    if not cfg.eval.checkpoint:
        raise ValueError(
            "train.enabled=false needs eval.checkpoint=<path to checkpoint.pt or a run "
            "directory> (or +experiment=evaluate checkpoint=<path>)"
        )
    path = checkpoint_file(cfg.eval.checkpoint)
    ckpt = load_checkpoint(path)
    effective = config_for_checkpoint(cfg, ckpt.get("config"))
    effective.eval.checkpoint = str(path)
    conflicts = _conflicts(changed_settings(effective, cfg), overridden_model_settings(overrides))
    if conflicts:
        raise ConfigChangedError(
            f"checkpoint {path} defines the model it is evaluated as, and this command "
            f"sets other model settings:\n"
            f"{describe_changes(conflicts, 'checkpoint', 'this command')}\n"
            f"Drop these overrides ({', '.join(MODEL_SECTIONS)} come from the checkpoint); "
            "to test the model on other networks use eval.networks=[{mode: fixed, p: .., q: ..}]"
        )
    return effective, ckpt


def overridden_model_settings(overrides: Sequence[str]) -> list[str]:
    """The model-defining settings or sections that command-line overrides set
    (``system=cartpole`` -> ``system``, ``network.p=0.2`` -> ``network.p``, a ``pq``
    preset -> ``network``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    prefixes = []
    for override in OverridesParser.create().parse_overrides(list(overrides)):
        key = override.key_or_group
        head = key.split(".")[0]
        if head == "pq":
            key = head = "network"
        if head in MODEL_SECTIONS:
            prefixes.append(key)
    return prefixes


def _conflicts(changes: list, prefixes: list[str]) -> list:
    """The changes under the overridden prefixes; of a section chosen by name
    (``system=linear_vehicle``), the name alone."""
    out = []
    for prefix in prefixes:
        under = [c for c in changes if c[0] == prefix or c[0].startswith(prefix + ".")]
        named = [c for c in under if c[0] == f"{prefix}.name"]
        out += [c for c in named or under if c not in out]
    return out


def model_from_checkpoint(cfg: DictConfig, ckpt: dict):
    """The LAA of the effective config with the checkpoint's weights (signature checked)."""
    env = make_train_env(cfg, num_envs=1, seed=int(cfg.seed))
    laa = make_laa(cfg, *system_dims(env))
    apply_model(ckpt, cfg.eval.checkpoint, cfg, laa)
    return laa


def load_for_eval(cfg: DictConfig, overrides: Sequence[str] = ()):
    """``(laa, train info, effective config)`` for ``train.enabled=false``: the LAA of
    ``eval.checkpoint`` rebuilt from the checkpoint's own config (:func:`checkpoint_config`)."""
    cfg, ckpt = checkpoint_config(cfg, overrides)
    return model_from_checkpoint(cfg, ckpt), {"checkpoint": str(cfg.eval.checkpoint)}, cfg
