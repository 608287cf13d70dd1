"""A system from a config mapping: its ``_target_`` (or the paper's system its ``name``
stands for), called with the runtime arguments it takes, batched when it is unbatched, and
given laa-rl's measurement ``y(t) = [observation(t), u(t-1)]`` when it has none.

The mapping's contract (which keys laa-rl reads, which go to the ``_target_``, the
defaults, the refusals) is docs/systems.md. :func:`laa_rl.envs.make_env` puts the network
and the age layer on the system this returns.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

import torch
from hydra.utils import get_object, instantiate
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv

from laa_rl import keys
from laa_rl.checks import check_choice, check_flag
from laa_rl.systems.observed import ObservedSystemEnv, vector_shape_problem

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
