"""Checkpoint files: what a checkpoint holds, how it is written, found and loaded.

A checkpoint is a ``torch.save`` of a dict:

=============  =======================================================================
``signature``  what the model is (system, sizes, input form): :func:`model_signature`
``model``      the LAA's ``state_dict`` (weights and fitted scales)
``optimizer``  Adam's ``state_dict``
``buffer``     the replay buffer's ``state_dict`` (``train.save_buffer=true``), else None
``counters``   round, frames, updates, update credit, segments, first loss
               (:class:`laa_rl.train.Counters`)
``seconds``    wall seconds of training up to this checkpoint, every segment of a resumed
               run together
``rng``        python, numpy, torch and env-stack generator states
``config``     the run's resolved config (what :mod:`laa_rl.storage.rundir` compares on a rerun)
=============  =======================================================================

Writing (:func:`save_checkpoint`): the payload goes to ``checkpoint.tmp``; then the current
``checkpoint.pt`` is renamed ``checkpoint.prev.pt`` and the new file takes its name. Each
rename is atomic, so a kill at any moment leaves a complete checkpoint under one of the two
names (the previous good one is kept on disk: twice a checkpoint's size).

Finding (:func:`resume_checkpoint`): a run directory's ``checkpoint.pt``; when it cannot be
read (truncated by a copy or a full disk, or not a checkpoint at all) ``checkpoint.prev.pt``,
with a warning (the rounds after it are trained again); a ``checkpoint.tmp`` left by a kill
during a write is removed.

Loading (:func:`load_checkpoint`): a file, or a run directory (its ``checkpoint.pt``). A file
that is not a readable laa-rl checkpoint, or whose model does not fit, raises
:class:`CheckpointError` naming the file and what to do. Checkpoints are pickles
(``weights_only=False``: they hold RNG states and the replay buffer): load only your own.
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"
PARTIAL_NAME = "checkpoint.tmp"
REQUIRED_KEYS = ("signature", "model")

log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read or does not fit the model asking for it."""


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (its ``errno`` says why: ``ENOSPC``, a full
    disk); the partial file is removed and the previous checkpoint kept."""


def model_signature(cfg: DictConfig | Mapping, laa: torch.nn.Module) -> dict:
    """What a checkpoint must match to be loaded: system, sizes, input form."""
    return {
        "system": str(cfg["system"]["name"]),
        "measurement_dim": laa.measurement_dim,
        "target_dim": laa.target_dim,
        "input_size": laa.input_size,
        "hidden_size": laa.hidden_size,
        "use_age": laa.use_age,
        "parameterisation": laa.parameterisation,
    }


def check_signature(saved: Mapping, expected: Mapping, path: Path) -> None:
    """:class:`CheckpointError` when a checkpoint was made for another system or input size."""
    diff = {k: (saved.get(k), v) for k, v in expected.items() if saved.get(k) != v}
    if diff:
        detail = ", ".join(f"{k}: checkpoint {a!r} vs this run {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(f"checkpoint {path} does not fit this model ({detail})")


def checkpoint_file(path: str | Path) -> Path:
    """The checkpoint file ``path`` names: the file itself, or a run directory's
    ``checkpoint.pt``. ``FileNotFoundError`` (naming what is there) when there is none."""
    path = Path(path)
    if path.is_dir():
        inside = path / CHECKPOINT_NAME
        if inside.is_file():
            return inside
        found = sorted(p.name for p in path.glob("*.pt"))
        hint = f" (it holds {found})" if found else ""
        raise FileNotFoundError(
            f"checkpoint not found: {path} is a directory without {CHECKPOINT_NAME}{hint}; "
            "pass a checkpoint file or a run directory that holds one"
        )
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    return path


def load_checkpoint(path: str | Path, *, mmap: bool = False) -> dict:
    """Load a checkpoint (a file or a run directory); ``FileNotFoundError`` naming the path
    when missing, :class:`CheckpointError` when it is not a readable laa-rl checkpoint.
    ``mmap=True`` maps the tensors instead of reading them (cheap when only the config or
    the signature is wanted)."""
    path = checkpoint_file(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise CheckpointError(
            f"cannot read checkpoint {path} ({type(err).__name__}: {_one_line(err)}): it is "
            "truncated (a copy or a write cut short) or not a checkpoint. Use another copy; "
            "in a run directory, delete it (or rerun with train.resume=false) to start afresh"
        ) from err
    if not isinstance(ckpt, dict) or not all(k in ckpt for k in REQUIRED_KEYS):
        held = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(
            f"{path} is not an laa-rl checkpoint: it holds {held}, not the keys "
            f"{list(REQUIRED_KEYS)} that scripts/run.py writes"
        )
    return ckpt


def apply_model(ckpt: Mapping, path: str | Path, cfg: DictConfig | Mapping, laa) -> None:
    """Load a loaded checkpoint's weights into ``laa`` after checking its signature."""
    check_signature(ckpt["signature"], model_signature(cfg, laa), Path(path))
    try:
        laa.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise CheckpointError(
            f"the weights in {path} do not fit this LAA ({_one_line(err)}); "
            "was the checkpoint made by another version of laa-rl?"
        ) from err


def load_model(path: str | Path, cfg: DictConfig | Mapping, laa) -> dict:
    """Load a checkpoint's weights into ``laa`` after checking its signature."""
    ckpt = load_checkpoint(path)
    apply_model(ckpt, path, cfg, laa)
    return ckpt


def make_payload(
    cfg: DictConfig | Mapping,
    laa,
    optimizer: torch.optim.Optimizer,
    buffer,
    counters,
    rng: Mapping,
    *,
    save_buffer: bool,
    seconds: float = 0.0,
) -> dict:
    """The checkpoint dict (see the module docstring); ``counters`` is a dataclass,
    ``seconds`` the wall seconds of training so far (all segments)."""
    config = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    return {
        "signature": model_signature(cfg, laa),
        "model": laa.state_dict(),
        "optimizer": optimizer.state_dict(),
        "buffer": buffer.state_dict() if save_buffer else None,
        "counters": asdict(counters),
        "seconds": float(seconds),
        "rng": dict(rng),
        "config": dict(config),
    }


def save_checkpoint(path: str | Path, payload: Mapping[str, Any]) -> None:
    """``torch.save`` to ``checkpoint.tmp``, keep the current file as ``checkpoint.prev.pt``,
    then rename the new one into place (each step atomic).

    A failed write removes ``checkpoint.tmp`` and leaves the files as they were;
    :class:`CheckpointWriteError` says "no space left on device" when the disk is full.
    """
    path = Path(path)
    tmp, previous = path.with_name(PARTIAL_NAME), path.with_name(PREVIOUS_NAME)
    try:
        with open(tmp, "wb") as file:  # a Python file: a full disk raises OSError(ENOSPC)
            torch.save(dict(payload), file)
    except BaseException as err:  # a kill (KeyboardInterrupt) too: no partial file stays
        written = tmp.stat().st_size if tmp.is_file() else 0
        tmp.unlink(missing_ok=True)
        if is_disk_full(err):
            raise CheckpointWriteError(
                errno.ENOSPC,
                f"no space left on device: checkpoint {path} could not be written (stopped "
                f"after {written / 2**20:.1f} MiB; the partial file is removed). "
                + (f"The previous checkpoint {path} is kept. " if path.is_file() else "")
                + "Free some space (train.save_buffer=false makes checkpoints much smaller) "
                "and rerun the same command to resume",
            ) from err
        raise
    if path.is_file():  # a hard link keeps a checkpoint.pt on disk at every moment
        previous.unlink(missing_ok=True)
        try:
            os.link(path, previous)
        except OSError:  # a file system without hard links
            path.replace(previous)
    tmp.replace(path)


def resume_checkpoint(run_dir: str | Path, *, mmap: bool = False, quiet: bool = False):
    """``(path, checkpoint)`` to resume ``run_dir`` from, or None when it has no checkpoint.

    ``checkpoint.pt`` first, else (unreadable) ``checkpoint.prev.pt`` with a warning; a stale
    ``checkpoint.tmp`` is removed. :class:`CheckpointError` when neither can be read.
    """
    run_dir = Path(run_dir)
    partial = run_dir / PARTIAL_NAME
    if partial.is_file():
        partial.unlink()
        if not quiet:
            log.warning("removed %s, left by a checkpoint write that was cut short", partial)
    errors: list[CheckpointError] = []
    for path in (run_dir / CHECKPOINT_NAME, run_dir / PREVIOUS_NAME):
        if not path.is_file():
            continue
        try:
            ckpt = load_checkpoint(path, mmap=mmap)
        except CheckpointError as err:
            errors.append(err)
            continue
        if errors and not quiet:
            log.warning("%s; resuming from the previous checkpoint %s instead", errors[0], path)
        return path, ckpt
    if errors:
        detail = "; ".join(str(e) for e in errors)
        raise CheckpointError(
            f"no readable checkpoint in {run_dir}: {detail}. To start this run afresh, delete "
            f"the file(s) or rerun with train.resume=false (which overwrites them)"
        )
    return None


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` (or an error it was raised from) is a full disk (``ENOSPC``, or a
    quota: ``EDQUOT``)."""
    full = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in full:
            return True
        if "No space left on device" in str(err):  # torch's C++ writer words it so
            return True
        err = err.__cause__ or err.__context__
    return False


def _one_line(err: BaseException) -> str:
    text = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
    return text or type(err).__name__
