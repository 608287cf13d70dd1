"""Ring buffers indexed by a running counter, grown by doubling (torch only, no TorchRL).

A ring of capacity ``C`` keeps the entry of counter ``k`` (a packet's sequence number, the
call number of a module called once a slot) in cell ``k mod C``; it holds any ``C``
consecutive counters. When more must be held, :func:`grow_ring` re-allocates it with a
larger capacity (:func:`grown_capacity`: doubling) and moves every held entry to cell
``k mod C'``, so lookups by counter are unchanged. :class:`LagBound` keeps a host-side
upper bound of the longest lag a ring must cover, so the growth check costs no device sync
in the common case.

Users: the filters' module-side histories (:mod:`laa_rl.estimators.kalman`,
:mod:`laa_rl.estimators.ukf_history`); the FCFS queue (``laa_rl.network.queue``) can use
:func:`grow_ring` with per-env counters (``first`` an ``[N]`` tensor).
"""

from __future__ import annotations

import torch

__all__ = ["LagBound", "grow_ring", "grown_capacity"]


def grown_capacity(capacity: int, need: int) -> int:
    """The smallest ``capacity * 2**j`` (``j >= 0``) that is at least ``need``."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    while capacity < need:
        capacity *= 2
    return capacity


def grow_ring(ring: torch.Tensor, capacity: int, first: int | torch.Tensor) -> torch.Tensor:
    """``ring`` ``[C, *rest]`` re-allocated with ``capacity >= C`` cells (zeros where empty).

    Args:
        ring: cell ``k mod C`` holds the entry of counter ``k``, for the ``C`` counters
            ``first, first + 1, ..., first + C - 1``.
        capacity: the new number of cells.
        first: the oldest counter held, an int (shared), or an int64 ``[N]`` tensor of one
            counter per env along dim 1 of ``ring`` (``[C, N, ...]``: per-env queues).

    Returns:
        ``[capacity, *rest]`` with the entry of counter ``k`` in cell ``k mod capacity``.
    """
    old_cap = ring.shape[0]
    if capacity < old_cap:
        raise ValueError(f"capacity={capacity} must be >= the current capacity {old_cap}")
    grown = ring.new_zeros(capacity, *ring.shape[1:])
    offsets = torch.arange(old_cap, device=ring.device)
    if isinstance(first, torch.Tensor):  # per env: counters [C, N]
        counters = first[None, :] + offsets[:, None]
        env = torch.arange(ring.shape[1], device=ring.device)[None, :]
        grown[counters % capacity, env] = ring[counters % old_cap, env]
    else:
        counters = first + offsets
        grown[counters % capacity] = ring[counters % old_cap]
    return grown


class LagBound:
    """A host-side upper bound of ``max(lag)`` for an int64 device tensor ``lag`` that grows
    by at most one per call (the slots since each env's anchor).

    :meth:`advance` once per call keeps it an upper bound with no device sync; :meth:`below`
    reads the true maximum (one sync) only when the bound reaches the limit in question.
    """

    def __init__(self) -> None:
        self.value = 0

    def advance(self) -> None:
        """One more call: every lag may have grown by one."""
        self.value += 1

    def below(self, limit: int, lag: torch.Tensor) -> bool:
        """Whether ``max(lag) < limit``; refreshes the bound from ``lag`` if needed."""
        if self.value >= limit:
            self.value = int(lag.max())
        return self.value < limit
