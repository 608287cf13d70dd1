"""Where a run's config becomes objects: the env stack, the LAA, the replay buffer, the
optimizer and its schedule, the logger, and the evaluation's baselines.

Training (:mod:`laa_rl.train`), evaluation (:mod:`laa_rl.evaluate`), the config checks
(:mod:`laa_rl.runs.validate`) and the jobs build them from here, so one config gives the same
objects everywhere. Every setting is read from the config as composed (``conf/``: the
defaults live there only); a missing key is an error.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import RandomPolicy
from torchrl.record.loggers import get_logger

from laa_rl import keys
from laa_rl.checks import check_flag, check_integer
from laa_rl.envs import make_env
from laa_rl.estimators.extrapolation import ExtrapolationEstimator
from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.estimators.laa import LAA
from laa_rl.estimators.simple import HoldEstimator
from laa_rl.estimators.ukf import UKFEstimator
from laa_rl.settings import LoggerSettings, TrainSettings, carries_lstm_state, eval_settings
from laa_rl.systems.config import SYSTEM_DEFAULTS, system_kwargs, system_name


def config_dict(cfg: Any) -> dict:
    """A config section as a plain, resolved ``dict`` (``{}`` for ``None``)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg) if cfg is not None else {}


# --------------------------------------------------------------------------- env and model
def make_run_env(cfg: DictConfig, *, num_envs: int, seed: int) -> EnvBase:
    """The config's env stack (``laa_rl.envs.make_env`` of its ``system``, ``network`` and
    ``age``), batched over ``num_envs`` and seeded ``seed``: every env of a run (the training
    rounds, the scale warm-up, the evaluation, the config checks, a checkpoint's dims)."""
    return make_env(
        config_dict(cfg.system),
        config_dict(cfg.network),
        config_dict(cfg.age),
        num_envs=num_envs,
        seed=seed,
        device=cfg.device,
    )


def system_dims(env: EnvBase) -> tuple[int, int]:
    """``(measurement_dim, target_dim)`` of the system under an env stack."""
    layer = env
    while True:  # the outermost env of the stack that is a system (it has the dims)
        dims = [inspect.getattr_static(layer, n, None) for n in ("measurement_dim", "target_dim")]
        if all(isinstance(d, int) for d in dims):
            return int(dims[0]), int(dims[1])
        if not isinstance(layer, TransformedEnv):
            raise ValueError(f"{type(env).__name__} holds no laa-rl system (no measurement_dim)")
        layer = layer.base_env


#: the estimator of a stored config written before ``estimator._target_`` (all of them were
#: the LAA): a checkpoint's config cannot be edited as conf/ can, so it is read as written
PRE_TARGET_ESTIMATOR = "laa_rl.estimators.LAA"


def make_laa(cfg: DictConfig, measurement_dim: int, target_dim: int) -> LAA:
    """The estimator of ``cfg.estimator`` (the LAA or a variant of it) for a system with
    these dims.

    The section is a ``_target_`` (``conf/estimator/laa.yaml``: ``laa_rl.estimators.LAA``
    with ``_partial_: true``; ``name`` is its label, not an argument), called with its own
    keys and completed with what the run knows, for each name its signature takes (all of
    them for a ``**kwargs``) that the section does not give itself: ``measurement_dim`` and
    ``target_dim``, the system's ``angle_components`` and ``invariant_components``, and
    ``carry_lstm_state`` (the train section's replay,
    :func:`laa_rl.settings.carries_lstm_state`). It must build an :class:`LAA` (a
    subclass is a variant: training and the checkpoints use the LAA's interface).

    Every setting is read from the config as composed (``conf/estimator/*.yaml``,
    ``conf/system/*.yaml``, ``conf/train/*.yaml``: the defaults live there only); a missing
    key is an error. A checkpoint's stored config written before ``estimator._target_``
    gets :data:`PRE_TARGET_ESTIMATOR`.
    """
    spec = {k: v for k, v in config_dict(cfg.estimator).items() if k != "name"}
    target = spec.setdefault("_target_", PRE_TARGET_ESTIMATOR)
    if not isinstance(target, str) or not target:
        raise ValueError(f"estimator._target_={target!r} must name an LAA class or factory")
    if "use_age" in spec:
        spec["use_age"] = check_flag("estimator.use_age", spec["use_age"])
    if "hidden_size" in spec:
        spec["hidden_size"] = check_integer("estimator.hidden_size", spec["hidden_size"], 1)
    for name in ("feature_scale", "delta_scale"):
        if name in spec:
            spec[name] = _opt_list(spec[name])
    run_knows = {
        "measurement_dim": measurement_dim,
        "target_dim": target_dim,
        "angle_components": list(cfg.system.get("angle_components") or []),
        "invariant_components": list(cfg.system.get("invariant_components") or []),
        "carry_lstm_state": carries_lstm_state(cfg.train.replay, cfg.train.replay_state),
    }
    try:
        partial = instantiate({**spec, "_partial_": True, "_convert_": "all"})
        laa = partial(**_taken(partial, run_knows))
    except Exception as err:
        raise ValueError(f"estimator._target_={target!r}: {type(err).__name__}: {err}") from err
    if not isinstance(laa, LAA):
        raise ValueError(
            f"estimator._target_={target!r} built a {type(laa).__name__}, not an LAA "
            "(laa_rl.estimators.LAA or a subclass of it)"
        )
    return laa


def _taken(partial: Any, offered: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of ``offered`` that a ``functools.partial``'s callable takes (by name,
    or all of them for a ``**kwargs``) and its keywords do not give already."""
    func = partial.func
    init = func.__init__ if isinstance(func, type) else func
    params = inspect.signature(init).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    given = set(partial.keywords)
    return {k: v for k, v in offered.items() if k not in given and (k in params or takes_all)}


# --------------------------------------------------------------------------- controls
def make_policy(policy_cfg: Any, env: EnvBase) -> Callable[[Any], Any]:
    """The controls that drive ``env`` (training, the scale warm-up, the evaluation).

    ``policy_cfg`` is the ``policy`` section (``conf/policy/``): ``None`` or a mapping with a
    ``_target_``, called with its other keys plus ``action_spec=env.action_spec`` when its
    signature names ``action_spec`` (TorchRL's ``RandomPolicy``, the default: the paper's
    exogenous driver) and ``env`` when it names ``env``. It returns a callable
    ``tensordict -> tensordict`` that writes the env's action: any TorchRL policy module,
    e.g. one loaded by :func:`load_policy` (``conf/policy/checkpoint.yaml``).
    """

    options = config_dict(policy_cfg)
    if not options:
        return RandomPolicy(env.action_spec)
    target = options.pop("_target_", None)
    if not isinstance(target, str) or not target:
        raise ValueError(f"policy._target_={target!r} must name a callable returning a policy")
    try:
        factory = get_object(target)
    except Exception as err:
        raise ValueError(
            f"policy._target_={target!r} cannot be imported ({type(err).__name__}: {err})"
        ) from err
    init = factory.__init__ if isinstance(factory, type) else factory
    try:
        named = set(inspect.signature(init).parameters)
    except (TypeError, ValueError):
        named = set()
    runtime = {"action_spec": env.action_spec, "env": env}
    options.update({k: v for k, v in runtime.items() if k in named and k not in options})
    policy = factory(**options)
    if not callable(policy):
        raise ValueError(f"policy._target_={target!r} returned {policy!r}, not a policy")
    return policy


def load_policy(path: str, key: str | None = None) -> torch.nn.Module:
    """A policy module saved with ``torch.save(module, path)`` (a ``TensorDictModule``, a
    ``ProbabilisticActor``), or ``torch.load(path)[key]`` when the file holds a dict; put in
    eval mode. Only load files you trust (``weights_only=False`` runs pickled code)."""
    file = Path(path)
    if not file.is_file():
        raise ValueError(f"policy.path={path!r} is not a file")
    loaded = torch.load(file, map_location="cpu", weights_only=False)
    if key is not None:
        if not isinstance(loaded, Mapping) or key not in loaded:
            found = sorted(loaded) if isinstance(loaded, Mapping) else type(loaded).__name__
            raise ValueError(f"policy.key={key!r} is not in {path} (it holds {found})")
        loaded = loaded[key]
    if not isinstance(loaded, torch.nn.Module):
        raise ValueError(
            f"policy.path={path!r} holds a {type(loaded).__name__}, expected a policy module "
            "saved with torch.save(module, path) (or give policy.key)"
        )
    return loaded.eval()


def check_policy(policy: Callable[[Any], Any], env: EnvBase) -> None:
    """That ``policy`` drives ``env``: on a reset tensordict it writes the env's action,
    within its spec (a ``ValueError`` naming the policy otherwise)."""
    td = env.reset()
    with torch.no_grad():
        try:
            out = policy(td)
        except Exception as err:
            raise ValueError(
                f"policy {type(policy).__name__} cannot act on this system's tensordict "
                f"({type(err).__name__}: {err}); it has keys {sorted(map(str, td.keys()))}"
            ) from err
    action = None if out is None else out.get(env.action_key, None)
    if action is None:
        raise ValueError(
            f"policy {type(policy).__name__} writes no {env.action_key!r} (the system's action)"
        )
    spec = env.action_spec
    if action.shape != spec.shape or not spec.is_in(action):
        raise ValueError(
            f"policy {type(policy).__name__} writes {env.action_key!r} of shape "
            f"{list(action.shape)} outside the system's action spec {type(spec).__name__} of "
            f"shape {list(spec.shape)}"
        )


def _opt_list(value: Any) -> list[float] | None:
    return None if value is None else [float(v) for v in value]


# --------------------------------------------------------------------------- replay and updates
def make_replay_buffer(train: TrainSettings | Mapping) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``LazyTensorStorage(train.buffer_size)``.

    Transition replay samples ``batch_size`` experiences uniformly; sequence replay samples
    ``batch_size // (seq_len - burn_in)`` slices of ``seq_len`` slots within one segment.
    ``train``: the settings, or a ``train`` section they are built from.
    """
    train = TrainSettings.from_config(train)
    if train.replay == "sequence":
        num_slices = max(1, train.batch_size // (train.seq_len - train.burn_in))
        sampler = SliceSampler(slice_len=train.seq_len, traj_key="traj", strict_length=True)
        batch = num_slices * train.seq_len
    else:
        sampler = RandomSampler()
        batch = train.batch_size
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(train.buffer_size), sampler=sampler, batch_size=batch
    )


def make_optimizer(model: torch.nn.Module, train: TrainSettings | Mapping) -> torch.optim.Optimizer:
    """``train.optimizer`` (a ``_partial_`` ``_target_``, by default ``torch.optim.Adam``:
    Adam with the paper's coupled L2 weight decay) completed with the model's parameters,
    ``lr=train.lr`` and ``weight_decay=train.weight_decay``."""
    train = TrainSettings.from_config(train)
    target = train.optimizer["_target_"]
    try:
        partial = instantiate({**train.optimizer, "_partial_": True})
        optimizer = partial(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    except Exception as err:
        raise ValueError(f"train.optimizer._target_={target!r}: {err}") from err
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ValueError(
            f"train.optimizer._target_={target!r} built a {type(optimizer).__name__}, "
            "not a torch.optim.Optimizer"
        )
    return optimizer


def scheduled_lr(train: TrainSettings, update: int, total_updates: int) -> float:
    """Learning rate of gradient step ``update`` (0-based): ``constant`` (the paper) or
    ``cosine`` from ``train.lr`` down to ``train.lr_min`` over the planned
    ``total_updates``.

    A pure function of the step counter, so a resumed run follows the same schedule.
    """
    if train.lr_schedule == "constant":
        return train.lr
    frac = min(update / max(total_updates, 1), 1.0)
    return train.lr_min + (train.lr - train.lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set the learning rate of every parameter group."""
    for group in optimizer.param_groups:
        group["lr"] = lr


def make_logger(cfg: DictConfig, run_dir: Path):
    """A ``torchrl.record.loggers`` logger (``logger.backend``: csv, tensorboard, wandb, none)."""
    settings = LoggerSettings.from_config(cfg.logger)
    if not settings.enabled:
        return None
    backend, kwargs = settings.backend, {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"project": settings.project, "dir": str(run_dir)}
    return get_logger(backend, logger_name=str(run_dir / "logs"), experiment_name="laa", **kwargs)


# --------------------------------------------------------------------------- baselines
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
