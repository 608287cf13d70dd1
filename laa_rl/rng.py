"""The random streams of a training run: seeding them, capturing and restoring their states.

A checkpoint holds the states of python's, numpy's and torch's global RNGs and of every
``torch.Generator`` of the env stack (the system's initial states and noise, the network's
arrivals and services, the noisy age), so that a run resumed from a round boundary draws
exactly what an uninterrupted run draws.
"""

from __future__ import annotations

import random
from collections.abc import Mapping

import numpy as np
import torch
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch's global RNG (RandomPolicy draws from the latter)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (the global RNG is what we must seed)
    torch.manual_seed(seed)


def env_generators(env: EnvBase) -> dict[str, torch.Generator]:
    """Every ``torch.Generator`` of an env stack, by where it lives.

    Each stateful part names its own streams: a transform (or base env) with a
    ``generators()`` method returns ``{name: generator}``; a base env without one counts
    its ``rng`` attribute, TorchRL's convention for an env's generator (e.g.
    ``PendulumEnv``), if that is a ``torch.Generator``. The stack is read through TorchRL's
    public API: a ``TransformedEnv``'s ``transform`` (a ``Compose`` is read transform by
    transform) and ``base_env``. Paths read ``"transform.0.queue"``, ``"base_env.rng"``.
    """
    found: dict[str, torch.Generator] = {}
    prefix = ""
    while isinstance(env, TransformedEnv):
        found.update(_transform_generators(env.transform, f"{prefix}transform"))
        env, prefix = env.base_env, f"{prefix}base_env."
    named = getattr(env, "generators", None)
    if callable(named):
        found.update({f"{prefix}{name}": g for name, g in named().items()})
    elif isinstance(getattr(env, "rng", None), torch.Generator):
        found[f"{prefix}rng"] = env.rng
    return found


def _transform_generators(transform: Transform, path: str) -> dict[str, torch.Generator]:
    """The generators a transform (or each transform of a ``Compose``) names."""
    if isinstance(transform, Compose):
        found: dict[str, torch.Generator] = {}
        for index, inner in enumerate(transform):
            found.update(_transform_generators(inner, f"{path}.{index}"))
        return found
    named = getattr(transform, "generators", None)
    return {f"{path}.{name}": g for name, g in named().items()} if callable(named) else {}


def rng_state(env: EnvBase | None = None) -> dict:
    """RNG states of python, numpy, torch and every generator of ``env``."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002
        "torch": torch.get_rng_state(),
    }
    if env is not None:
        state["env"] = {path: g.get_state() for path, g in env_generators(env).items()}
    return state


def set_rng_state(state: Mapping, env: EnvBase | None = None) -> None:
    """Restore what :func:`rng_state` saved."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if env is not None:
        generators = env_generators(env)
        saved = state.get("env", {})
        if set(generators) != set(saved):
            raise ValueError(
                f"checkpoint RNG streams {sorted(saved)} do not match this env's "
                f"{sorted(generators)}"
            )
        for path, generator in generators.items():
            generator.set_state(saved[path])
