"""The packets a filter uses over a whole sequence, for the batched whole-sequence filters.

Offline, every slot's inputs are known before the first estimate is made, so the filters'
infinite-buffer logic (:mod:`laa_rl.estimators.kalman`, :mod:`laa_rl.estimators.ukf`) can
be reordered without changing a single estimate. Per env, the *events* are the slots at
which the filter re-anchors: ``is_init`` (restart from y~(t): stamp ``t``) and every packet
newer than the anchor (stamp ``s = t - round(age)`` greater than every stamp used before:
the ``stale="ignore"`` rule). Event ``k`` of an env, delivered at slot ``d_k`` with stamp
``s_k``, gives the posterior ``post_k`` at ``s_k``, and the estimate at every slot
``t in [d_k, d_{k+1})`` is ``post_k`` propagated ``t - s_k`` slots with the model. Stamps
strictly increase along an env's events, so ``post_k`` depends only on ``post_{k-1}``
(propagated ``s_k - s_{k-1}`` slots, then updated): a chain, sequential per env but
batched over envs; the propagations to the output slots are independent of one another
and batch over all events at once. That is where the speed comes from: the per-slot
loop re-does a catch-up of ``age`` sequential steps on few rows, the whole-sequence
filters do the same arithmetic on large batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class PacketEvents:
    """The events of ``N`` envs over ``T`` slots, ``M`` in all, ordered by (env, slot).

    Attributes:
        env: int64 [M], the env of each event.
        slot: int64 [M], ``d_k``, the slot at which it is used.
        stamp: int64 [M], ``s_k`` (``= d_k`` for an ``is_init`` event).
        is_init: bool [M], a restart (else a packet).
        next_slot: int64 [M], ``d_{k+1}`` of the same env, ``T`` after its last event.
        rank: int64 [M], ``k``: the position among the env's events (0: its first slot).
        latest: int64 [N, T], the id (index into ``[M]``) of the newest event with
            ``d_k <= t``, i.e. the one whose posterior the estimate at ``t`` comes from.
    """

    env: torch.Tensor
    slot: torch.Tensor
    stamp: torch.Tensor
    is_init: torch.Tensor
    next_slot: torch.Tensor
    rank: torch.Tensor
    latest: torch.Tensor

    @property
    def num_slots(self) -> int:
        """``T``."""
        return self.latest.shape[1]

    def by_rank(self) -> list[torch.Tensor]:
        """Event ids grouped by rank: entry ``k`` holds the ``k``-th event of every env that
        has one (ascending env), so the predecessor of id ``i`` in entry ``k > 0`` is ``i - 1``.
        """
        order = torch.argsort(self.rank, stable=True)
        counts = torch.bincount(self.rank).tolist()
        return list(torch.split(order, counts))


def packet_events(received: torch.Tensor, is_init: torch.Tensor, age: torch.Tensor) -> PacketEvents:
    """The events (see the module docstring) from ``received``, ``is_init`` [N, T] (bool)
    and the state-group age [N, T] (slots; rounded to the nearest slot and clamped at 0, as
    :func:`~laa_rl.estimators.base.inferred_stamp` does online).

    A packet is used iff its stamp exceeds every stamp used before in the env; as those
    stamps increase, "the anchor" is a running maximum, so one ``cummax`` decides it.
    Packets at an ``is_init`` slot are ignored (the restart wins), as online.
    """
    n, t_len = received.shape
    slots = torch.arange(t_len, device=received.device).expand(n, t_len)
    lag = torch.round(age).clamp_min(0).to(torch.int64)
    stamp = torch.where(is_init, slots, slots - lag)
    candidate = torch.where(received | is_init, stamp, torch.full_like(stamp, -1))
    before = torch.cummax(candidate, dim=1).values.roll(1, dims=1)
    before[:, 0] = -1
    used = is_init | (received & (candidate > before))
    env, slot = used.nonzero().unbind(1)
    m = env.numel()
    ids = torch.arange(m, device=received.device)
    grid = torch.full((n, t_len), -1, dtype=torch.int64, device=received.device)
    grid[env, slot] = ids
    latest = torch.cummax(grid, dim=1).values
    counts = torch.bincount(env, minlength=n)
    first = torch.cumsum(counts, 0) - counts
    next_slot = torch.full_like(slot, t_len)
    same_env = env[1:] == env[:-1]
    next_slot[:-1] = torch.where(same_env, slot[1:], next_slot[:-1])
    return PacketEvents(
        env=env,
        slot=slot,
        stamp=stamp[env, slot],
        is_init=is_init[env, slot],
        next_slot=next_slot,
        rank=ids - first[env],
        latest=latest,
    )
