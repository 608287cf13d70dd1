"""The estimator of a checkpoint, configured from the checkpoint alone, for online use.

A checkpoint (:mod:`laa_rl.storage.checkpoint`) stores the run's resolved config; the system (its
``dt`` and physical parameters), the age settings (``known_control``) and the LAA's
settings come from there, never from the caller, so the online model is the one that was
trained and evaluated. The shipped reference models are named in
``outputs/reference/models.json`` (``name`` -> ``checkpoint``, a path relative to the
repository root).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from laa_rl import keys
from laa_rl.baselines import BASELINES, make_baseline
from laa_rl.factories import make_laa
from laa_rl.online.error_table import ERROR_FILE_NAME, read_error_file
from laa_rl.storage.checkpoint import (
    CheckpointError,
    apply_model,
    checkpoint_file,
    load_checkpoint,
)
from laa_rl.systems.config import system_dt

#: where the reference index lives, relative to the repository root
MODELS_INDEX = Path("outputs") / "reference" / "models.json"
REPO_ROOT = Path(__file__).resolve().parents[2]


def checkpoint_of_name(name: str, models: str | Path | None = None) -> Path:
    """The checkpoint of the model ``name`` in the index ``models`` (default: the
    repository's ``outputs/reference/models.json``); ``ValueError`` listing a few names
    when it is not there."""
    index = Path(models) if models is not None else REPO_ROOT / MODELS_INDEX
    if not index.is_file():
        raise FileNotFoundError(f"model index not found: {index} (pass models=<models.json>)")
    entries = json.loads(index.read_text())
    by_name = {str(e["name"]): e for e in entries}
    if name not in by_name:
        raise ValueError(
            f"no model named {name!r} in {index}; it has {len(by_name)}, e.g. {sorted(by_name)[:4]}"
        )
    path = Path(by_name[name]["checkpoint"])
    root = index.resolve().parents[2] if not path.is_absolute() else Path("/")
    return root / path


def model_config(ckpt: Mapping, path: Path):
    """The checkpoint's stored config, as a DictConfig."""
    stored = ckpt.get("config")
    if not stored:
        raise CheckpointError(f"{path} stores no config: it cannot be used online")
    return OmegaConf.create(dict(stored))


def estimator_from_checkpoint(
    path: str | Path, estimator: str = "laa", *, age_key: str = keys.AGE
) -> tuple[Any, dict]:
    """``(module, info)``: the checkpoint's LAA with its weights (``estimator="laa"``) or
    one of the baselines (:data:`laa_rl.baselines.BASELINES`, built for its system), and
    ``info``: ``dt``, ``known_control``, ``system``, ``measurement_dim``, ``target_dim``,
    ``components``, ``checkpoint``."""
    path = checkpoint_file(path)
    ckpt = load_checkpoint(path)
    cfg = model_config(ckpt, path)
    signature = ckpt["signature"]
    dims = int(signature["measurement_dim"]), int(signature["target_dim"])
    system = OmegaConf.to_container(cfg.system, resolve=True)
    if estimator == "laa":
        module = make_laa(cfg, *dims)
        apply_model(ckpt, path, cfg, module)
        module = module.eval()
    elif estimator in BASELINES:
        module = make_baseline(estimator, system, dims, age_key, keys.ESTIMATE)
    else:
        raise ValueError(f"estimator={estimator!r} is not 'laa' nor one of {sorted(BASELINES)}")
    info = {
        "checkpoint": str(path),
        "system": str(system["name"]),
        "dt": slot_seconds(system),
        "known_control": bool(cfg.age.get("known_control", False)),
        "measurement_dim": dims[0],
        "target_dim": dims[1],
        "components": [str(c) for c in system["components"]],
    }
    return module, info


def slot_seconds(system: Mapping) -> float:
    """The system's slot length in seconds (:func:`laa_rl.systems.config.system_dt`); a
    ``ValueError`` for a system whose config gives none (the online estimator turns
    seconds into slots with it)."""
    dt = system_dt(system)
    if dt is None:
        raise ValueError(
            f"system {system.get('name')!r} gives no slot length: set system.slot_seconds "
            "(seconds per slot) in its config to estimate it online"
        )
    return dt


def error_table_beside(path: Path, estimator: str):
    """The ``estimator``'s table of the ``error_by_age.json`` beside checkpoint ``path``
    (``None`` when there is no file or no table for it)."""
    file = Path(path).parent / ERROR_FILE_NAME
    if not file.is_file():
        return None
    return read_error_file(file)["tables"].get(estimator)


def online_from_checkpoint(
    cls,
    path: str | Path,
    *,
    estimator: str = "laa",
    age_key: str = keys.AGE,
    **kwargs: Any,
):
    """An ``cls`` (:class:`~laa_rl.online.OnlineEstimator`) around the checkpoint's model."""
    module, info = estimator_from_checkpoint(path, estimator, age_key=age_key)
    description = (
        f"{estimator} of {info['checkpoint']} (system {info['system']}, "
        f"measurement_dim={info['measurement_dim']})"
    )
    online = cls(
        module,
        dt=info["dt"],
        measurement_dim=info["measurement_dim"],
        known_control=info["known_control"],
        error_table=error_table_beside(Path(info["checkpoint"]), estimator),
        description=description,
        components=info["components"],
        **kwargs,
    )
    online.info = info
    return online
