"""Check a whole composed config before any work, naming each setting as the user wrote it.

:func:`validate_config` runs before a job trains or evaluates anything (``scripts/run.py``
calls it through :func:`laa_rl.runs.jobs.run`), so a bad ``eval`` setting is refused in seconds,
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

The flags (:data:`FLAGS`) are normalised in place to bools, as YAML reads them
(``age.known_control=no`` is false, ``estimator.use_age=maybe`` an error); a key appended
with ``+`` that no part of the config reads (``+trian.lr=0.5``) is refused naming the
closest known one (:func:`check_command_line`); :class:`OutputDirCheck` (a Hydra callback)
refuses an empty or unwritable ``hydra.run.dir`` / ``hydra.sweep.dir`` before Hydra creates
it. docs/settings.md lists what is refused and why.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict

from laa_rl.baselines import baseline_names, eval_estimators
from laa_rl.checks import check_flag, check_integer, check_probability, closest
from laa_rl.envs import make_env, make_network
from laa_rl.episodes import episode_plan
from laa_rl.factories import (
    check_policy,
    make_laa,
    make_optimizer,
    make_policy,
    make_replay_buffer,
    make_run_env,
    system_dims,
)
from laa_rl.keys import AGE_KEYS
from laa_rl.losses import make_loss_fn
from laa_rl.network.theory import check_stable
from laa_rl.settings import (
    RESUME_MODES,
    TRAIN_FLAGS,
    DivergenceSettings,
    EvalSettings,
    LoggerSettings,
    TrainSettings,
    eval_settings,
)
from laa_rl.settings import colliding_seed_offsets as colliding_seed_offsets  # the rule's home
from laa_rl.systems.config import make_system, system_defaults, system_name

#: every setting that is a flag (the optional ones of network and age too); ``train.resume``
#: is ``auto`` or a flag
FLAGS = (
    "allow_config_change",
    *(f"train.{name}" for name in TRAIN_FLAGS),
    "estimator.use_age",
    "age.known_control",
    "age.noisy_age",
    "network.allow_unstable",
    "network.check_finite",
    "network.diagnostics",
)
#: sections whose builders take options that conf/ leaves out, so a ``+`` may add them (each
#: builder refuses a name it does not know): laa_rl.envs.make_env's network and age
#: mappings, the system's params (laa_rl.systems.params)
APPENDABLE = ("network", "age", "system.env")

log = logging.getLogger(__name__)

integer = check_integer  # eval.num_episodes=-3 must be an integer >= 1


def validate_config(cfg: DictConfig) -> None:
    """``ValueError`` naming the first bad setting of ``cfg`` (see the module docstring).

    Normalises the flags of ``cfg`` in place (:func:`normalise_flags`)."""
    normalise_flags(cfg)
    _check_run(cfg)
    # the sections check themselves (laa_rl.settings); an evaluation trains nothing
    train = TrainSettings.from_config(cfg.train) if cfg.train.enabled else None
    evaluation = eval_settings(cfg)
    dims = _check_env(cfg, train, evaluation)
    if cfg.estimator.age_key not in AGE_KEYS:
        raise ValueError(f"estimator.age_key={cfg.estimator.age_key!r} is not one of {AGE_KEYS}")
    integer("estimator.hidden_size", cfg.estimator.hidden_size, 1)
    laa = _named("estimator", None, lambda: _make_laa(cfg, dims))
    if train is not None:
        _check_training_parts(train, laa)
        network = OmegaConf.to_container(cfg.network, resolve=True)
        _check_updates(train, network)
        _check_first_batch(train, network)
    _check_eval_parts(cfg, evaluation, dims)


def check_command_line(cfg: DictConfig, overrides: Sequence[str]) -> None:
    """What the command line may get wrong before any setting is read: a key appended with
    ``+`` (or ``++``) that no part of the config reads is refused, naming the closest known
    setting; the flags are normalised (:func:`normalise_flags`).

    ``overrides`` are Hydra's (``hydra.overrides.task``). A ``+`` of a config group
    (``+experiment=fixed``, ``+pq=...``) adds no key of its own name and is not checked
    here (Hydra refuses an unknown option); a ``+`` under :data:`APPENDABLE` is left to
    the builder of that section, which knows its options.
    """
    missing = object()
    known = _setting_names(OmegaConf.to_container(cfg, resolve=False))
    for override in OverridesParser.create().parse_overrides(list(overrides)):
        key = override.key_or_group
        if not (override.is_add() or override.is_force_add()) or key.startswith("hydra."):
            continue
        if OmegaConf.select(cfg, key, default=missing, throw_on_missing=False) is missing:
            continue  # a config group (+experiment=...): no key of that name
        if key.rpartition(".")[0] in APPENDABLE:
            continue
        # the key's own ancestors and descendants are what this override created
        others = [k for k in known if not _related(k, key)]
        raise ValueError(
            f"{override.input_line}: no setting {key!r} in the config{closest(key, others)} "
            "(every setting is defined in conf/; a + adds only the options that conf/ leaves "
            f"out, under {', '.join(APPENDABLE)})"
        )
    normalise_flags(cfg)


def normalise_flags(cfg: DictConfig) -> None:
    """Each flag of :data:`FLAGS` present in ``cfg`` as a bool, in place
    (:func:`laa_rl.checks.check_flag`: ``no``/``off`` are false, as YAML reads them; anything
    but a boolean is a ``ValueError`` naming the setting); ``train.resume`` likewise unless
    ``auto``."""
    missing = object()
    for name in FLAGS:
        value = OmegaConf.select(cfg, name, default=missing, throw_on_missing=False)
        if value is not missing:
            OmegaConf.update(cfg, name, check_flag(name, value), force_add=False)
    resume = OmegaConf.select(cfg, "train.resume", default="auto")
    if resume != "auto":
        try:
            cfg.train.resume = check_flag("train.resume", resume)
        except ValueError:
            raise ValueError(f"train.resume={resume!r} is not one of {RESUME_MODES}") from None


def _related(name: str, key: str) -> bool:
    """``name`` is ``key``, one of its ancestors or one of its descendants."""
    return name == key or key.startswith(f"{name}.") or name.startswith(f"{key}.")


def _setting_names(tree: Any, prefix: str = "") -> list[str]:
    """Every dotted key of a plain config tree (sections and leaves)."""
    names = []
    if isinstance(tree, Mapping):
        for key, value in tree.items():
            name = f"{prefix}{key}"
            names += [name, *_setting_names(value, f"{name}.")]
    return names


# --------------------------------------------------------------------------- helpers


def _named(name: str, value: Any, build: Callable[[], Any], *, unstable: str = "") -> Any:
    """``build()``, with ``name=value`` put in front of the message of a bad-value error;
    ``unstable``: how this setting allows an unstable queue, in the words of the config
    (the network's own message says ``allow_unstable=True``, the Python argument)."""
    try:
        return build()
    except (ValueError, TypeError, KeyError) as err:
        shown = "" if value is None else f"={_container(value)}"
        message = _message(err)
        if unstable:
            message = message.replace("pass allow_unstable=True", f"set {unstable}")
        raise ValueError(f"{name}{shown}: {message}") from err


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
    LoggerSettings.from_config(cfg.logger)
    DivergenceSettings.from_config(cfg.get("divergence"))


def _check_updates(t: TrainSettings, network: Mapping) -> None:
    """That the run makes at least one gradient update (its episodes as planned by
    :func:`laa_rl.episodes.episode_plan` on the training ``network``)."""
    ups, starts, size = t.updates_per_step, t.learning_starts, t.buffer_size
    if ups == 0:
        log.warning("train.updates_per_step=0: no gradient update; the LAA stays untrained")
        return
    episode_len, rounds = episode_plan(t, network)
    frames = rounds * t.num_envs * episode_len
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


def _check_first_batch(t: TrainSettings, network: Mapping) -> None:
    """That the first mini-batch finds as many experiences in the buffer as it samples.

    Updates start once the buffer holds ``train.learning_starts`` experiences; it grows by
    ``train.num_envs`` x (a chunk of ``train.chunk_len`` slots) at a time, capped at
    ``train.buffer_size``. A larger batch would repeat samples (the sampler draws with
    replacement): the first updates would fit a few experiences many times over.
    """
    if t.updates_per_step == 0:
        return
    episode_len, _ = episode_plan(t, network)
    envs, chunk = t.num_envs, min(t.chunk_len, episode_len)
    starts, per_round = max(t.learning_starts, 1), envs * episode_len
    full_rounds, rest = divmod(starts - 1, per_round)
    chunks = -(-(rest + 1) // (envs * chunk))  # chunks of this round to reach `starts`
    held = min(full_rounds * per_round + min(chunks * envs * chunk, per_round), t.buffer_size)
    if t.replay == "sequence":
        slices = max(1, t.batch_size // (t.seq_len - t.burn_in))
        drawn, what = slices * t.seq_len, f"{slices} slices x train.seq_len={t.seq_len}"
    else:
        drawn, what = t.batch_size, "the batch"
    if drawn > held:
        raise ValueError(
            f"train.batch_size={t.batch_size} ({what}: {drawn} samples) > the {held} "
            f"experiences the buffer holds at the first update (train.learning_starts="
            f"{t.learning_starts}, reached in chunks of train.num_envs={envs} x "
            f"train.chunk_len={chunk} slots, at most train.buffer_size={t.buffer_size}): "
            f"lower train.batch_size or raise train.learning_starts to >= {drawn}"
        )


def _check_env(
    cfg: DictConfig, train: TrainSettings | None, evaluation: EvalSettings
) -> tuple[int, int]:
    """Build the system, the training network and the whole stack (one env each);
    ``train``: the settings of a run that trains (None: an evaluation)."""
    system = OmegaConf.to_container(cfg.system, resolve=True)
    where = f"system={_system_label(system)}"
    if system.get("env") is not None:
        where += ", system.env"
    env = _named(where, system.get("env"), lambda: make_system(system, num_envs=1, seed=0))
    complete_system_config(cfg, system_dims(env)[1])
    network = OmegaConf.to_container(cfg.network, resolve=True)
    flag = "network.allow_unstable=true"
    advice = flag if "allow_unstable" in network else f"+{flag}"
    _check_network_lists(evaluation, network, train)
    _named("network", network, lambda: make_network(network, seed=0), unstable=advice)
    _check_unstable_plan(train, network)
    env = _named("age", cfg.age, lambda: make_run_env(cfg, num_envs=1, seed=0))
    _check_policy(cfg, system)
    return system_dims(env)


def _check_policy(cfg: DictConfig, system: Mapping) -> None:
    """The controls (``policy``) are built and drive the system once, on a stack of one env
    behind a fixed network (the training network may hold per-env lists)."""
    age = OmegaConf.to_container(cfg.age, resolve=True)
    env = make_env(system, {"mode": "fixed", "p": 0.3, "q": 0.6}, age, num_envs=1, seed=0)
    policy_cfg = cfg.get("policy")
    shown = None if policy_cfg is None else _container(policy_cfg)
    policy = _named("policy", shown, lambda: make_policy(policy_cfg, env))
    _named("policy", shown, lambda: check_policy(policy, env))


def _system_label(system: Mapping) -> str:
    try:
        return system_name(system)
    except ValueError:
        return str(system.get("name"))


def complete_system_config(cfg: DictConfig, target_dim: int) -> None:
    """Put the laa-rl keys the system config leaves out into ``cfg.system``, in place, with
    their defaults (:func:`laa_rl.systems.config.system_defaults`: a config of only a ``_target_``
    gets its name, components, no angle or invariant components, the hold and extrapolation
    baselines), so every part of the run reads one complete section and
    ``.hydra/config.yaml`` records it."""
    missing = system_defaults(OmegaConf.to_container(cfg.system, resolve=True), target_dim)
    if missing:
        with open_dict(cfg.system):
            for key, value in missing.items():
                cfg.system[key] = value


def per_env_lists(network: Mapping) -> dict[str, list]:
    """The ``p`` and ``q`` of a fixed network that are per-env lists, ``{name: list}``."""
    if network.get("mode", "fixed") != "fixed":
        return {}
    return {k: list(network[k]) for k in ("p", "q") if isinstance(network.get(k), (list, tuple))}


def _check_network_lists(
    evaluation: EvalSettings, network: Mapping, train: TrainSettings | None
) -> None:
    """A per-env ``network.p`` / ``network.q`` list has one entry per env of every batch the
    training network runs in: the training rounds (``train.num_envs``) and the scale
    warm-up (``train.scaling_envs``). The evaluation scores one setting per (p, q), so a
    list network is tested on ``eval.networks``, never on itself."""
    lists = per_env_lists(network)
    batches = {}
    if train is not None:
        batches["train.num_envs"] = (train.num_envs, "the training rounds")
        batches["train.scaling_envs"] = (train.scaling_envs, "the scale warm-up")
    for key, values in lists.items():
        for i, value in enumerate(values):
            check_probability(f"network.{key}[{i}]", value)
        wrong = [name for name, (size, _) in batches.items() if size != len(values)]
        if wrong:
            sizes = ", ".join(f"{name}={size} ({what})" for name, (size, what) in batches.items())
            raise ValueError(
                f"network.{key}={values} is a per-env list of {len(values)} entries: it needs "
                f"one entry per env of every batch the training network runs in: {sizes}. "
                f"Set {' and '.join(f'{name}={len(values)}' for name in wrong)}, or give "
                f"network.{key} one value"
            )
    if lists and evaluation.networks is None:
        raise ValueError(
            f"network.{next(iter(lists))} is a per-env list and eval.networks=null tests on "
            "the training network, but a test setting takes one p and one q (metrics.json "
            "scores each setting by its p and q): list the settings to test on, e.g. "
            "eval.networks=[{mode: fixed, p: 0.1, q: 0.3},{mode: fixed, p: 0.2, q: 0.3}]"
        )


def _check_unstable_plan(train: TrainSettings | None, network: Mapping) -> None:
    """An unstable queue (``allow_unstable``) has no stationary mean age to size the training
    episodes by (``train.episode_len_mean_ages``)."""
    factor = None if train is None else train.episode_len_mean_ages
    if factor is None or network.get("mode", "fixed") != "fixed":
        return
    try:
        check_stable(torch.as_tensor(network["p"]), torch.as_tensor(network["q"]))
    except ValueError:
        raise ValueError(
            f"network.allow_unstable=true with p={network['p']}, q={network['q']}: an "
            "unstable queue has no stationary mean age to size the training episodes by "
            f"(train.episode_len_mean_ages={factor:g}); set train.episode_len_mean_ages=null"
        ) from None


def _make_laa(cfg: DictConfig, dims: tuple[int, int]):
    return make_laa(cfg, *dims)


def _check_training_parts(train: TrainSettings, laa: torch.nn.Module) -> None:
    """The buffer, optimizer and loss training would build."""
    make_replay_buffer(train)
    make_optimizer(laa, train)
    make_loss_fn(laa, train)


def _check_eval_parts(cfg: DictConfig, evaluation: EvalSettings, dims: tuple[int, int]) -> None:
    """Every baseline of every age key on this system, the env of every test network."""
    names = _named("eval.baselines", evaluation.baselines, lambda: baseline_names(cfg))
    system = OmegaConf.to_container(cfg.system, resolve=True)
    age_keys = list(evaluation.age_keys)
    where = f"eval.baselines={names} on system {_system_label(system)}"
    _named(where, None, lambda: eval_estimators(None, names, system, dims, age_keys))
    env_system = system
    age = OmegaConf.to_container(cfg.age, resolve=True)
    for i, network in enumerate(evaluation.networks or []):
        lists = per_env_lists(network)
        if lists:
            key, values = next(iter(lists.items()))
            raise ValueError(
                f"eval.networks[{i}].{key}={values} is a list, but a test setting takes one "
                f"p and one q (its episodes are scored together, in metrics.json by p and "
                f"q): give each (p, q) its own entry of eval.networks, e.g. "
                f"eval.networks=[{{mode: fixed, p: 0.1, q: 0.3}},{{mode: fixed, p: 0.2, q: 0.3}}]"
            )
        build = partial(make_env, env_system, network, age, num_envs=1, seed=0)
        where = f"eval.networks[{i}]"
        _named(where, network, build, unstable=f"allow_unstable: true in {where}")


def _container(value: Any) -> Any:
    if OmegaConf.is_config(value):
        return OmegaConf.to_container(value, resolve=True)
    if isinstance(value, Mapping):
        return dict(value)
    return value


# --------------------------------------------------------------------------- run directory
def check_output_dir(setting: str, path: Any) -> Path:
    """``path`` as a ``Path`` if a run can write there, else a ``ValueError`` naming
    ``setting``: an empty path (it would be the current directory, e.g. the repository
    root), a file where a directory must be, or a directory that is not writable
    (read-only). The directory itself need not exist: its nearest existing ancestor must be
    writable, so it can be made."""
    if path is None or not str(path).strip():
        raise ValueError(
            f"{setting}={'' if path is None else str(path)!r} is empty: the run would write into "
            f"the current directory ({Path.cwd()}); give {setting} a directory of its own"
        )
    target = Path(str(path)).absolute()
    existing = target
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{setting}={path}: {existing} is a file, not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(
            f"{setting}={path}: {existing} is not writable (read-only): choose a writable {setting}"
        )
    return target


class OutputDirCheck(Callback):
    """Hydra callback (``conf/config.yaml``, ``hydra.callbacks``): refuse an unusable run
    directory before Hydra makes it and opens its log file there
    (:func:`check_output_dir`); of a multirun, ``hydra.sweep.dir``, and a
    ``hydra.sweep.subdir`` that is empty (every job would share one directory).

    Hydra turns an exception in a callback into a warning and goes on, so the refusal
    leaves as ``SystemExit`` (the message on stderr, exit status 1).
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        _exit_on_error(lambda: check_output_dir("hydra.run.dir", config.hydra.run.dir))

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _exit_on_error(lambda: check_output_dir("hydra.sweep.dir", config.hydra.sweep.dir))
        subdir = OmegaConf.to_container(config.hydra.sweep, resolve=False).get("subdir")
        if subdir is None or not str(subdir).strip():
            raise SystemExit(
                f"Error: hydra.sweep.subdir={subdir!r} is empty: every job of the sweep would "
                "write into hydra.sweep.dir itself; keep the default "
                "${hydra.job.num}_${flat_dirname:${hydra.job.override_dirname}}"
            )


def _exit_on_error(check: Callable[[], Any]) -> None:
    try:
        check()
    except ValueError as err:
        raise SystemExit(f"Error: {err}") from None
