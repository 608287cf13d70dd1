"""A run directory: owned by one live run, rerun only with the settings of its model.

Ownership (:class:`RunLock`)
----------------------------
A run holds ``run.lock`` in its directory for as long as it works there. The lock is the
kernel's (``fcntl.flock``), so it is released however the run ends, SIGKILL included, and a
lock left by a dead run is taken over with a warning naming it. The file says who holds it
(pid, host, start time, command), and a second run on the same directory is refused with
that line, before it writes anything there (its Hydra log line aside). On a file system
without ``flock`` (some network mounts) the run goes on unlocked, with a warning.

Reruns (:func:`changed_settings`)
---------------------------------
Rerunning a directory resumes its checkpoint. The model-defining settings (the config
sections of :data:`MODEL_SECTIONS`: ``system``, ``policy``, ``network``, ``age``,
``estimator``, ``train``, ``seed``, less the keys
of :data:`RUN_CONTROL_KEYS`, which only steer the run) must then be those the checkpoint
was trained with; :mod:`laa_rl.runs.jobs` refuses a rerun that changes them, naming each
setting, unless ``allow_config_change=true`` (then the stored model goes on training under
the new settings, and ``metrics.json`` lists the changes). ``eval``, ``device``,
``num_threads`` and ``logger`` may change freely: rerunning a finished directory with
``eval=paper`` re-evaluates its model.

Files
-----
:func:`record_config` writes ``.hydra/`` (``config.yaml``: the effective config of the run,
``hydra.yaml``, ``overrides.yaml``) once the run owns the directory and its config passed
every check: a refused run leaves the record of the run that owns the directory as it was.
:func:`write_json` writes strict JSON (a NaN or inf is written as ``null``).
:func:`trim_csv_logs` drops the CSV log rows past a checkpoint, so a resumed run does not
log the same steps twice. :func:`set_aside_previous_run` moves an earlier run's files to
``previous/<time>/`` before a training starts afresh in its directory.

Evaluations
-----------
Every evaluation is kept: :func:`record_evaluation` writes it to
``evaluations/<episodes>x<slots>_<hash>.json`` (:func:`evaluation_name`: the budget, then a
hash of the ``eval`` settings, the seed and :func:`model_identity`), and makes it
``metrics.json`` unless that holds a larger evaluation of the same model, which stays.
"""

from __future__ import annotations

import datetime
import errno
import hashlib
import json
import logging
import math
import os
import socket
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from laa_rl.storage.checkpoint import CHECKPOINT_NAME, PARTIAL_NAME, PREVIOUS_NAME

LOCK_NAME = "run.lock"
METRICS_NAME = "metrics.json"
#: every evaluation of a run directory, one file each (:func:`record_evaluation`)
EVALUATIONS_DIR = "evaluations"
#: where a fresh start moves an earlier run's files (:func:`set_aside_previous_run`)
PREVIOUS_DIR = "previous"
#: what a run writes in its directory (besides run.lock and Hydra's log file)
RUN_FILES = (
    ".hydra",
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    PARTIAL_NAME,
    METRICS_NAME,
    f"{METRICS_NAME}.tmp",
    EVALUATIONS_DIR,
    "logs",  # laa_rl.factories.make_logger
    "snapshots",  # laa_rl.train.SNAPSHOT_DIR
    "wandb",  # the wandb logger's own folder
    "error_by_age.json",  # laa_rl.online.error_table.ERROR_FILE_NAME
)
#: the config sections that define a run's model: what it estimates (system), from what
#: (network, age), how (estimator, train, seed) and under which controls (policy: the
#: training data's actions); the one list that reruns, evaluation records and a
#: checkpoint's evaluation (laa_rl.evaluate.config_for_checkpoint) read
MODEL_SECTIONS = ("system", "policy", "network", "age", "estimator", "train", "seed")
#: keys of those sections that steer the run, not the model
RUN_CONTROL_KEYS = frozenset(
    {
        "train.enabled",
        "train.progress",
        "train.resume",
        "train.checkpoint_every",
        "train.save_buffer",
        "train.init_from",
    }
)

log = logging.getLogger(__name__)


class RunDirectoryBusyError(RuntimeError):
    """Another live run owns the run directory."""


class ConfigChangedError(ValueError):
    """A rerun of a run directory with other model-defining settings than its checkpoint's."""


# --------------------------------------------------------------------------- ownership
class RunLock:
    """Own ``run_dir`` while the ``with`` block runs (see the module docstring).

    Raises :class:`RunDirectoryBusyError` naming the holder when another live process holds
    it. Not re-entrant: a second ``RunLock`` on the same directory in the same process is
    refused too.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def acquire(self) -> None:
        """Take the lock, or raise :class:`RunDirectoryBusyError`."""
        try:
            import fcntl  # lazy: POSIX only; elsewhere the run is not locked
        except ImportError:  # not a POSIX system
            log.warning("cannot lock %s on this platform: the run is not protected", self.path)
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise RunDirectoryBusyError(
                    f"run directory {self.path.parent} is in use by another run ({holder}). "
                    "Wait for it to finish, or choose another directory (hydra.run.dir=...)"
                ) from None
            except OSError as err:
                os.close(fd)
                log.warning(
                    "cannot lock %s (%s): two runs on this directory would not be stopped",
                    self.path,
                    err,
                )
                return
            if _same_file(fd, self.path):
                break
            os.close(fd)  # the holder removed the file meanwhile: lock the new one
        previous = _read_holder(fd, default="")
        if previous:
            log.warning(
                "%s: the run that held it ended without releasing it (%s)", self.path, previous
            )
        try:
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, (json.dumps(holder_info()) + "\n").encode())
            os.fsync(fd)
        except OSError as err:
            os.close(fd)
            if err.errno == errno.ENOSPC:
                raise OSError(
                    errno.ENOSPC,
                    f"no space left on device: cannot write {self.path}; free some space "
                    "and rerun the same command",
                ) from err
            raise
        self._fd = fd

    def release(self) -> None:
        """Give the lock back (the file goes first, so no one locks a removed file)."""
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None


def holder_info() -> dict:
    """Who holds a lock: pid, host, start time (UTC, ISO 8601), command line."""
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv),
    }


def _read_holder(fd: int, default: str = "holder unknown") -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 65536).decode(errors="replace").strip()
    try:
        info = json.loads(text)
        return (
            f"pid {info['pid']} on host {info['host']}, started {info['started']}, "
            f"command: {info['command']}"
        )
    except (ValueError, KeyError, TypeError):
        return text or default


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False


# --------------------------------------------------------------------------- reruns
def model_settings(cfg: DictConfig | Mapping) -> dict[str, Any]:
    """The model-defining settings of a config, ``{"network.p": 0.1, ...}`` (resolved)."""
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    flat: dict[str, Any] = {}
    for section in MODEL_SECTIONS:
        if section in cfg:
            flat.update(_flatten(cfg[section], section))
    return {k: v for k, v in flat.items() if k not in RUN_CONTROL_KEYS}


def changed_settings(
    before: DictConfig | Mapping, after: DictConfig | Mapping
) -> list[tuple[str, Any, Any]]:
    """``[(setting, value before, value after)]`` for every model-defining setting that
    differs (a setting present on one side only has ``None`` on the other)."""
    old, new = model_settings(before), model_settings(after)
    return [
        (key, old.get(key), new.get(key))
        for key in sorted(old.keys() | new.keys())
        if old.get(key) != new.get(key)
    ]


def describe_changes(changes: list[tuple[str, Any, Any]], before: str, after: str) -> str:
    """One line per changed setting: ``network.p: 0.1 (before), 0.2 (after)``."""
    return "\n".join(f"  {k}: {a!r} ({before}), {b!r} ({after})" for k, a, b in changes)


def _flatten(value: Any, prefix: str) -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}.{key}"))
        return out
    return {prefix: value}


# --------------------------------------------------------------------------- files
def record_config(run_dir: str | Path, cfg: DictConfig | Mapping) -> Path:
    """Write ``run_dir/.hydra/config.yaml`` (and, under Hydra, ``hydra.yaml`` and
    ``overrides.yaml``, as Hydra itself would); returns the ``.hydra`` directory."""
    out = Path(run_dir) / ".hydra"
    out.mkdir(parents=True, exist_ok=True)
    cfg = cfg if isinstance(cfg, DictConfig) else OmegaConf.create(dict(cfg))
    OmegaConf.save(cfg, out / "config.yaml")
    if HydraConfig.initialized():
        hydra_cfg = HydraConfig.get()
        OmegaConf.save(OmegaConf.create({"hydra": hydra_cfg}), out / "hydra.yaml")
        OmegaConf.save(hydra_cfg.overrides.task, out / "overrides.yaml")
    return out


def strict_json(data: Any) -> Any:
    """``data`` with every NaN or infinite float replaced by ``None`` (JSON ``null``)."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, Mapping):
        return {k: strict_json(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [strict_json(v) for v in data]
    return data


def write_json(path: str | Path, data: Mapping) -> None:
    """Write ``data`` as indented, strict JSON (NaN and inf as ``null``), atomically; a
    failed write leaves no partial file (a full disk is said in words)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    text = json.dumps(strict_json(data), indent=2, allow_nan=False) + "\n"
    try:
        tmp.write_text(text)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.errno == errno.ENOSPC:
            raise OSError(
                errno.ENOSPC, f"no space left on device: cannot write {path}; free some space"
            ) from err
        raise
    tmp.replace(path)


def trim_csv_logs(log_dir: str | Path, last_step: int) -> list[Path]:
    """Drop the rows past ``last_step`` from the ``step,value`` CSV logs under ``log_dir``
    (torchrl's ``CSVLogger``); returns the files changed."""
    changed = []
    for path in sorted(Path(log_dir).rglob("*.csv")):
        rows = path.read_text().splitlines(keepends=True)
        kept = [row for row in rows if _step(row) <= last_step]
        if len(kept) != len(rows):
            path.write_text("".join(kept))
            changed.append(path)
    return changed


def _step(row: str) -> float:
    try:
        return float(row.split(",", 1)[0])
    except ValueError:
        return -math.inf  # a header or a line torchrl did not write: kept


# --------------------------------------------------------------------------- fresh starts
def set_aside_previous_run(run_dir: str | Path) -> Path | None:
    """Move what an earlier run wrote in ``run_dir`` (the entries of :data:`RUN_FILES`) to
    ``run_dir/previous/<UTC time>/``, so a training that starts afresh there starts clean:
    no old log rows, snapshots or metrics beside the new ones. Returns that folder, or None
    when there was nothing to move.

    Anything else stays where it is: ``run.lock``, ``previous/``, Hydra's log files (which
    the running job is appending to) and files no run writes (a ``hydra.run.dir`` pointed at
    a folder of other things moves none of them).
    """
    run_dir = Path(run_dir)
    leftovers = [run_dir / name for name in RUN_FILES if (run_dir / name).exists()]
    if not leftovers:
        return None
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H-%M-%SZ")
    target, n = run_dir / PREVIOUS_DIR / stamp, 1
    while target.exists():
        target, n = run_dir / PREVIOUS_DIR / f"{stamp}-{n}", n + 1
    target.mkdir(parents=True)
    for path in leftovers:
        path.rename(target / path.name)
    log.warning("a fresh start in %s: the earlier run's files were moved to %s", run_dir, target)
    return target


# --------------------------------------------------------------------------- evaluations
def model_identity(counters: Mapping | None, cfg: DictConfig | Mapping) -> dict:
    """What tells one trained model from another in evaluation records: its training
    counters (round, frames, updates; None for a checkpoint without them) and a hash of its
    model-defining settings."""
    counters = counters or {}
    return {
        "round": counters.get("round"),
        "frames": counters.get("frames"),
        "updates": counters.get("updates"),
        "settings": short_hash(model_settings(cfg)),
    }


def short_hash(data: Any) -> str:
    """10 hex digits of the SHA-256 of ``data`` as canonical JSON."""
    text = json.dumps(strict_json(data), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def evaluation_name(eval_cfg: DictConfig | Mapping, seed: int, model: Mapping) -> str:
    """The name of an evaluation, ``<episodes>x<slots>_<hash>``: the budget, then a hash of
    every ``eval`` setting (less ``checkpoint``: ``model`` says which model), the seed and
    the model's identity (:func:`model_identity`). Equal names: the same test of the same
    model, hence the same numbers."""
    if isinstance(eval_cfg, DictConfig):
        eval_cfg = OmegaConf.to_container(eval_cfg, resolve=True)
    settings = {k: v for k, v in dict(eval_cfg).items() if k != "checkpoint"}
    budget = f"{int(eval_cfg['num_episodes'])}x{int(eval_cfg['episode_len'])}"
    return f"{budget}_{short_hash({'eval': settings, 'seed': int(seed), 'model': dict(model)})}"


def evaluation_budget(metrics: Mapping) -> int:
    """Slots simulated per test setting (episodes x slots) of a ``metrics.json`` dict."""
    budget = metrics.get("eval") or {}
    return int(budget.get("num_episodes", 0)) * int(budget.get("episode_len", 0))


def record_evaluation(run_dir: str | Path, metrics: Mapping) -> Path:
    """Keep an evaluation: ``evaluations/<name>.json`` always, and ``metrics.json`` unless
    that holds a larger evaluation (more episodes x slots per setting) of the same model,
    which stays (with a warning naming both). A ``metrics.json`` about to be replaced whose
    evaluation is not yet under ``evaluations/`` is copied there first. Returns the file of
    this evaluation under ``evaluations/``."""
    run_dir = Path(run_dir)
    own = run_dir / EVALUATIONS_DIR / f"{metrics['eval']['name']}.json"
    own.parent.mkdir(parents=True, exist_ok=True)
    write_json(own, metrics)
    path = run_dir / METRICS_NAME
    current = _read_json(path)
    larger = current is not None and evaluation_budget(current) > evaluation_budget(metrics)
    if larger and same_model(current, metrics):
        log.warning(
            "%s keeps the larger evaluation of this model (%s episodes x %s slots); this "
            "one (%s x %s) is in %s",
            path,
            current["eval"]["num_episodes"],
            current["eval"]["episode_len"],
            metrics["eval"]["num_episodes"],
            metrics["eval"]["episode_len"],
            own,
        )
        return own
    if current is not None:
        _keep_evaluation(run_dir, current)
    write_json(path, metrics)
    return own


def same_model(current: Mapping, new: Mapping) -> bool:
    """Whether two ``metrics.json`` dicts evaluate the same model: their ``eval.model``, or
    (a file written before evaluations had one) equal training counters."""
    old = (current.get("eval") or {}).get("model")
    if old is not None:
        return old == new["eval"]["model"]
    before = (current.get("train") or {}).get("counters")
    after = (new.get("train") or {}).get("counters")
    keys = ("round", "frames", "updates")
    return bool(before and after) and all(before.get(k) == after.get(k) for k in keys)


def _keep_evaluation(run_dir: Path, metrics: Mapping) -> None:
    """Copy a ``metrics.json`` dict to ``evaluations/`` unless its file is there already."""
    name = (metrics.get("eval") or {}).get("name")
    if name is None:  # written before evaluations were named
        name = f"earlier_{metrics.get('eval', {}).get('num_episodes', 0)}x"
        name += f"{metrics.get('eval', {}).get('episode_len', 0)}_{short_hash(metrics)}"
    path = run_dir / EVALUATIONS_DIR / f"{name}.json"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, metrics)


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except ValueError:
        return None
    return data if isinstance(data, dict) else None
