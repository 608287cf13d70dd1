"""Check a whole composed config before any work, naming each setting as the user wrote it.

:func:`validate_config` runs before a job trains or evaluates anything (``scripts/run.py``
calls it through :func:`laa_rl.jobs.run`), so a bad ``eval`` setting is refused in seconds,
not after an hour of training. Most checks build the object the setting is for, once and
small (the env stack with one env, the LAA, the replay buffer, the loss, every baseline of
every age key, the env of every test network), so each range is written once, in the
constructor that needs it; this module adds the name of the setting to the error::

    eval.num_episodes=-3 must be an integer >= 1
    eval.networks[0]={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: p=0.5 >= q=0.3 ...
    eval.baselines=['ukf_held'] on system linear_vehicle: ukf_held needs system cartpole ...

A training budget that cannot make a single gradient update (its frames never fill
``train.learning_starts``) is refused; ``train.updates_per_step=0`` (no updates, asked for)
is allowed with a warning.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "none", None)
AGE_KEYS = ("age", "noisy_age")

log = logging.getLogger(__name__)


def validate_config(cfg: DictConfig) -> None:
    """``ValueError`` naming the first bad setting of ``cfg`` (see the module docstring)."""
    _check_run(cfg)
    if cfg.train.enabled:
        _check_train_budget(cfg)
    _check_eval_budget(cfg.eval)
    dims = _check_env(cfg)
    if cfg.estimator.age_key not in AGE_KEYS:
        raise ValueError(f"estimator.age_key={cfg.estimator.age_key!r} is not one of {AGE_KEYS}")
    laa = _named("estimator", None, lambda: _make_laa(cfg, dims))
    if cfg.train.enabled:
        _check_training_parts(cfg, laa)
        _check_updates(cfg)
    _check_eval_parts(cfg, dims)


# --------------------------------------------------------------------------- helpers
def integer(name: str, value: Any, minimum: int | None = None) -> int:
    """``value`` as an int (``8``, ``8.0``; not ``True`` or ``"8"``), else a ``ValueError``
    that names the setting: ``eval.num_episodes=-3 must be an integer >= 1``."""
    ok = not isinstance(value, bool) and (
        isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    )
    if not ok or (minimum is not None and value < minimum):
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{name}={value!r} must be an integer{bound}")
    return int(value)


def number(name: str, value: Any, *, minimum: float = 0.0, strict: bool = False) -> float:
    """``value`` as a finite float ``>= minimum`` (``> minimum`` with ``strict``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        bound = f"> {minimum:g}" if strict else f">= {minimum:g}"
        raise ValueError(f"{name}={value!r} must be a finite number {bound}")
    return float(value)


def _named(name: str, value: Any, build: Callable[[], Any]) -> Any:
    """``build()``, with ``name=value`` put in front of the message of a bad-value error."""
    try:
        return build()
    except (ValueError, TypeError, KeyError) as err:
        shown = "" if value is None else f"={_container(value)}"
        raise ValueError(f"{name}{shown}: {_message(err)}") from err


def _message(err: BaseException) -> str:
    return err.args[0] if len(err.args) == 1 and isinstance(err.args[0], str) else str(err)


# --------------------------------------------------------------------------- sections
def _check_run(cfg: DictConfig) -> None:
    integer("seed", cfg.seed, 0)
    if cfg.get("num_threads") is not None:
        integer("num_threads", cfg.num_threads, 1)
    device = _named("device", cfg.device, lambda: torch.device(str(cfg.device)))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r}: torch sees no CUDA device here; use device=cpu")
    backend = cfg.logger.backend
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"logger.backend={backend!r} is not one of {LOGGER_BACKENDS}")
    if not isinstance(cfg.get("allow_config_change", False), bool):
        raise ValueError(f"allow_config_change={cfg.allow_config_change!r} must be true or false")


def _check_train_budget(cfg: DictConfig) -> None:
    """The sizes and rates of the training run."""
    t = cfg.train
    for name in ("num_envs", "episodes", "episode_len", "chunk_len", "batch_size"):
        integer(f"train.{name}", t[name], 1)
    integer("train.buffer_size", t.buffer_size, 1)
    integer("train.scaling_envs", t.scaling_envs, 1)
    integer("train.scaling_warmup", t.scaling_warmup, 2)
    integer("train.learning_starts", t.learning_starts, 0)
    integer("train.checkpoint_every", t.checkpoint_every, 0)
    number("train.updates_per_step", t.updates_per_step)
    number("train.lr", t.lr, strict=True)
    number("train.weight_decay", t.weight_decay)
    number("train.lr_min", t.get("lr_min", 0.0))


def _check_updates(cfg: DictConfig) -> None:
    """That the run makes at least one gradient update (its episodes as planned by
    :func:`laa_rl.episodes.episode_plan`)."""
    from laa_rl.episodes import episode_plan

    t = cfg.train
    ups, starts, size = float(t.updates_per_step), int(t.learning_starts), int(t.buffer_size)
    if ups == 0:
        log.warning("train.updates_per_step=0: no gradient update; the LAA stays untrained")
        return
    tcfg = OmegaConf.to_container(t, resolve=True)
    episode_len, rounds = episode_plan(tcfg, OmegaConf.to_container(cfg.network, resolve=True))
    frames = rounds * int(t.num_envs) * episode_len
    no_update = "no gradient update would be made"
    if size < starts:
        raise ValueError(
            f"train.buffer_size={size} < train.learning_starts={starts}: {no_update}. "
            "Raise train.buffer_size or lower train.learning_starts"
        )
    if frames < max(starts, 1):
        raise ValueError(
            f"train.num_envs={t.num_envs} x train.episodes={t.episodes} x "
            f"train.episode_len={t.episode_len} = {frames} frames < "
            f"train.learning_starts={starts}: {no_update}. "
            "Raise train.episodes or train.episode_len, or lower train.learning_starts"
        )
    if ups * rounds * episode_len < 1:
        raise ValueError(
            f"train.updates_per_step={ups:g} x {rounds * episode_len} slots < 1: {no_update}"
        )


def _check_eval_budget(e: DictConfig) -> None:
    integer("eval.num_episodes", e.num_episodes, 1)
    integer("eval.episode_len", e.episode_len, 1)
    integer("eval.seed_offset", e.seed_offset, 0)
    age_keys = e.age_keys
    if not OmegaConf.is_list(age_keys) or len(age_keys) == 0:
        raise ValueError(
            f"eval.age_keys={_container(age_keys)} must be a non-empty list: "
            "[age], [noisy_age] or [age, noisy_age]"
        )
    if len(set(age_keys)) != len(age_keys):
        raise ValueError(f"eval.age_keys={_container(age_keys)} lists an age key twice")
    unknown = [a for a in age_keys if a not in AGE_KEYS]
    if unknown:
        raise ValueError(
            f"eval.age_keys={_container(age_keys)}: {unknown} not among {AGE_KEYS} "
            "(the true age and the noisy age)"
        )
    model = e.get("noisy_age_model")
    if model is not None:
        from laa_rl.checks import check_choice
        from laa_rl.transforms.age import NOISY_AGE_MODELS

        check_choice("eval.noisy_age_model", model, (*NOISY_AGE_MODELS, None))
    networks = e.networks
    if networks is not None and (not OmegaConf.is_list(networks) or len(networks) == 0):
        raise ValueError(
            f"eval.networks={_container(networks)} must be a non-empty list of network settings "
            "(or null: the training network)"
        )


def _check_env(cfg: DictConfig) -> tuple[int, int]:
    """Build the system, the training network and the whole stack (one env each)."""
    from laa_rl.envs import make_network, make_system
    from laa_rl.factories import make_train_env, system_dims

    system = {"name": cfg.system.name, **OmegaConf.to_container(cfg.system.env, resolve=True)}
    where = f"system={cfg.system.name}, system.env"
    _named(where, cfg.system.env, lambda: make_system(system, num_envs=1, seed=0))
    network = OmegaConf.to_container(cfg.network, resolve=True)
    _named("network", network, lambda: make_network(network, seed=0))
    env = _named("age", cfg.age, lambda: make_train_env(cfg, num_envs=1, seed=0))
    return system_dims(env)


def _make_laa(cfg: DictConfig, dims: tuple[int, int]):
    from laa_rl.factories import make_laa

    return make_laa(cfg, *dims)


def _check_training_parts(cfg: DictConfig, laa: torch.nn.Module) -> None:
    """train's own checks, then the buffer, optimizer, schedule and loss it would build."""
    from laa_rl import factories
    from laa_rl.losses import make_loss_fn

    tcfg = OmegaConf.to_container(cfg.train, resolve=True)
    factories.validate_train_cfg(tcfg)  # train's own checks, run early
    factories.make_replay_buffer(tcfg)
    factories.make_optimizer(laa, tcfg)
    factories.scheduled_lr(tcfg, 0, 1)
    make_loss_fn(laa, tcfg)


def _check_eval_parts(cfg: DictConfig, dims: tuple[int, int]) -> None:
    """Every baseline of every age key on this system, the env of every test network."""
    from laa_rl.envs import make_env
    from laa_rl.factories import baseline_names, eval_estimators

    e = cfg.eval
    names = _named("eval.baselines", e.baselines, lambda: baseline_names(cfg))
    system = OmegaConf.to_container(cfg.system, resolve=True)
    age_keys = [str(a) for a in e.age_keys]
    where = f"eval.baselines={names} on system {cfg.system.name}"
    _named(where, None, lambda: eval_estimators(None, names, system, dims, age_keys))
    env_system = {"name": system["name"], **system.get("env", {})}
    age = OmegaConf.to_container(cfg.age, resolve=True)
    for i, network in enumerate(e.networks or []):
        network = _container(network)
        if not isinstance(network, Mapping):
            raise ValueError(
                f"eval.networks[{i}]={network!r} must be a network setting, e.g. "
                "{mode: fixed, p: 0.1, q: 0.3}"
            )
        build = partial(make_env, env_system, network, age, num_envs=1, seed=0)
        _named(f"eval.networks[{i}]", network, build)


def _container(value: Any) -> Any:
    if OmegaConf.is_config(value):
        return OmegaConf.to_container(value, resolve=True)
    if isinstance(value, Mapping):
        return dict(value)
    return value
