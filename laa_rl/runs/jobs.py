"""One job of ``scripts/run.py`` on a composed config, without Hydra::

    # Check        the whole config (laa_rl.runs.validate), before any work
    # Own          the run directory (laa_rl.storage.rundir.RunLock); refuse a rerun that changes
                   the model-defining settings of its checkpoint (allow_config_change=true);
                   a training that starts afresh moves an earlier run aside (previous/)
    # Record       .hydra/config.yaml: the effective config of the run
    # Train        Algorithm 1 (laa_rl.train.train), or load eval.checkpoint
    # Evaluate     every estimator on the same held-out episodes (laa_rl.evaluate)
    # Judge        a diverged run (training loss or evaluation RMSE exploded) fails
    # Write        evaluations/<name>.json, and metrics.json unless it holds a larger
                   evaluation of the same model (laa_rl.storage.rundir.record_evaluation), and
                   error_by_age.json (laa_rl.error_by_age: the online estimator's error bar)

Divergence (``divergence`` in ``conf/config.yaml``): training stops with
:class:`~laa_rl.train.DivergedError` when a mini-batch loss exceeds ``loss_factor`` times the
run's first one (the untrained model's), and a run whose LAA scores an RMSE above
``rmse_factor`` times hold's on the same episodes (any setting, any age key) fails with it
after its evaluation is kept under ``evaluations/`` (no ``metrics.json``): an LAA that far
behind the estimator that does nothing has not learnt, it has blown up. ``null`` turns a
test off; without hold among the baselines the RMSE test is skipped, and a config without
the section (one not composed from ``conf/``) runs without either.

Evaluating a checkpoint (``train.enabled=false``, ``+experiment=evaluate``): the
model-defining sections come from the config stored in the checkpoint
(:func:`laa_rl.evaluate.config_for_checkpoint`) and are what ``.hydra/config.yaml`` and
``metrics.json`` record; an override on the command line that contradicts them (say
``system=linear_vehicle`` for a cartpole checkpoint) is refused, naming the settings.
An evaluation writes only its own files: into a new directory, its own earlier one, or the
training run of that very checkpoint (``checkpoint=<run dir> hydra.run.dir=<run dir>``: the
evaluation joins the run's, its ``.hydra/`` and training record kept); into any other run's
directory it is refused before any work (:class:`RunDirectoryTakenError`).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf

from laa_rl.error_by_age import write_error_by_age
from laa_rl.evaluate import config_for_checkpoint, evaluate_config
from laa_rl.factories import PRE_TARGET_ESTIMATOR, make_laa, make_run_env, system_dims
from laa_rl.runs.validate import check_command_line, validate_config
from laa_rl.settings import DivergenceSettings, eval_settings
from laa_rl.storage.checkpoint import (
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    apply_model,
    checkpoint_file,
    load_checkpoint,
    resume_checkpoint,
)
from laa_rl.storage.rundir import (
    EVALUATIONS_DIR,
    METRICS_NAME,
    MODEL_SECTIONS,
    ConfigChangedError,
    RunLock,
    changed_settings,
    describe_changes,
    evaluation_name,
    model_identity,
    record_config,
    record_evaluation,
    set_aside_previous_run,
    write_json,
)
from laa_rl.systems.config import with_system_target
from laa_rl.train import DivergedError, TrainResult, train

log = logging.getLogger(__name__)

#: what a checkpoint's stored config lacks when it was written before a section had the
#: setting, as the run that wrote it behaved: the optimizer (Adam, before
#: ``train.optimizer``), the controls (TorchRL's ``RandomPolicy``, before ``policy``) and
#: the estimator's class (the LAA, before ``estimator._target_``). Not defaults: the
#: history of the configs, so an old run's rerun is not refused
STORED_CONFIG_BACKFILL = {
    ("train", "optimizer"): {"_target_": "torch.optim.Adam", "_partial_": True},
    ("policy",): {"_target_": "torchrl.envs.utils.RandomPolicy"},
    ("estimator", "_target_"): PRE_TARGET_ESTIMATOR,
    ("estimator", "_partial_"): True,
}


class RunDirectoryTakenError(ValueError):
    """An evaluation pointed at a directory that holds another run's record."""


def run(
    cfg: DictConfig,
    run_dir: str | Path,
    overrides: Sequence[str] = (),
    *,
    train_fn: Callable[[DictConfig, Path], TrainResult] = train,
) -> dict:
    """Check, own ``run_dir``, train (or load ``eval.checkpoint``), evaluate, keep the
    evaluation (``evaluations/<name>.json`` and, as a rule, ``metrics.json``); returns the
    metrics of this evaluation.

    ``overrides`` are the command line's (Hydra's ``hydra.overrides.task``): when a
    checkpoint is evaluated, a model-defining one that contradicts it is refused.
    ``train_fn(cfg, run_dir)`` trains (:func:`laa_rl.train.train`; the ensemble launcher
    passes the result of the run's model trained in an ensemble).
    Raises ``ValueError`` for a bad setting (before any work), ``ConfigChangedError``,
    ``RunDirectoryTakenError``, ``CheckpointError``, ``RunDirectoryBusyError`` and
    ``DivergedError`` (``NonFiniteLossError`` among them).
    """
    run_dir = Path(run_dir)
    # Check the whole config before any work
    check_command_line(cfg, overrides)  # misspelt + keys; flags as bools before any read
    ckpt = None
    if not cfg.train.enabled:
        cfg, ckpt = checkpoint_config(cfg, overrides)
    validate_config(cfg)
    rmse_factor = DivergenceSettings.from_config(cfg.get("divergence")).rmse_factor
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))

    # Own the run directory, record what runs in it, train (or load the checkpoint)
    with RunLock(run_dir):
        if cfg.train.enabled:
            cfg, laa, info, model = train_here(cfg, run_dir, train_fn)
        else:
            laa, info, model = load_here(cfg, ckpt, run_dir)

        # Evaluate (all estimators on the same held-out episodes)
        metrics = evaluate_config(cfg, laa.eval())
        metrics["train"] = info
        metrics["eval"]["name"] = evaluation_name(cfg.eval, int(cfg.seed), model)
        metrics["eval"]["model"] = model
        metrics["eval"]["config"] = OmegaConf.to_container(cfg.eval, resolve=True)

        # Judge, then keep the evaluation
        exploded = exploded_settings(metrics, rmse_factor)
        if exploded:
            fail_diverged(run_dir, metrics, exploded, rmse_factor)
        metrics["error_by_age"] = write_error_by_age(cfg, laa, run_dir)
        record_evaluation(run_dir, metrics)
    return metrics


def train_here(
    cfg: DictConfig,
    run_dir: Path,
    train_fn: Callable[[DictConfig, Path], TrainResult] = train,
) -> tuple[DictConfig, Any, dict, dict]:
    """Check a rerun, start clean if training afresh, record the config, train (Algorithm
    1, or ``train_fn``: a training done elsewhere, whose caller started clean before it);
    ``(config, LAA, train record, model identity)``."""
    changes = rerun_changes(cfg, run_dir)
    if train_fn is train:
        cfg = start_clean(cfg, run_dir)
    record_config(run_dir, cfg)
    result = train_fn(cfg, run_dir)
    info = train_info(cfg, result, changes)
    return cfg, result.model, info, model_identity(vars(result.counters), cfg)


def load_here(cfg: DictConfig, ckpt: dict, run_dir: Path) -> tuple[Any, dict, dict]:
    """The LAA of the checkpoint to evaluate into ``run_dir`` (refused when that is another
    run's directory, :func:`evaluation_target`); ``(LAA, train record, model identity)``.
    Joining the checkpoint's own training run keeps that run's ``.hydra/`` and record."""
    joins_training = evaluation_target(run_dir, cfg) == "training"
    if not joins_training:
        record_config(run_dir, cfg)
    laa = model_from_checkpoint(cfg, ckpt)
    info = {"checkpoint": str(eval_settings(cfg).checkpoint)}
    if joins_training:
        info = training_record(run_dir) or info
    return laa, info, model_identity(ckpt.get("counters"), cfg)


# --------------------------------------------------------------------------- divergence
def exploded_settings(metrics: Mapping, factor: float | None) -> list[str]:
    """The settings where the LAA's RMSE is not finite or above ``factor`` times hold's
    (one line each); ``[]`` when ``factor`` is None or hold was not evaluated."""
    if factor is None:
        return []
    out = []
    for setting in metrics["settings"]:
        scores = setting["estimators"]
        if "laa" not in scores or "hold" not in scores:
            continue
        laa, hold = scores["laa"]["rmse_total"], scores["hold"]["rmse_total"]
        if laa is None or not math.isfinite(laa) or laa > factor * hold:
            out.append(f"{setting['label']}: LAA RMSE {laa:.4g} vs hold {hold:.4g}")
    return out


def fail_diverged(run_dir: Path, metrics: dict, exploded: list[str], factor: float) -> None:
    """Keep the evaluation of a diverged model under ``evaluations/`` (not as
    ``metrics.json``, which figures read) and raise :class:`DivergedError`."""
    reason = f"the LAA's RMSE is above divergence.rmse_factor={factor:g} x hold's"
    metrics["outcome"] = {"status": "diverged", "reason": reason, "settings": exploded}
    path = run_dir / EVALUATIONS_DIR / f"{metrics['eval']['name']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, metrics)
    raise DivergedError(
        f"the model diverged: {reason} on the same episodes ({'; '.join(exploded)}). Its "
        f"evaluation is in {path}, no {METRICS_NAME} written. Train it again with a lower "
        "train.lr, or clip the gradients (train.max_grad_norm)"
    )


# --------------------------------------------------------------------------- run directories
def start_clean(cfg: DictConfig, run_dir: Path) -> DictConfig:
    """A training that starts afresh in ``run_dir`` (``train.resume=false``, or ``auto``
    with no checkpoint there) moves what an earlier run left to ``previous/<time>/``
    (:func:`laa_rl.storage.rundir.set_aside_previous_run`); a ``train.init_from`` that pointed at
    a moved file follows it. Returns the config to train with."""
    resume = cfg.train.resume
    has_checkpoint = any((run_dir / n).is_file() for n in (CHECKPOINT_NAME, PREVIOUS_NAME))
    if not (resume is False or (resume == "auto" and not has_checkpoint)):
        return cfg
    moved = set_aside_previous_run(run_dir)
    init_from = cfg.train.init_from
    if moved is not None and init_from:
        source = Path(str(init_from)).resolve()
        if source.is_relative_to(run_dir.resolve()) and not source.exists():
            cfg = cfg.copy()
            cfg.train.init_from = str(moved / source.relative_to(run_dir.resolve()))
            log.warning("train.init_from now names the moved file %s", cfg.train.init_from)
    return cfg


def evaluation_target(run_dir: Path, cfg: DictConfig) -> str:
    """What ``run_dir`` is to an evaluation of ``cfg.eval.checkpoint``: ``"new"`` (no run
    record), ``"evaluation"`` (its own earlier evaluation of the same model), ``"training"``
    (the run that trained this checkpoint, ``run_dir/checkpoint.pt``), else
    :class:`RunDirectoryTakenError` naming the run that owns it."""
    record = run_dir / ".hydra" / "config.yaml"
    metrics_path = run_dir / METRICS_NAME
    if not any(p.exists() for p in (record, metrics_path, run_dir / CHECKPOINT_NAME)):
        return "new"
    checkpoint = Path(str(eval_settings(cfg).checkpoint)).resolve()
    if checkpoint == (run_dir / CHECKPOINT_NAME).resolve():
        return "training"
    stored = OmegaConf.load(record) if record.is_file() else None
    evaluated = None if stored is None else OmegaConf.select(stored, "eval.checkpoint")
    own = evaluated is not None and Path(str(evaluated)).resolve() == checkpoint
    if own and not stored.train.enabled:
        return "evaluation"
    owner = "another run"
    if stored is not None:
        what = f"the evaluation of {evaluated}" if not stored.train.enabled else "a training run"
        owner = f"{what} ({stored.system.name})"
    raise RunDirectoryTakenError(
        f"{run_dir} holds the record of {owner}; an evaluation of {checkpoint} writes its "
        "own files, never over another run's. Choose another hydra.run.dir (leave it out "
        "for a new one), or the checkpoint's own run directory to add the evaluation to it"
    )


def training_record(run_dir: Path) -> dict | None:
    """The ``train`` entry of ``run_dir``'s ``metrics.json`` (None when there is none)."""
    path = run_dir / METRICS_NAME
    if not path.is_file():
        return None
    return json.loads(path.read_text()).get("train")


def train_info(cfg: DictConfig, result: TrainResult, changes: list) -> dict:
    """The ``train`` entry of ``metrics.json``: counters (``updates``: gradient steps
    taken), wall seconds of the whole training (every segment of a resumed run), resumed or
    not, the training network, changed settings."""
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
    changes = changed_settings(backfill_stored_config(stored), cfg)
    if changes and not cfg.get("allow_config_change", False):
        raise ConfigChangedError(
            f"run directory {run_dir} holds a model trained with other settings:\n"
            f"{describe_changes(changes, 'run directory', 'this command')}\n"
            "A rerun would resume that model. Use another hydra.run.dir for a new model, "
            "train.resume=false to train afresh here (overwriting its checkpoint), or "
            "allow_config_change=true to go on training the stored model with these settings"
        )
    return changes


def backfill_stored_config(stored: Mapping) -> dict:
    """A checkpoint's stored config as the current config spells what it ran with: a
    system of a name gets its ``_target_`` (:func:`laa_rl.systems.config.with_system_target`), and
    each entry of :data:`STORED_CONFIG_BACKFILL` it lacks is added."""
    stored = dict(stored)
    if isinstance(stored.get("system"), Mapping):  # a checkpoint from before system targets
        stored["system"] = with_system_target(stored["system"])
    for path, value in STORED_CONFIG_BACKFILL.items():
        *parents, name = path
        node = stored
        for parent in parents:
            if not isinstance(node.get(parent), Mapping):
                break
            node[parent] = node = dict(node[parent])
        else:
            if name not in node:
                node[name] = dict(value) if isinstance(value, Mapping) else value
    return stored


# --------------------------------------------------------------------------- evaluation
def checkpoint_config(cfg: DictConfig, overrides: Sequence[str] = ()) -> tuple[DictConfig, dict]:
    """The effective config to evaluate ``eval.checkpoint`` with and the loaded checkpoint.

    The checkpoint's model-defining sections, this command's ``eval`` (and the rest);
    ``eval.checkpoint`` is the file (a run directory gives its ``checkpoint.pt``).
    ``ConfigChangedError`` when an override in ``overrides`` contradicts the checkpoint.
    """
    checkpoint = eval_settings(cfg).checkpoint
    if not checkpoint:
        raise ValueError(
            "train.enabled=false needs eval.checkpoint=<path to checkpoint.pt or a run "
            "directory> (or +experiment=evaluate checkpoint=<path>)"
        )
    path = checkpoint_file(checkpoint)
    ckpt = load_checkpoint(path)
    stored = ckpt.get("config")
    stored = None if stored is None else backfill_stored_config(stored)
    effective = config_for_checkpoint(cfg, stored)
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
    env = make_run_env(cfg, num_envs=1, seed=int(cfg.seed))
    laa = make_laa(cfg, *system_dims(env))
    apply_model(ckpt, eval_settings(cfg).checkpoint, cfg, laa)
    return laa
