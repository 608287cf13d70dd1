"""``make_env``: a system, the network and the age layer from one config, seeded from one seed.

    env = make_env({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.1, "q": 0.3},
                   {"known_control": False}, num_envs=1024, seed=0)

returns ``NetworkedEnv(system, Compose(NetworkTransform, AgeTransform, InitTracker))`` (plus
``StepCounter(max_steps)`` when ``max_steps`` is given), a ``TransformedEnv`` whose
``set_seed`` also reaches the transforms (TorchRL's ``TransformedEnv.set_seed`` seeds only
the base env). The system comes from :func:`laa_rl.systems.config.make_system`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from hydra.utils import instantiate
from torchrl.envs import Compose, InitTracker, StepCounter, Transform, TransformedEnv

from laa_rl import keys
from laa_rl.checks import check_flag, closest
from laa_rl.network import NetworkModel
from laa_rl.systems.config import make_system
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
            keys, **laa-rl's keys}`` (docs/systems.md,
            :func:`laa_rl.systems.config.make_system`), or ``{"name": "linear_vehicle" |
            "cartpole", **env kwargs}`` (see :mod:`laa_rl.systems`).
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
