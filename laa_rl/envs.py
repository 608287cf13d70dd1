"""``make_env``: a system, the network and the age layer from one config, seeded from one seed.

    env = make_env({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.1, "q": 0.3},
                   {"known_control": False}, num_envs=1024, seed=0)

returns ``NetworkedEnv(system, Compose(NetworkTransform, AgeTransform, InitTracker))`` (plus
``StepCounter(max_steps)`` when ``max_steps`` is given), a ``TransformedEnv`` whose
``set_seed`` also reaches the transforms (TorchRL's ``TransformedEnv.set_seed`` seeds only
the base env).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from hydra.utils import get_object, instantiate
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)

from laa_rl import keys
from laa_rl.checks import check_choice, check_flag, closest
from laa_rl.network import NetworkModel
from laa_rl.systems.observed import ObservedSystemEnv, vector_shape_problem
from laa_rl.transforms import AgeTransform, NetworkTransform

NETWORK_OPTIONS = frozenset(
    {
        "mode",
        "p",
        "q",
        "q_range",
        "p_low",
        "allow_unstable",
        "check_finite",
        "diagnostics",
        "capacity",
        "model",
    }
)
#: the options of each mapping that are flags: a bool, or a string YAML 1.1 reads as one
NETWORK_FLAGS = ("allow_unstable", "check_finite", "diagnostics")
AGE_FLAGS = ("known_control", "noisy_age")
AGE_OPTIONS = frozenset(
    {
        "known_control",
        "noisy_age",
        "noisy_age_model",
        "noise_scale_high",
        "noise_std_fraction",
        "target_dim",
    }
)


def derive_seeds(seed: int, n: int = 3) -> list[int]:
    """``n`` independent 63-bit seeds from one seed (numpy ``SeedSequence.spawn``)."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an int >= 0 or None, got {seed!r}")
    children = np.random.SeedSequence(int(seed)).spawn(n)
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in children]


class NetworkedEnv(TransformedEnv):
    """``TransformedEnv`` whose ``set_seed(seed)`` seeds the base env and laa-rl's transforms.

    TorchRL's ``TransformedEnv.set_seed`` seeds the base env only. Here the base env gets
    the first seed derived from ``seed`` (:func:`derive_seeds`), every ``NetworkTransform``
    (at any depth of ``Compose``) the second and every ``AgeTransform`` the third, exactly
    as :func:`make_env` does, so ``env.set_seed(s)`` then ``env.reset()`` replays the
    episodes of ``make_env(..., seed=s)``. Use it for any stack, e.g.
    ``NetworkedEnv(GymEnv("Pendulum-v1"), Compose(NetworkTransform(...), AgeTransform(...)))``:
    collectors call ``env.set_seed`` in each worker with that worker's seed, so fixed seeds
    in an env factory still give every worker its own packets.
    """

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        if seed is None:
            return self.base_env.set_seed(None, static_seed=static_seed)
        system_seed, network_seed, age_seed = derive_seeds(seed)
        self.base_env.set_seed(system_seed, static_seed=True)
        for transform in _laa_transforms(self.transform):
            if isinstance(transform, NetworkTransform):
                transform.set_seed(network_seed)
            else:
                transform.set_seed(age_seed)
        # the next seed, < 2**32 as TorchRL's (collector workers pass it to numpy)
        return seed if static_seed else derive_seeds(seed, 4)[3] % 2**32


def _laa_transforms(transform: Transform) -> list[NetworkTransform | AgeTransform]:
    """laa-rl's transforms in ``transform``, looking into nested ``Compose``."""
    if isinstance(transform, (NetworkTransform, AgeTransform)):
        return [transform]
    if isinstance(transform, Compose):
        return [t for inner in transform.transforms for t in _laa_transforms(inner)]
    return []


#: the systems a mapping may name without a ``_target_`` (``{"name": "cartpole"}``)
SYSTEM_TARGETS = {
    "linear_vehicle": "laa_rl.systems.LinearVehicleEnv",
    "cartpole": "laa_rl.systems.CartpoleEnv",
}
SYSTEMS = tuple(SYSTEM_TARGETS)
#: the keys of a system mapping that laa-rl reads; every other key (and the entries of
#: ``env``) goes to the ``_target_`` (docs/systems.md)
SYSTEM_KEYS = frozenset(
    {
        "_target_",
        "name",
        "env",
        "measurement_key",
        "components",
        "units",
        "angle_components",
        "invariant_components",
        "baselines",
        "baselines_known_control",
        "min_train_episode_len",
        "float64",
        "batching",
        "model",
        "slot_seconds",
    }
)
#: how an unbatched env is batched: TorchRL's SerialEnv (one process) or ParallelEnv
BATCHINGS = ("serial", "parallel")
#: the runtime arguments a system's ``_target_`` gets when its signature takes them
RUNTIME_ARGS = ("num_envs", "batch_size", "seed", "device", "dtype")


def system_target(system: Mapping[str, Any]) -> str:
    """The ``_target_`` of a system mapping, or the one its ``name`` stands for."""
    target = system.get("_target_")
    if target is not None:
        if not isinstance(target, str) or not target:
            raise ValueError(
                f"system._target_={target!r} must be a dotted path to a callable that returns "
                "a TorchRL EnvBase, e.g. laa_rl.systems.LinearVehicleEnv"
            )
        return target
    name = system.get("name")
    if name not in SYSTEM_TARGETS:
        raise ValueError(
            f"system name must be one of {SYSTEMS}, got {name!r} (or give the system a "
            "_target_: a callable returning a TorchRL EnvBase, docs/systems.md)"
        )
    return SYSTEM_TARGETS[name]


#: what a system config that leaves them out gets (docs/systems.md); ``components`` and
#: ``name`` are derived (:func:`system_defaults`)
SYSTEM_DEFAULTS: dict[str, Any] = {
    "angle_components": [],
    "invariant_components": [],
    "baselines": ["hold", "extrapolation"],
    "baselines_known_control": ["hold", "extrapolation"],
    "min_train_episode_len": None,
}


def system_name(system: Mapping[str, Any]) -> str:
    """``system["name"]``, else the last part of its ``_target_`` (a label: run info,
    figure names, ``eval.baselines`` mappings)."""
    name = system.get("name")
    if name:
        return str(name)
    return system_target(system).rpartition(".")[2]


def system_dt(system: Mapping[str, Any]) -> float | None:
    """The slot length of a system in seconds: ``env.dt`` (the paper's systems), else a
    top-level ``dt`` (a key of the ``_target_``), else ``slot_seconds`` (a key laa-rl reads
    only for this); ``None`` when the config gives none."""
    for value in (
        (system.get("env") or {}).get("dt"),
        system.get("dt"),
        system.get("slot_seconds"),
    ):
        if value is not None:
            return float(value)
    return None


def system_defaults(system: Mapping[str, Any], target_dim: int) -> dict[str, Any]:
    """The laa-rl keys ``system`` leaves out, with their defaults: :data:`SYSTEM_DEFAULTS`,
    ``name`` (:func:`system_name`) and ``components`` (``obs_0 .. obs_{d-1}``)."""
    defaults = {**SYSTEM_DEFAULTS, "name": system_name(system)}
    defaults["components"] = [f"obs_{i}" for i in range(target_dim)]
    return {k: v for k, v in defaults.items() if k not in system}


def with_system_target(system: Mapping[str, Any]) -> dict[str, Any]:
    """``system`` with the ``_target_`` its paper-system ``name`` stands for, where it has
    none (a config written before systems had one), so it compares equal to today's."""
    system = dict(system)
    if "_target_" not in system and system.get("name") in SYSTEM_TARGETS:
        system = {"_target_": SYSTEM_TARGETS[system["name"]], **system}
    return system


def system_kwargs(system: Mapping[str, Any]) -> dict[str, Any]:
    """The keyword arguments of a system's ``_target_``: its keys laa-rl does not read
    (:data:`SYSTEM_KEYS`) and the entries of its ``env`` block."""
    kwargs = {k: v for k, v in system.items() if k not in SYSTEM_KEYS}
    block = system.get("env") or {}
    if not isinstance(block, Mapping):
        raise ValueError(f"system.env={block!r} must be a mapping of the system's own keys")
    kwargs.update(block)
    return kwargs


def _resolve(target: str) -> Callable[..., Any]:
    try:
        factory = get_object(target)
    except Exception as err:  # ImportError, AttributeError, ValueError: all "not found"
        raise ValueError(
            f"system._target_={target!r} cannot be imported ({type(err).__name__}: {err}); "
            "expected a dotted path to a class or function returning a TorchRL EnvBase"
        ) from err
    if not callable(factory):
        raise ValueError(f"system._target_={target!r} is {factory!r}, not a callable")
    return factory


def _runtime_args(factory: Callable[..., Any], runtime: Mapping[str, Any]) -> dict[str, Any]:
    """The runtime arguments ``factory``'s signature names (``num_envs`` rather than
    ``batch_size`` when it names both; a ``**kwargs`` gets none of them)."""
    # a class's own __init__ (EnvBase's metaclass __call__ hides it from signature(cls))
    target = factory.__init__ if isinstance(factory, type) else factory
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        return {}
    accepted = set(params) & set(runtime)
    if "num_envs" in accepted:
        accepted.discard("batch_size")
    return {k: v for k, v in runtime.items() if k in accepted}


def _instantiate_values(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The kwargs with each nested ``_target_`` mapping built (Hydra ``instantiate``)."""
    return {
        k: instantiate(v) if isinstance(v, Mapping) and "_target_" in v else v
        for k, v in kwargs.items()
    }


def _build(factory: Callable[..., Any], target: str, kwargs: dict, runtime: dict) -> EnvBase:
    env = factory(**_instantiate_values(kwargs), **_runtime_args(factory, runtime))
    if not isinstance(env, EnvBase):
        raise ValueError(
            f"system._target_={target!r} returned {type(env).__name__}, expected a TorchRL "
            "EnvBase (an env class, or a function returning one)"
        )
    return env


def make_system(
    system: Mapping[str, Any],
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> EnvBase:
    """The system of a mapping, batched to ``[num_envs]``, with laa-rl's measurement.

    ``system["_target_"]`` (or, without one, the paper's system ``system["name"]`` names) is
    called with the runtime arguments it accepts among ``num_envs`` (or ``batch_size``),
    ``seed``, ``device`` and ``dtype``, plus the mapping's own keys (docs/systems.md). An
    unbatched env is batched by TorchRL's ``SerialEnv`` (``batching: parallel``:
    ``ParallelEnv``), each copy seeded. An env without laa-rl's ``"measurement"`` gets
    ``y(t) = [observation(t), u(t-1)]`` (:class:`~laa_rl.systems.observed.ObservedSystemEnv`,
    the observation under ``measurement_key``, default ``"observation"``).

    Raises:
        ValueError: a ``_target_`` that cannot be imported or returns no ``EnvBase``, a
            batch other than ``[num_envs]`` or ``[]``, no or a non-vector observation, an
            action a policy cannot drive; each naming the setting and the value.
    """
    target = system_target(system)
    factory = _resolve(target)
    if system.get("float64") is not None and check_flag("system.float64", system["float64"]):
        dtype = torch.float64
    runtime = {
        "num_envs": num_envs,
        "batch_size": (num_envs,),
        "seed": seed,
        "device": device,
        "dtype": dtype,
    }
    kwargs = system_kwargs(system)
    env = _build(factory, target, kwargs, runtime)
    takes_seed = "seed" in _runtime_args(factory, runtime)
    if tuple(env.batch_size) == ():
        env = _batch(system, factory, target, kwargs, runtime)
    elif tuple(env.batch_size) != (num_envs,):
        raise ValueError(
            f"system._target_={target!r} returned an env of batch_size {list(env.batch_size)}; "
            f"expected [{num_envs}] (num_envs) or [] (unbatched: laa-rl batches it)"
        )
    elif seed is not None and not takes_seed:
        env.set_seed(int(seed))
    if keys.MEASUREMENT in env.observation_spec.keys(True) and hasattr(env, "target_dim"):
        return env
    return _observed(system, target, env, dtype)


def _batch(
    system: Mapping[str, Any], factory: Callable, target: str, kwargs: dict, runtime: dict
) -> EnvBase:
    """``num_envs`` copies of an unbatched env in TorchRL's SerialEnv / ParallelEnv."""
    batching = system.get("batching") or "serial"
    check_choice("system.batching", batching, BATCHINGS)
    single = {**runtime, "num_envs": 1, "batch_size": (), "seed": None}

    def make_one() -> EnvBase:
        return _build(factory, target, kwargs, single)

    batched = (SerialEnv if batching == "serial" else ParallelEnv)(runtime["num_envs"], make_one)
    if runtime["seed"] is not None:
        batched.set_seed(int(runtime["seed"]))
    return batched


def _observed(
    system: Mapping[str, Any], target: str, env: EnvBase, dtype: torch.dtype
) -> ObservedSystemEnv:
    """``env`` with ``y = [observation, u(t-1)]``, after checking its observation and action."""
    key = system.get("measurement_key") or "observation"
    key = tuple(key) if isinstance(key, (list, tuple)) else key
    found = list(env.observation_spec.keys(True, True))
    if key not in found:
        raise ValueError(
            f"system.measurement_key={key!r}: the env of system._target_={target!r} has no "
            f"such observation; it has {found} (set system.measurement_key to one of them)"
        )
    spec = env.observation_spec[key]
    problem = vector_shape_problem(spec.shape, env.batch_size)
    if problem is None and spec.dtype.is_complex:
        problem = f"dtype {spec.dtype} is complex"
    if problem:
        raise ValueError(
            f"system.measurement_key={key!r} of system._target_={target!r}: {problem}; laa-rl "
            "estimates a vector observation (flatten it in the env, e.g. with TorchRL's "
            "FlattenObservation, or name another key)"
        )
    _check_action(target, env)
    return ObservedSystemEnv(env, key, dtype=dtype)


def _check_action(target: str, env: EnvBase) -> None:
    """One action, a vector ``[*batch, k]`` or a categorical ``[*batch]``, that
    ``RandomPolicy`` (``spec.rand()``) can draw."""
    action_keys = list(env.action_keys)
    if len(action_keys) != 1:
        raise ValueError(
            f"system._target_={target!r} has actions {action_keys}; laa-rl drives one action "
            "(its last value is the control part of the measurement)"
        )
    spec = env.action_spec
    batch = tuple(env.batch_size)
    shape = tuple(spec.shape)
    if shape != batch and vector_shape_problem(shape, batch) is not None:
        raise ValueError(
            f"system._target_={target!r}: action spec of shape {list(shape)} is neither a "
            f"vector [*batch_size, k] nor a categorical [*batch_size] (batch_size {list(batch)})"
        )
    try:
        spec.rand()
    except Exception as err:
        raise ValueError(
            f"system._target_={target!r}: a policy cannot draw from its action spec "
            f"{type(spec).__name__} ({err})"
        ) from err


def _options(
    kind: str, config: Mapping[str, Any] | None, allowed: frozenset, flags: tuple[str, ...]
) -> dict:
    """The options of ``config`` (its ``"name"`` label dropped), each known, the flags as
    bools (:func:`laa_rl.checks.check_flag`: ``"no"`` is ``False``, ``"maybe"`` an error)."""
    options = {k: v for k, v in dict(config or {}).items() if k != "name"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(
            f"unknown {kind} option(s) {unknown}; allowed: {sorted(allowed)}"
            f"{closest(unknown[0], allowed)}"
        )
    for flag in flags:
        if flag in options:
            options[flag] = check_flag(f"{kind}.{flag}", options[flag])
    return options


def network_model(model: Mapping[str, Any] | NetworkModel | None) -> NetworkModel | None:
    """The network model of a config's ``network.model``: ``None`` (the FCFS queue), a
    :class:`~laa_rl.network.NetworkModel`, or a mapping with a ``_target_`` (built with
    Hydra's ``instantiate``, e.g. ``{"_target_": "laa_rl.network.Blocking", "loss": 0.1}``).
    """
    if model is None or isinstance(model, NetworkModel):
        return model
    if not isinstance(model, Mapping) or "_target_" not in model:
        raise ValueError(
            f"network.model must be a mapping with a _target_ (conf/network/model/*.yaml) or "
            f"null, got {model!r}"
        )
    try:
        built = instantiate(dict(model), _convert_="all")
    except Exception as err:  # Hydra wraps the model's ValueError: show the model's message
        cause = err.__cause__ if err.__cause__ is not None else err
        raise ValueError(f"network.model ({model['_target_']}): {cause}") from err
    if not isinstance(built, NetworkModel):
        raise ValueError(
            f"network.model._target_={model['_target_']!r} is not a laa_rl.network model"
        )
    return built


def make_network(network: Mapping[str, Any], *, seed: int | None = None) -> NetworkTransform:
    """``NetworkTransform`` from a config ``{"mode": ..., "p": ..., "q": ..., ...}``
    (``"model"``: see :func:`network_model`)."""
    options = _options("network", network, NETWORK_OPTIONS, NETWORK_FLAGS)
    options["model"] = network_model(options.get("model"))
    mode = options.setdefault("mode", "fixed")
    if mode == "fixed" and ("p" not in options or "q" not in options):
        raise ValueError(f"a fixed network needs p and q, got {dict(network)}")
    if mode == "varying":
        options.pop("p", None)
        options.pop("q", None)
    for key in ("p", "q"):
        value = options.get(key)
        if isinstance(value, (list, tuple)):
            options[key] = torch.tensor(value, dtype=torch.float32)
    if "q_range" in options:
        options["q_range"] = tuple(options["q_range"])
    return NetworkTransform(in_keys=[keys.MEASUREMENT], seed=seed, **options)


def make_env(
    system: Mapping[str, Any],
    network: Mapping[str, Any],
    age: Mapping[str, Any] | None = None,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    max_steps: int | None = None,
) -> NetworkedEnv:
    """The whole stack: system -> ``NetworkTransform`` -> ``AgeTransform`` -> ``InitTracker``.

    Args:
        system: a system mapping: ``{"_target_": a callable returning a TorchRL env, **its
            keys, **laa-rl's keys}`` (docs/systems.md, :func:`make_system`), or
            ``{"name": "linear_vehicle" | "cartpole", **env kwargs}`` (see
            :mod:`laa_rl.systems`).
        network: ``{"mode": "fixed" | "varying", "p": .., "q": .., **NetworkTransform
            options}`` (``p``/``q`` floats or per-env lists; ignored when varying).
            A ``"name"`` entry is ignored (a config label).
        age: ``{"known_control": bool, "noisy_age": bool, "noisy_age_model": "per_packet" |
            "per_slot", ...}`` (AgeTransform options). The flags of both mappings
            (:data:`NETWORK_FLAGS`, :data:`AGE_FLAGS`) take a bool or a string YAML reads as
            one (``"no"``: ``False``); anything else is refused.
        num_envs: batch size; the env has ``batch_size=[num_envs]`` (also for 1).
        seed: one seed for everything (system, queue, noisy age), split with
            :func:`derive_seeds`; ``None`` draws it from torch's global RNG. A policy such as
            ``RandomPolicy`` draws from torch's global RNG: seed that too.
        device, dtype: of the system and every tensor of the stack.
        max_steps: if given, a ``StepCounter(max_steps)`` truncates episodes (then
            ``step_and_maybe_reset`` starts new ones, resetting only the finished envs).

    Raises:
        ValueError: unknown system name or option (naming the closest known one), a flag
            that is no boolean, bad probabilities, bad seed.

    Examples:
        >>> import torch
        >>> from laa_rl.envs import make_env
        >>> env = make_env(
        ...     {"name": "linear_vehicle"},
        ...     {"mode": "fixed", "p": 0.1, "q": 0.3},
        ...     {"known_control": False},
        ...     num_envs=4,
        ...     seed=0,
        ...     max_steps=20,
        ... )
        >>> env.batch_size, type(env.base_env).__name__
        (torch.Size([4]), 'LinearVehicleEnv')
        >>> td = env.rollout(30, break_when_any_done=False)  # random controls
        >>> nxt = td["next"]
        >>> nxt["measurement"].shape, nxt["received_measurement"].shape, nxt["age"].shape
        (torch.Size([4, 30, 6]), torch.Size([4, 30, 6]), torch.Size([4, 30, 2]))

        The age of each group is the slot minus the stamp of the freshest packet received
        (``laa_rl.keys``); ``max_steps`` truncates every episode at 20 slots, and the next
        one starts from slot 0 with age 0:

        >>> bool((nxt["age"] == nxt["slot"] - nxt["received_stamp"]).all())
        True
        >>> bool(nxt["truncated"][:, 19].all()), td["slot"][:, 20].flatten().tolist()
        (True, [0, 0, 0, 0])
        >>> bool((td["age"][:, 20] == 0).all())
        True
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if seed is None:
        seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
    system_seed, network_seed, age_seed = derive_seeds(seed)
    base = make_system(system, num_envs=num_envs, seed=system_seed, device=device, dtype=dtype)
    age_options = _options("age", age, AGE_OPTIONS, AGE_FLAGS)
    age_options.setdefault("target_dim", getattr(base, "target_dim", None))
    transforms = [
        make_network(network, seed=network_seed),
        AgeTransform(in_keys=[keys.MEASUREMENT], seed=age_seed, **age_options),
        InitTracker(keys.IS_INIT),
    ]
    if max_steps is not None:
        transforms.append(StepCounter(max_steps=max_steps))
    return NetworkedEnv(base, Compose(*transforms))
