"""Where a run's config becomes objects: the env stack, the LAA, the replay buffer, the
optimizer and its schedule, the logger, and the evaluation's baselines.

Training (:mod:`laa_rl.train`), evaluation (:mod:`laa_rl.evaluate`), the config checks
(:mod:`laa_rl.validate`) and the jobs build them from here, so one config gives the same
objects everywhere. Every setting is read from the config as composed (``conf/``: the
defaults live there only); a missing key is an error.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.envs import EnvBase, TransformedEnv

from laa_rl import keys
from laa_rl.checks import check_choice, check_flag, check_integer, check_number
from laa_rl.estimators.laa import LAA

REPLAY_MODES = ("transition", "sequence")
REPLAY_STATES = ("stored", "zero")
RESUME_MODES = ("auto", True, False)


def config_dict(cfg: Any) -> dict:
    """A config section as a plain, resolved ``dict`` (``{}`` for ``None``)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg) if cfg is not None else {}


#: the train settings that are flags (true/false)
TRAIN_FLAGS = ("enabled", "save_buffer", "progress")


def validate_train_cfg(tcfg: MutableMapping) -> None:
    """``ValueError`` naming the first ``train.*`` setting out of its range (the sizes, the
    episode plan, the warm-up, the update rate and the optimizer's, ``resume``,
    ``max_grad_norm``, ``snapshot_updates``).

    The flags (:data:`TRAIN_FLAGS`, and ``resume``'s true/false) are normalised in place to
    bools: ``progress: no`` (YAML 1.1's false, a string on the command line) becomes
    ``False``, where Python's truth would read it as true.
    """
    for name in ("num_envs", "episodes", "episode_len", "chunk_len", "batch_size", "buffer_size"):
        check_integer(f"train.{name}", tcfg[name], 1)
    check_integer("train.scaling_envs", tcfg["scaling_envs"], 1)
    check_integer("train.scaling_warmup", tcfg["scaling_warmup"], 2)
    check_integer("train.learning_starts", tcfg["learning_starts"], 0)
    check_integer("train.checkpoint_every", tcfg["checkpoint_every"], 0)
    if "seq_len" in tcfg:
        check_integer("train.seq_len", tcfg["seq_len"], 1)
        check_integer("train.burn_in", tcfg["burn_in"], 0)
    factor = tcfg.get("episode_len_mean_ages")
    if factor is not None:
        check_number("train.episode_len_mean_ages", factor, strict=True, hint=" (or null: off)")
    min_len = tcfg.get("episode_len_min")
    integral = isinstance(min_len, (int, float)) and float(min_len).is_integer()
    if min_len is not None and (isinstance(min_len, bool) or not integral or min_len < 1):
        raise ValueError(
            f"train.episode_len_min={min_len} must be an integer >= 1 (slots; or null: none)"
        )
    check_number("train.updates_per_step", tcfg["updates_per_step"])
    lr = check_number("train.lr", tcfg["lr"], strict=True)
    check_number("train.weight_decay", tcfg["weight_decay"])
    lr_min = tcfg.get("lr_min", 0.0)
    hint = f" (train.lr={lr:g}: the cosine schedule falls from train.lr to train.lr_min)"
    check_number("train.lr_min", lr_min, maximum=lr, hint=hint)
    for name in TRAIN_FLAGS:
        if name in tcfg:
            tcfg[name] = check_flag(f"train.{name}", tcfg[name])
    resume = tcfg["resume"]
    if resume != "auto":
        try:
            tcfg["resume"] = check_flag("train.resume", resume)
        except ValueError:
            raise ValueError(f"train.resume={resume!r} is not one of {RESUME_MODES}") from None
    norm = tcfg.get("max_grad_norm")
    if norm is not None:
        check_number("train.max_grad_norm", norm, strict=True, hint=" (or null: no clipping)")
    check_snapshot_updates(tcfg.get("snapshot_updates"))


def check_snapshot_updates(milestones: Any) -> list[int]:
    """``train.snapshot_updates`` as a list of gradient-step counts, each an integer >= 1,
    strictly increasing (``null`` or ``[]``: none), else a ``ValueError`` naming it."""
    if milestones is None:
        return []
    if OmegaConf.is_config(milestones):
        milestones = OmegaConf.to_container(milestones, resolve=True)
    example = "e.g. [16000, 32000]"
    if not isinstance(milestones, (list, tuple)):
        raise ValueError(
            f"train.snapshot_updates={milestones!r} must be a list of gradient-step counts, "
            f"{example} ([] or null: no snapshots)"
        )
    counts = [check_integer(f"train.snapshot_updates[{i}]", u, 1) for i, u in enumerate(milestones)]
    if any(a >= b for a, b in zip(counts, counts[1:], strict=False)):
        raise ValueError(
            f"train.snapshot_updates={list(milestones)} must be strictly increasing, {example}"
        )
    return counts


# --------------------------------------------------------------------------- env and model
def make_train_env(cfg: DictConfig, *, num_envs: int, seed: int) -> EnvBase:
    """The env stack of the config (``laa_rl.envs.make_env``), batched over ``num_envs``."""
    from laa_rl.envs import make_env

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


def make_laa(cfg: DictConfig, measurement_dim: int, target_dim: int) -> LAA:
    """The LAA of ``cfg.estimator`` for a system with these dims.

    Every setting is read from the config as composed (``conf/estimator/*.yaml``,
    ``conf/system/*.yaml``, ``conf/train/*.yaml``: the defaults live there only); a missing
    key is an error. A checkpoint's stored config gets the settings added after it was
    written from :data:`laa_rl.evaluate.CHECKPOINT_BACKFILL`.
    """
    est = cfg.estimator
    replay_state = cfg.train["replay_state"]
    check_choice("train.replay_state", replay_state, REPLAY_STATES)
    replay = cfg.train["replay"]
    check_choice("train.replay", replay, REPLAY_MODES)
    return LAA(
        measurement_dim,
        target_dim,
        use_age=check_flag("estimator.use_age", est.use_age),
        age_key=str(est.age_key),
        hidden_size=check_integer("estimator.hidden_size", est.hidden_size, 1),
        parameterisation=str(est.parameterisation),
        feature_scale=_opt_list(est["feature_scale"]),
        delta_scale=_opt_list(est["delta_scale"]),
        angle_components=list(cfg.system.get("angle_components") or []),
        invariant_components=list(cfg.system.get("invariant_components") or []),
        age_transform=str(est.age_transform),
        age_scale=float(est.age_scale),
        carry_lstm_state=not (replay == "transition" and replay_state == "zero"),
        increment_scale=str(est["increment_scale"]),
    )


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
    from torchrl.envs.utils import RandomPolicy

    options = config_dict(policy_cfg)
    if not options:
        return RandomPolicy(env.action_spec)
    target = options.pop("_target_", None)
    if not isinstance(target, str) or not target:
        raise ValueError(f"policy._target_={target!r} must name a callable returning a policy")
    from hydra.utils import get_object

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
def make_replay_buffer(tcfg: DictConfig | Mapping) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``LazyTensorStorage(buffer_size)``.

    Transition replay samples ``batch_size`` experiences uniformly; sequence replay samples
    ``batch_size // (seq_len - burn_in)`` slices of ``seq_len`` slots within one segment.
    """
    size = int(tcfg["buffer_size"])
    if size < 1:
        raise ValueError(f"train.buffer_size={size} must be >= 1")
    if tcfg["replay"] == "sequence":
        seq_len, burn_in = int(tcfg["seq_len"]), int(tcfg["burn_in"])
        if not 0 <= burn_in < seq_len <= int(tcfg["chunk_len"]):
            raise ValueError(
                f"need 0 <= train.burn_in ({burn_in}) < train.seq_len ({seq_len}) "
                f"<= train.chunk_len ({tcfg['chunk_len']})"
            )
        num_slices = max(1, int(tcfg["batch_size"]) // (seq_len - burn_in))
        sampler = SliceSampler(slice_len=seq_len, traj_key="traj", strict_length=True)
        batch = num_slices * seq_len
    else:
        sampler = RandomSampler()
        batch = int(tcfg["batch_size"])
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(size), sampler=sampler, batch_size=batch
    )


#: the optimizer a train section without ``optimizer`` gets (configs written before it)
DEFAULT_OPTIMIZER = {"_target_": "torch.optim.Adam", "_partial_": True}


def make_optimizer(model: torch.nn.Module, tcfg: DictConfig | Mapping) -> torch.optim.Optimizer:
    """``train.optimizer`` (a ``_partial_`` ``_target_``, by default ``torch.optim.Adam``:
    Adam with the paper's coupled L2 weight decay) completed with the model's parameters,
    ``lr=train.lr`` and ``weight_decay=train.weight_decay``."""
    from hydra.utils import instantiate

    spec = config_dict(tcfg.get("optimizer")) or dict(DEFAULT_OPTIMIZER)
    if not isinstance(spec.get("_target_"), str):
        raise ValueError(
            f"train.optimizer={spec!r} must be a _target_ mapping, e.g. "
            "{_target_: torch.optim.AdamW, _partial_: true}"
        )
    try:
        partial = instantiate({**spec, "_partial_": True})
        optimizer = partial(
            model.parameters(), lr=float(tcfg["lr"]), weight_decay=float(tcfg["weight_decay"])
        )
    except Exception as err:
        raise ValueError(f"train.optimizer._target_={spec['_target_']!r}: {err}") from err
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ValueError(
            f"train.optimizer._target_={spec['_target_']!r} built a {type(optimizer).__name__}, "
            "not a torch.optim.Optimizer"
        )
    return optimizer


def scheduled_lr(tcfg: Mapping, update: int, total_updates: int) -> float:
    """Learning rate of gradient step ``update`` (0-based): ``constant`` (the paper) or
    ``cosine`` from ``lr`` down to ``lr_min`` over the planned ``total_updates``.

    A pure function of the step counter, so a resumed run follows the same schedule.
    """
    lr, schedule = float(tcfg["lr"]), tcfg.get("lr_schedule", "constant")
    if schedule == "constant":
        return lr
    if schedule != "cosine":
        raise ValueError(f"train.lr_schedule={schedule!r} is not one of ('constant', 'cosine')")
    lr_min = float(tcfg.get("lr_min", 0.0))
    frac = min(update / max(total_updates, 1), 1.0)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set the learning rate of every parameter group."""
    for group in optimizer.param_groups:
        group["lr"] = lr


def make_logger(cfg: DictConfig, run_dir: Path):
    """A ``torchrl.record.loggers`` logger (``logger.backend``: csv, tensorboard, wandb, none)."""
    from torchrl.record.loggers import get_logger

    backend = cfg.logger.backend
    if backend in (None, "", "none"):
        return None
    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"project": cfg.logger.project, "dir": str(run_dir)}
    return get_logger(backend, logger_name=str(run_dir / "logs"), experiment_name="laa", **kwargs)


# --------------------------------------------------------------------------- baselines
def _hold(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
    from laa_rl.estimators.simple import HoldEstimator

    return HoldEstimator(dims[1], dims[0], age_key=age_key, out_key=out_key)


def _kalman_cls():
    from laa_rl.estimators.kalman import KalmanFilterEstimator

    return KalmanFilterEstimator


def _ukf_cls():
    from laa_rl.estimators.ukf import UKFEstimator

    return UKFEstimator


def _model_filter(name: str, system_name: str, estimator_cls: Callable, control_model: str):
    """The factory of a model-based filter of ``system_name``, built with that system's
    ``env`` block (its physical parameters, as ``params=``) and ``control_model``."""

    def make(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
        from laa_rl.envs import system_kwargs
        from laa_rl.envs import system_name as name_of

        if name_of(system) != system_name:
            raise ValueError(f"{name} needs system {system_name}, got {name_of(system)!r}")
        params = system_kwargs(system)
        return estimator_cls()(control_model, age_key=age_key, out_key=out_key, params=params)

    return make


def _kalman(control_model: str):
    return _model_filter(f"kalman_{control_model}", "linear_vehicle", _kalman_cls, control_model)


def _ukf(control_model: str):
    return _model_filter(f"ukf_{control_model}", "cartpole", _ukf_cls, control_model)


#: baseline name -> factory(system_cfg, (measurement_dim, target_dim), age_key, out_key)
BASELINES: dict[str, Callable] = {
    "hold": _hold,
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
    from hydra.utils import instantiate

    if isinstance(system.get("model"), Mapping):
        model = dict(system["model"])
        if "_target_" in model:  # the model as one object (a filter's ``model=``)
            return "model", {"model": _instantiated("system.model", model, instantiate)}
        return "model", {
            k: _instantiated(f"system.model.{k}", v, instantiate) for k, v in model.items()
        }
    if isinstance(system.get("env"), Mapping):
        return "env", dict(system["env"])
    return None, {}


def _instantiated(setting: str, value: Any, instantiate: Callable) -> Any:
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
    from hydra.utils import instantiate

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
    from laa_rl.envs import SYSTEM_DEFAULTS, system_name

    name = system_name(cfg.system)
    chosen = cfg.eval.baselines
    if chosen is not None:
        if OmegaConf.is_config(chosen):
            chosen = OmegaConf.to_container(chosen, resolve=True)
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
        if age_key not in (keys.AGE, keys.NOISY_AGE):
            raise ValueError(f"eval.age_keys entry {age_key!r} is not one of ('age', 'noisy_age')")
        if laa is not None:
            out_key = f"{keys.ESTIMATE}_laa_{age_key}"
            estimators[("laa", age_key)] = laa.clone(out_key=out_key, age_key=age_key).eval()
        for name in names:
            label = baseline_label(name)
            out_key = f"{keys.ESTIMATE}_{label}_{age_key}"
            estimators[(label, age_key)] = make_baseline(name, system, dims, age_key, out_key)
    return estimators
