"""The ``torch.Generator`` helpers of the network and the transforms above it (pure torch).

A seed of ``None`` means "drawn from torch's global RNG", so that ``torch.manual_seed``
(and TorchRL's ``set_seed`` path, which calls it in every worker) still makes runs
reproducible. A generator that follows torch's global RNG re-seeds from it when
:func:`torch_seed_epoch` moves, i.e. when ``torch.manual_seed`` has re-seeded that RNG:

* with a seed other than the current global seed (``torch.initial_seed()`` changes: one
  cheap call a check; ``torch.set_rng_state`` with a state of another seed counts too, as
  the state holds its seed);
* in a forked child that still runs at the global seed it inherited from its parent (a
  TorchRL worker of a parent that called ``torch.manual_seed(s)`` and is then seeded with
  the same ``s``): ``torch.initial_seed()`` does not change, so the RNG's state is
  compared with the fresh state of that seed, after a follower has drawn from it. This
  sees the re-seed when nothing else drew from the global RNG before the check (so in
  ``ParallelEnv`` workers, whose policy runs in the parent); the comparison (a copy of the
  RNG's 5 kB state) stops once the child's global seed has changed or the re-seed was seen.

A ``torch.manual_seed`` with the seed already in place is invisible otherwise (nothing in
torch tells it apart from no call); a full reset re-seeds the followers anyway.
"""

from __future__ import annotations

import os

import torch

__all__ = [
    "clone_generator",
    "note_global_draw",
    "seed_from_global_rng",
    "seeded_generator",
    "torch_seed_epoch",
]


class _GlobalSeedWatch:
    """What :func:`torch_seed_epoch` knows of torch's global RNG in this process."""

    __slots__ = ("drawn", "epoch", "fresh_state", "inherited", "seed")

    def __init__(self) -> None:
        self.seed: int | None = torch.initial_seed()  # the global seed at the last look
        self.epoch = 0  # re-seeds seen so far
        self.inherited = False  # a forked child still at the global seed of its parent
        self.fresh_state: torch.Tensor | None = None  # that seed's fresh RNG state
        self.drawn = False  # a follower drew from the global RNG since the fork

    def after_fork_in_child(self) -> None:
        # no torch call inside a fork hook: the next look reads the inherited seed
        self.seed, self.inherited, self.fresh_state, self.drawn = None, True, None, False


_WATCH = _GlobalSeedWatch()
if hasattr(os, "register_at_fork"):  # (POSIX)
    os.register_at_fork(after_in_child=_WATCH.after_fork_in_child)


def torch_seed_epoch() -> int:
    """A count of the re-seeds of torch's global RNG (``torch.manual_seed``) seen in this
    process: a generator that follows the global RNG re-seeds when it moves (module doc)."""
    watch = _WATCH
    seed = torch.initial_seed()
    if watch.seed is None:  # the first look since a fork
        watch.seed = seed
    elif seed != watch.seed:
        watch.seed, watch.epoch, watch.inherited = seed, watch.epoch + 1, False
        watch.fresh_state = None
    elif watch.inherited and watch.drawn:
        if watch.fresh_state is None:
            watch.fresh_state = torch.Generator().manual_seed(seed).get_state()
        if torch.equal(torch.get_rng_state(), watch.fresh_state):
            watch.epoch, watch.inherited, watch.fresh_state = watch.epoch + 1, False, None
    return watch.epoch


def note_global_draw() -> None:
    """Record that a follower drew from torch's global RNG (its state is no longer the
    fresh state of its seed)."""
    _WATCH.drawn = True


def seed_from_global_rng(generator: torch.Generator | None = None) -> int:
    """A seed in ``[0, 2**62)`` drawn from ``generator`` (``None``: torch's global RNG)."""
    if generator is None:
        note_global_draw()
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
