"""Where a run's config becomes objects: the env stack, the LAA, the replay buffer, the
optimizer and its schedule, the logger and the policy (the evaluation's baselines:
:mod:`laa_rl.baselines`).

Training (:mod:`laa_rl.train`), evaluation (:mod:`laa_rl.evaluate`), the config checks
(:mod:`laa_rl.runs.validate`) and the jobs build them from here, so one config gives the same
objects everywhere. Every setting is read from the config as composed (``conf/``: the
defaults live there only); a missing key is an error.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from hydra.utils import get_object, instantiate
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import RandomPolicy
from torchrl.record.loggers import get_logger

from laa_rl.checks import check_flag, check_integer
from laa_rl.envs import make_env
from laa_rl.estimators.laa import LAA
from laa_rl.settings import LoggerSettings, TrainSettings, carries_lstm_state


def config_dict(cfg: Any) -> dict:
    """A config section as a plain, resolved ``dict`` (``{}`` for ``None``)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg) if cfg is not None else {}


# --------------------------------------------------------------------------- env and model
def make_run_env(
    cfg: DictConfig, *, num_envs: int, seed: int, network: Mapping | None = None
) -> EnvBase:
    """The config's env stack (``laa_rl.envs.make_env`` of its ``system``, ``network`` and
    ``age``), batched over ``num_envs`` and seeded ``seed``: every env of a run (the training
    rounds, the scale warm-up, the evaluation, the config checks, a checkpoint's dims).
    ``network``: a plain mapping in place of ``cfg.network`` (an ensemble's per-env ``p``
    and ``q`` lists, thousands of entries, which an OmegaConf node would wrap one by one)."""
    return make_env(
        config_dict(cfg.system),
        config_dict(cfg.network) if network is None else dict(network),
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
