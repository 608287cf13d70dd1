"""The ``torch.Generator`` helpers of the network and the transforms above it (pure torch).

A seed of ``None`` means "drawn from torch's global RNG", so that ``torch.manual_seed``
(and TorchRL's ``set_seed`` path, which calls it in every worker) still makes runs
reproducible.
"""

from __future__ import annotations

import torch

__all__ = ["clone_generator", "seed_from_global_rng", "seeded_generator"]


def seed_from_global_rng(generator: torch.Generator | None = None) -> int:
    """A seed in ``[0, 2**62)`` drawn from ``generator`` (``None``: torch's global RNG)."""
    return int(torch.randint(0, 2**62, (), dtype=torch.int64, generator=generator))


def seeded_generator(device: torch.device, seed: int | None) -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed`` (``None``: from torch's
    global RNG)."""
    generator = torch.Generator(device=device)
    generator.manual_seed(seed_from_global_rng() if seed is None else int(seed))
    return generator


def clone_generator(generator: torch.Generator | None) -> torch.Generator | None:
    """A new generator on the same device, in the same state (``None`` stays ``None``)."""
    if generator is None:
        return None
    other = torch.Generator(device=generator.device)
    other.set_state(generator.get_state())
    return other
