"""The random streams of a training run: seeding them, capturing and restoring their states.

A checkpoint holds the states of python's, numpy's and torch's global RNGs and of every
``torch.Generator`` of the env stack (the system's initial states and noise, the network's
arrivals and services, the noisy age), so that a run resumed from a round boundary draws
exactly what an uninterrupted run draws.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase

_SKIP_ATTRS = ("_parent", "_container")  # back-references of torchrl transforms


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch's global RNG (RandomPolicy draws from the latter)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (the global RNG is what we must seed)
    torch.manual_seed(seed)


def _find_generators(obj: Any, prefix: str = "env", seen: set | None = None) -> dict:
    """Every ``torch.Generator`` reachable from an env stack, by attribute path.

    Walks the attributes of laa_rl/torchrl objects and ``nn.Module`` children (not the
    transforms' back-references to their env), each object and generator once.
    """
    seen = set() if seen is None else seen
    if id(obj) in seen or not hasattr(obj, "__dict__"):
        return {}
    seen.add(id(obj))
    found: dict[str, torch.Generator] = {}
    for name, value in sorted(vars(obj).items()):
        path = f"{prefix}.{name}"
        if name in _SKIP_ATTRS or id(value) in seen:
            continue
        if isinstance(value, torch.Generator):
            seen.add(id(value))
            found[path] = value
        elif name == "_modules" and isinstance(value, dict):
            for child_name, child in value.items():
                found.update(_find_generators(child, f"{prefix}.{child_name}", seen))
        elif type(value).__module__.split(".")[0] in ("laa_rl", "torchrl"):
            found.update(_find_generators(value, path, seen))
    return found


def rng_state(env: EnvBase | None = None) -> dict:
    """RNG states of python, numpy, torch and every generator of ``env``."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002
        "torch": torch.get_rng_state(),
    }
    if env is not None:
        state["env"] = {path: g.get_state() for path, g in _find_generators(env).items()}
    return state


def set_rng_state(state: Mapping, env: EnvBase | None = None) -> None:
    """Restore what :func:`rng_state` saved."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if env is not None:
        generators = _find_generators(env)
        saved = state.get("env", {})
        if set(generators) != set(saved):
            raise ValueError(
                f"checkpoint RNG streams {sorted(saved)} do not match this env's "
                f"{sorted(generators)}"
            )
        for path, generator in generators.items():
            generator.set_state(saved[path])
