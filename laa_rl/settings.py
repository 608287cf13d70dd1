"""The config sections as typed objects that check themselves: :class:`TrainSettings`
(``train``), :class:`EvalSettings` (``eval``), :class:`DivergenceSettings` (``divergence``)
and :class:`LoggerSettings` (``logger``).

Every rule of a ``train.*`` setting (its type, its range, the settings it depends on) is
written here, once; a job builds ``TrainSettings.from_config(cfg.train)`` once and hands it
down (:func:`laa_rl.train.train`, the episode plan, the builders of
:mod:`laa_rl.factories`, the config checks of :mod:`laa_rl.runs.validate`, the ensemble). The
defaults live in ``conf/train/*.yaml`` only: a key the section lacks is an error naming it,
and so is a key that is no setting. Every error names the setting as written, the value and
what is allowed::

    train.episodes=2.5 must be an integer >= 1
    train.lr_min=0.1 must be a finite number >= 0 and <= 0.001 (train.lr=0.001: ...)

Checks that combine the ``train`` section with another one (the episode plan against the
network's mean age, the first mini-batch against the buffer it fills, per-env network
lists) are the whole config's, in :mod:`laa_rl.runs.validate`; so are the checks that build
what a setting names (``eval.baselines`` on the system, the env of each
``eval.networks`` entry).

The other sections are read the same way, ``EvalSettings.from_config(cfg.eval, seed=cfg.seed)``
(or :func:`eval_settings` of the whole config), ``DivergenceSettings.from_config(
cfg.get("divergence"))``, ``LoggerSettings.from_config(cfg.logger)``: every reader gets the
checked values, never the raw strings of the config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from omegaconf import DictConfig, OmegaConf

from laa_rl.checks import (
    check_choice,
    check_finite_positive,
    check_flag,
    check_integer,
    check_number,
    closest,
)
from laa_rl.keys import AGE_KEYS, NOISY_AGE_MODELS

REPLAY_MODES = ("transition", "sequence")
REPLAY_STATES = ("stored", "zero")
RESUME_MODES = ("auto", True, False)
LR_SCHEDULES = ("constant", "cosine")
LOSS_UNITS = ("measurement", "increment")
LOSS_WEIGHTINGS = ("none", "hold", "age_power")
#: the train settings that are flags (true/false); ``resume`` is ``auto`` or a flag
TRAIN_FLAGS = ("enabled", "save_buffer", "progress")
#: the scale warm-up's env seed is ``seed + SCALING_SEED_OFFSET`` (evaluation uses
#: ``seed + eval.seed_offset``, 1000 by default)
SCALING_SEED_OFFSET = 7919
#: ``logger.backend``: a ``torchrl.record.loggers`` backend, or none
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "none", None)


def carries_lstm_state(replay: Any, replay_state: Any) -> bool:
    """Whether the LAA carries its LSTM state from slot to slot at test: always but under
    transition replay from zero state (``train.replay=transition``,
    ``train.replay_state=zero``), whose training never sees a carried state. The two
    settings are checked (``ValueError`` naming the one out of its choices)."""
    check_choice("train.replay_state", replay_state, REPLAY_STATES)
    check_choice("train.replay", replay, REPLAY_MODES)
    return not (replay == "transition" and replay_state == "zero")


def check_snapshot_updates(milestones: Any) -> tuple[int, ...]:
    """``train.snapshot_updates`` as gradient-step counts, each an integer >= 1, strictly
    increasing (``null`` or ``[]``: none), else a ``ValueError`` naming it."""
    if milestones is None:
        return ()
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
    return tuple(counts)


@dataclass(frozen=True)
class TrainSettings:
    """The ``train`` section (``conf/train/quick.yaml`` documents each setting), checked.

    Built from a config with :meth:`from_config`; a variant with
    ``dataclasses.replace(settings, lr=...)``, which checks again. The flags come out as
    bools (``progress: no``, YAML 1.1's false and a string on the command line, is
    ``False``), the integer settings as ints (``8.0`` is 8), ``snapshot_updates`` as a
    tuple and ``optimizer`` as a plain dict.
    """

    enabled: bool
    num_envs: int
    episodes: int
    episode_len: int
    episode_len_mean_ages: float | None
    episode_len_min: int | None
    chunk_len: int
    updates_per_step: float
    batch_size: int
    buffer_size: int
    lr: float
    lr_schedule: str
    lr_min: float
    weight_decay: float
    optimizer: dict = field(hash=False)
    max_grad_norm: float | None
    loss_units: str
    loss_weighting: str
    loss_hold_power: float | None
    loss_age_scale: float
    loss_age_power: float
    replay: str
    replay_state: str
    seq_len: int
    burn_in: int
    learning_starts: int
    scaling_envs: int
    scaling_warmup: int
    checkpoint_every: int
    save_buffer: bool
    resume: str | bool
    init_from: str | None
    snapshot_updates: tuple[int, ...]
    progress: bool

    @classmethod
    def from_config(cls, section: DictConfig | Mapping | TrainSettings) -> TrainSettings:
        """The settings of a ``train`` section (resolved: ``episode_len_min`` defaults to
        ``${system.min_train_episode_len}``); a ``TrainSettings`` is returned as it is.

        ``ValueError`` naming a missing setting, one that is no setting (with the closest
        name), or the first one out of its range."""
        if isinstance(section, TrainSettings):
            return section
        if isinstance(section, DictConfig):
            section = OmegaConf.to_container(section, resolve=True)
        if not isinstance(section, Mapping):
            raise ValueError(f"train={section!r} must be a mapping of the train settings")
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in section]
        if missing:
            raise ValueError(
                f"train.{missing[0]} is missing from the train section (every train setting "
                "is defined in conf/train/quick.yaml, which the other presets extend)"
            )
        unknown = sorted(str(k) for k in section if k not in names)
        if unknown:
            raise ValueError(f"train.{unknown[0]} is no train setting{closest(unknown[0], names)}")
        return cls(**{n: section[n] for n in names})

    def _put(self, name: str, value: Any) -> None:
        """Set a field of the frozen instance to its checked, normalised value."""
        object.__setattr__(self, name, value)

    def __post_init__(self) -> None:
        put = self._put
        for name in ("num_envs", "episodes", "episode_len", "chunk_len", "batch_size"):
            put(name, check_integer(f"train.{name}", getattr(self, name), 1))
        put("buffer_size", check_integer("train.buffer_size", self.buffer_size, 1))
        put("scaling_envs", check_integer("train.scaling_envs", self.scaling_envs, 1))
        put("scaling_warmup", check_integer("train.scaling_warmup", self.scaling_warmup, 2))
        put("learning_starts", check_integer("train.learning_starts", self.learning_starts, 0))
        every = check_integer("train.checkpoint_every", self.checkpoint_every, 0)
        put("checkpoint_every", every)
        put("seq_len", check_integer("train.seq_len", self.seq_len, 1))
        put("burn_in", check_integer("train.burn_in", self.burn_in, 0))
        self._check_episode_plan()
        put("updates_per_step", check_number("train.updates_per_step", self.updates_per_step))
        self._check_optimizer()
        for name in TRAIN_FLAGS:
            put(name, check_flag(f"train.{name}", getattr(self, name)))
        if self.resume != "auto":
            try:
                put("resume", check_flag("train.resume", self.resume))
            except ValueError:
                raise ValueError(
                    f"train.resume={self.resume!r} is not one of {RESUME_MODES}"
                ) from None
        if self.max_grad_norm is not None:
            hint = " (or null: no clipping)"
            norm = check_number("train.max_grad_norm", self.max_grad_norm, strict=True, hint=hint)
            put("max_grad_norm", norm)
        put("snapshot_updates", check_snapshot_updates(self.snapshot_updates))
        self._check_loss()
        self._check_replay()
        if self.init_from is not None:
            put("init_from", str(self.init_from))

    def _check_episode_plan(self) -> None:
        put = self._put
        factor = self.episode_len_mean_ages
        if factor is not None:
            hint = " (or null: off)"
            put(
                "episode_len_mean_ages",
                check_number("train.episode_len_mean_ages", factor, strict=True, hint=hint),
            )
        min_len = self.episode_len_min
        integral = isinstance(min_len, (int, float)) and float(min_len).is_integer()
        if min_len is not None and (isinstance(min_len, bool) or not integral or min_len < 1):
            raise ValueError(
                f"train.episode_len_min={min_len} must be an integer >= 1 (slots; or null: none)"
            )
        if min_len is not None:
            put("episode_len_min", int(min_len))

    def _check_optimizer(self) -> None:
        put = self._put
        lr = check_number("train.lr", self.lr, strict=True)
        put("lr", lr)
        put("weight_decay", check_number("train.weight_decay", self.weight_decay))
        hint = f" (train.lr={lr:g}: the cosine schedule falls from train.lr to train.lr_min)"
        put("lr_min", check_number("train.lr_min", self.lr_min, maximum=lr, hint=hint))
        check_choice("train.lr_schedule", self.lr_schedule, LR_SCHEDULES)
        spec = self.optimizer
        if OmegaConf.is_config(spec):
            spec = OmegaConf.to_container(spec, resolve=True)
        if not isinstance(spec, Mapping) or not isinstance(spec.get("_target_"), str):
            raise ValueError(
                f"train.optimizer={spec!r} must be a _target_ mapping, e.g. "
                "{_target_: torch.optim.AdamW, _partial_: true}"
            )
        put("optimizer", dict(spec))

    def _check_loss(self) -> None:
        put = self._put
        check_choice("train.loss_units", self.loss_units, LOSS_UNITS)
        check_choice("train.loss_weighting", self.loss_weighting, LOSS_WEIGHTINGS)
        power = self.loss_hold_power
        if power is not None:
            numeric = isinstance(power, (int, float)) and not isinstance(power, bool)
            if not (numeric and 0 < power <= 1):  # NaN fails both comparisons
                raise ValueError(f"train.loss_hold_power={power!r} must be in (0, 1] (or null: 1)")
            put("loss_hold_power", float(power))
        put("loss_age_scale", check_finite_positive("train.loss_age_scale", self.loss_age_scale))
        put("loss_age_power", check_finite_positive("train.loss_age_power", self.loss_age_power))

    def _check_replay(self) -> None:
        carries_lstm_state(self.replay, self.replay_state)
        if self.replay == "sequence" and not (0 <= self.burn_in < self.seq_len <= self.chunk_len):
            raise ValueError(
                f"need 0 <= train.burn_in ({self.burn_in}) < train.seq_len ({self.seq_len}) "
                f"<= train.chunk_len ({self.chunk_len})"
            )

    # ------------------------------------------------------------------ derived
    @property
    def rounds(self) -> int:
        """``ceil(episodes / num_envs)``: the rounds of N episodes, before the episode plan
        (:func:`laa_rl.episodes.episode_plan`) lengthens episodes."""
        return -(-self.episodes // self.num_envs)

    @property
    def carry_lstm_state(self) -> bool:
        """:func:`carries_lstm_state` of ``replay`` and ``replay_state``."""
        return carries_lstm_state(self.replay, self.replay_state)

    @property
    def keeps_lstm_state(self) -> bool:
        """Whether an experience stores the LSTM state it was collected with (sequence
        replay or ``replay_state=stored`` read it)."""
        return self.replay == "sequence" or self.replay_state == "stored"

    def as_dict(self) -> dict[str, Any]:
        """The settings as a plain dict (``snapshot_updates`` a list), as YAML writes them."""
        out = dataclasses.asdict(self)
        out["snapshot_updates"] = list(self.snapshot_updates)
        return out


# --------------------------------------------------------------------------- sections
def _plain(section: Any, name: str) -> dict:
    """A config section as a plain, resolved dict (interpolations resolved against the whole
    config it sits in), else a ``ValueError`` naming it."""
    if OmegaConf.is_config(section):
        section = OmegaConf.to_container(section, resolve=True)
    if not isinstance(section, Mapping):
        raise ValueError(f"{name}={section!r} must be a mapping of the {name} settings")
    return dict(section)


def _known_keys(section: Mapping, name: str, cls: type) -> list[str]:
    """The setting names of ``cls``; a ``ValueError`` for a key of ``section`` that is none
    of them, naming the closest."""
    names = [f.name for f in fields(cls)]
    unknown = sorted(str(k) for k in section if k not in names)
    if unknown:
        raise ValueError(f"{name}.{unknown[0]} is no {name} setting{closest(unknown[0], names)}")
    return names


def colliding_seed_offsets() -> dict[int, str]:
    """``{eval.seed_offset: what training runs with that seed}``: 0 is the training env's
    seed (seed + 0: training round 0's states, noise, packets and controls), the scale
    warm-up's offset its episodes (:data:`SCALING_SEED_OFFSET`)."""
    return {0: "training round 0", SCALING_SEED_OFFSET: "the scale warm-up (train.scaling_envs)"}


#: the ``eval`` settings a section may leave out (a config not composed from ``conf/``)
EVAL_OPTIONAL = {"noisy_age_model": None, "checkpoint": None}


@dataclass(frozen=True)
class EvalSettings:
    """The ``eval`` section (``conf/eval/quick.yaml`` documents each setting), checked.

    Built with :meth:`from_config` (or :func:`eval_settings` of a whole config): the
    integers come out as ints, ``age_keys`` as a tuple, ``networks`` as a tuple of plain
    dicts (``None``: the training network), ``baselines`` as a plain container (its entries
    are checked against the system by :func:`laa_rl.baselines.baseline_names`). ``seed``,
    the run's, only words the error of a colliding ``seed_offset``.
    """

    num_episodes: int
    episode_len: int
    seed_offset: int
    baselines: Any = field(hash=False)
    age_keys: tuple[str, ...]
    networks: tuple[dict, ...] | None = field(hash=False)
    noisy_age_model: str | None = None
    checkpoint: str | None = None
    seed: dataclasses.InitVar[int] = 0

    @classmethod
    def from_config(cls, section: DictConfig | Mapping | EvalSettings, *, seed: int = 0):
        """The settings of an ``eval`` section (``seed``: the run's); an ``EvalSettings`` is
        returned as it is. ``ValueError`` naming a missing setting, one that is no setting
        (with the closest name), or the first one out of its range."""
        if isinstance(section, EvalSettings):
            return section
        section = {**EVAL_OPTIONAL, **_plain(section, "eval")}
        names = _known_keys(section, "eval", cls)
        missing = [n for n in names if n not in section]
        if missing:
            raise ValueError(
                f"eval.{missing[0]} is missing from the eval section (every eval setting is "
                "defined in conf/eval/quick.yaml)"
            )
        return cls(**{n: section[n] for n in names}, seed=seed)

    def _put(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def __post_init__(self, seed: int) -> None:
        put = self._put
        put("num_episodes", check_integer("eval.num_episodes", self.num_episodes, 1))
        put("episode_len", check_integer("eval.episode_len", self.episode_len, 1))
        put("seed_offset", check_integer("eval.seed_offset", self.seed_offset, 0))
        taken = colliding_seed_offsets()
        if self.seed_offset in taken:
            raise ValueError(
                f"eval.seed_offset={self.seed_offset} must be an integer >= 1 other than "
                f"{sorted(set(taken) - {0})}: the test episodes (seed + eval.seed_offset = "
                f"{int(seed) + self.seed_offset}) would be those of "
                f"{taken[self.seed_offset]}, with the same states, noise, packets and controls"
            )
        self._check_age_keys()
        if self.noisy_age_model is not None:
            check_choice("eval.noisy_age_model", self.noisy_age_model, (*NOISY_AGE_MODELS, None))
        self._check_networks()
        if OmegaConf.is_config(self.baselines):
            put("baselines", OmegaConf.to_container(self.baselines, resolve=True))
        if self.checkpoint is not None:
            put("checkpoint", str(self.checkpoint))

    def _check_age_keys(self) -> None:
        age_keys = self.age_keys
        if not isinstance(age_keys, (list, tuple)) or len(age_keys) == 0:
            raise ValueError(
                f"eval.age_keys={age_keys} must be a non-empty list: "
                "[age], [noisy_age] or [age, noisy_age]"
            )
        age_keys = list(age_keys)
        if len(set(age_keys)) != len(age_keys):
            raise ValueError(f"eval.age_keys={age_keys} lists an age key twice")
        unknown = [a for a in age_keys if a not in AGE_KEYS]
        if unknown:
            raise ValueError(
                f"eval.age_keys={age_keys}: {unknown} not among {AGE_KEYS} "
                "(the true age and the noisy age)"
            )
        self._put("age_keys", tuple(str(a) for a in age_keys))

    def _check_networks(self) -> None:
        networks = self.networks
        if networks is None:
            return
        if not isinstance(networks, (list, tuple)) or len(networks) == 0:
            raise ValueError(
                f"eval.networks={networks} must be a non-empty list of network settings "
                "(or null: the training network)"
            )
        for i, network in enumerate(networks):
            if not isinstance(network, Mapping):
                raise ValueError(
                    f"eval.networks[{i}]={network!r} must be a network setting, e.g. "
                    "{mode: fixed, p: 0.1, q: 0.3}"
                )
        self._put("networks", tuple(dict(n) for n in networks))

    def env_seed(self, seed: int) -> int:
        """The seed of the test episodes' env stack and controls: ``seed + seed_offset``."""
        return int(seed) + self.seed_offset


def eval_settings(cfg: DictConfig | Mapping) -> EvalSettings:
    """:meth:`EvalSettings.from_config` of a whole config's ``eval`` section and ``seed``."""
    return EvalSettings.from_config(cfg["eval"], seed=cfg.get("seed", 0))


@dataclass(frozen=True)
class DivergenceSettings:
    """The ``divergence`` section (``conf/config.yaml``): when a run has blown up. Each
    factor is ``None`` (that test off) or a number above 1: ``loss_factor`` x the first
    update's loss stops training, ``rmse_factor`` x hold's RMSE fails the evaluation."""

    loss_factor: float | None = None
    rmse_factor: float | None = None

    @classmethod
    def from_config(cls, section: DictConfig | Mapping | DivergenceSettings | None):
        """The settings of a ``divergence`` section; ``None`` (a config without it, one not
        composed from ``conf/``) turns both tests off, and so does a factor it leaves out."""
        if isinstance(section, DivergenceSettings):
            return section
        if section is None:
            return cls()
        section = _plain(section, "divergence")
        _known_keys(section, "divergence", cls)
        return cls(**section)

    def __post_init__(self) -> None:
        units = {"loss_factor": "first loss", "rmse_factor": "hold RMSE"}
        for name, unit in units.items():
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 1:
                raise ValueError(
                    f"divergence.{name}={value!r} must be a number > 1 (a multiple of the "
                    f"{unit}), or null to turn the test off"
                )
            object.__setattr__(self, name, float(value))


@dataclass(frozen=True)
class LoggerSettings:
    """The ``logger`` section (``conf/config.yaml``): ``backend`` one of
    :data:`LOGGER_BACKENDS` (``none`` or null: no logger), ``project`` the wandb project."""

    backend: str | None
    project: str | None = None

    @classmethod
    def from_config(cls, section: DictConfig | Mapping | LoggerSettings):
        """The settings of a ``logger`` section (``ValueError`` naming a missing
        ``backend``, a key that is no setting, or a backend out of its choices)."""
        if isinstance(section, LoggerSettings):
            return section
        section = _plain(section, "logger")
        _known_keys(section, "logger", cls)
        if "backend" not in section:
            raise ValueError(f"logger.backend is missing: one of {LOGGER_BACKENDS}")
        return cls(**section)

    def __post_init__(self) -> None:
        if self.backend not in LOGGER_BACKENDS:
            raise ValueError(f"logger.backend={self.backend!r} is not one of {LOGGER_BACKENDS}")
        if self.project is not None:
            object.__setattr__(self, "project", str(self.project))

    @property
    def enabled(self) -> bool:
        """Whether the run logs (a backend other than ``none``)."""
        return self.backend not in (None, "none")
