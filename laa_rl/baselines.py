"""The evaluation's baselines: which a run scores (:func:`baseline_names`), each built by
name (:data:`BASELINES`) or from a ``_target_`` entry completed with the keys, the dims and
the system's model (:func:`make_baseline`), and one of every estimator per age key
(:func:`eval_estimators`). docs/systems.md has the entries' contract.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from hydra.utils import instantiate
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase

from laa_rl import keys
from laa_rl.checks import check_flag
from laa_rl.estimators.extrapolation import ExtrapolationEstimator
from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.estimators.simple import HoldEstimator
from laa_rl.estimators.ukf import UKFEstimator
from laa_rl.settings import eval_settings
from laa_rl.systems.config import SYSTEM_DEFAULTS, system_kwargs, system_name


def _hold(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
    return HoldEstimator(dims[1], dims[0], age_key=age_key, out_key=out_key)


def _extrapolation(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
    """Dead reckoning of any system: the last two fresh packets' rate, extrapolated over the
    age (:class:`~laa_rl.estimators.ExtrapolationEstimator`), angles wrapped."""
    angles = [int(i) for i in (system.get("angle_components") or [])]
    return ExtrapolationEstimator(
        dims[1], dims[0], angle_components=angles, age_key=age_key, out_key=out_key
    )


def _model_filter(name: str, expected: str, estimator_cls: Callable, control_model: str):
    """The factory of a model-based filter of the system ``expected``, built with that
    system's ``env`` block (its physical parameters, as ``params=``) and ``control_model``."""

    def make(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
        if system_name(system) != expected:
            raise ValueError(f"{name} needs system {expected}, got {system_name(system)!r}")
        params = system_kwargs(system)
        return estimator_cls(control_model, age_key=age_key, out_key=out_key, params=params)

    return make


def _kalman(control_model: str):
    return _model_filter(
        f"kalman_{control_model}", "linear_vehicle", KalmanFilterEstimator, control_model
    )


def _ukf(control_model: str):
    return _model_filter(f"ukf_{control_model}", "cartpole", UKFEstimator, control_model)


#: baseline name -> factory(system_cfg, (measurement_dim, target_dim), age_key, out_key)
BASELINES: dict[str, Callable] = {
    "hold": _hold,
    "extrapolation": _extrapolation,
    "kalman_noise": _kalman("noise"),
    "kalman_held": _kalman("held"),
    "kalman_known": _kalman("known"),
    "ukf_held": _ukf("held"),
    "ukf_known": _ukf("known"),
}


#: what a baseline entry may be: a name of :data:`BASELINES`, or a mapping with a
#: ``_target_`` (docs/systems.md)
BaselineEntry = str | Mapping


def baseline_label(entry: BaselineEntry) -> str:
    """The name a baseline is scored under: the string itself, or a mapping's ``name`` (else
    its ``_target_``'s last part, lower case)."""
    if isinstance(entry, str):
        return entry
    if not isinstance(entry, Mapping) or not isinstance(entry.get("_target_"), str):
        raise ValueError(
            f"a baseline is a name of {sorted(BASELINES)} or a mapping with a _target_, got "
            f"{entry!r}"
        )
    return str(entry.get("name") or entry["_target_"].rpartition(".")[2].lower())


def system_model(system: Mapping) -> tuple[str | None, dict[str, Any]]:
    """The system's model a filter is completed with, and where it came from: its ``model``
    mapping (``_target_`` entries in it instantiated, e.g. a ``transition``; one with a
    ``_target_`` itself is the object passed as ``model=``), else its
    ``env`` block (the paper's systems: the physical parameters their filters share with the
    env), else none: ``("model" | "env" | None, mapping)``."""
    if isinstance(system.get("model"), Mapping):
        model = dict(system["model"])
        if "_target_" in model:  # the model as one object (a filter's ``model=``)
            return "model", {"model": _instantiated("system.model", model)}
        return "model", {k: _instantiated(f"system.model.{k}", v) for k, v in model.items()}
    if isinstance(system.get("env"), Mapping):
        return "env", dict(system["env"])
    return None, {}


def _instantiated(setting: str, value: Any) -> Any:
    """``value``, or the object it names when it is a mapping with a ``_target_``."""
    if not (isinstance(value, Mapping) and "_target_" in value):
        return value
    try:
        return instantiate(dict(value))
    except Exception as err:
        raise ValueError(f"{setting} (_target_={value['_target_']!r}): {err}") from err


def _target_baseline(entry: Mapping, system: Mapping, dims: tuple[int, int], age_key, out_key):
    """A ``_target_`` baseline: Hydra ``instantiate`` of the entry (``_partial_: true``
    leaves a partial), completed with ``age_key``, ``out_key``, the dims its signature
    names (``measurement_dim``, ``target_dim``) and the system's model
    (:func:`system_model`): a ``model`` mapping's names its signature takes (all of them for
    a ``**kwargs``); an ``env`` block as ``params=`` when the signature takes ``params`` (the
    filters of the paper's systems), else by name as a ``model`` mapping. A key the entry
    gives itself is never overridden."""
    options = {k: v for k, v in entry.items() if k != "name"}
    label = baseline_label(entry)
    try:
        built = instantiate(options)
    except Exception as err:
        raise ValueError(f"baseline {label} (_target_={entry['_target_']!r}): {err}") from err
    if not callable(built) or isinstance(built, TensorDictModuleBase):
        return built
    func = built.func if hasattr(built, "func") else built
    init = func.__init__ if isinstance(func, type) else func
    params = inspect.signature(init).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    given = set(getattr(built, "keywords", {}) or {})
    named = {"measurement_dim": dims[0], "target_dim": dims[1]}
    extra = {k: v for k, v in named.items() if k in params and k not in given}
    source, model = system_model(system)
    if source == "env" and "params" in params:
        if "params" not in given:
            extra["params"] = model
        model = {}
    model = {k: v for k, v in model.items() if k not in given and k not in named}
    extra.update({k: v for k, v in model.items() if k in params or takes_all})
    return built(age_key=age_key, out_key=out_key, **extra)


def make_baseline(
    name: BaselineEntry,
    system: Mapping,
    dims: tuple[int, int],
    age_key: str,
    out_key: str | None = None,
):
    """Build the baseline ``name`` (a name of :data:`BASELINES` or a ``_target_`` mapping)
    reading ``age_key``, writing ``out_key`` (default ``f"estimate_{label}"``)."""
    label = baseline_label(name)
    out_key = f"{keys.ESTIMATE}_{label}" if out_key is None else out_key
    if not isinstance(name, str):
        return _target_baseline(name, system, dims, age_key, out_key)
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {sorted(BASELINES)}")
    return BASELINES[name](system, dims, age_key, out_key)


def _entry(entry: Any) -> BaselineEntry:
    return dict(entry) if isinstance(entry, Mapping) else str(entry)


def baseline_names(cfg) -> list[BaselineEntry]:
    """The baselines of a run: ``eval.baselines`` (a list, one entry, or a mapping from system
    name to either), else ``system.baselines`` (``system.baselines_known_control`` with known
    control). An entry is a name of :data:`BASELINES` or a ``_target_`` mapping
    (:func:`make_baseline`), e.g. ``{_target_: laa_rl.estimators.UKFEstimator, _partial_:
    true, control_model: held}``, completed with the keys and the system's model."""
    name = system_name(cfg.system)
    chosen = eval_settings(cfg).baselines
    if chosen is not None:
        if isinstance(chosen, Mapping) and "_target_" in chosen:
            chosen = [chosen]  # one _target_ baseline
        elif isinstance(chosen, Mapping):
            if name not in chosen:
                raise ValueError(
                    f"eval.baselines has no entry for system {name!r}; it has {sorted(chosen)}"
                )
            chosen = chosen[name]
        names = [chosen] if isinstance(chosen, str) else [_entry(n) for n in chosen]
    else:
        known = check_flag("age.known_control", cfg.age.get("known_control", False))
        default = "baselines_known_control" if known else "baselines"
        chosen = cfg.system.get(default)
        chosen = SYSTEM_DEFAULTS[default] if chosen is None else chosen
        names = [_entry(n) for n in OmegaConf.to_container(OmegaConf.create(list(chosen)))]
    labels = [baseline_label(n) for n in names]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two baselines share a name: {labels} (give each a name)")
    unknown = [n for n in names if isinstance(n, str) and n not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; known: {sorted(BASELINES)}")
    return names


def eval_estimators(
    laa: TensorDictModuleBase | None,
    names: Sequence[BaselineEntry],
    system: Mapping,
    dims: tuple[int, int],
    age_keys: Sequence[str],
) -> dict[tuple[str, str], TensorDictModuleBase]:
    """One instance of every estimator per age key, ``{(name, age_key): module}``.

    Each writes ``f"estimate_{name}_{age_key}"`` (so all coexist in one rollout) and keeps its
    own recurrent state; ``laa`` (if given) is cloned with the age key as ``"laa"``.
    """
    estimators: dict[tuple[str, str], TensorDictModuleBase] = {}
    for age_key in age_keys:
        if age_key not in keys.AGE_KEYS:
            raise ValueError(f"eval.age_keys entry {age_key!r} is not one of {keys.AGE_KEYS}")
        if laa is not None:
            out_key = f"{keys.ESTIMATE}_laa_{age_key}"
            estimators[("laa", age_key)] = laa.clone(out_key=out_key, age_key=age_key).eval()
        for name in names:
            label = baseline_label(name)
            out_key = f"{keys.ESTIMATE}_{label}_{age_key}"
            estimators[(label, age_key)] = make_baseline(name, system, dims, age_key, out_key)
    return estimators
