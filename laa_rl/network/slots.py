"""The FCFS queue's slots: one at a time (the recursion), or a block at once (its closed form).

:func:`step_slot` is one slot of the recursion, from its coins (partial steps and
overridden coins take it). For the common step, :class:`~laa_rl.network.FCFSQueue` draws
the arrival and service coins of the next ``R`` slots at once (:func:`block_slots`), and
:func:`plan_slots` turns them, with the queue's counters, into everything each of those
slots does: the storage row its payload goes to, the row it delivers from, whether it
delivers and the delivered stamp. A slot then costs two indexing ops on the payload
storage (store, read). The two agree slot by slot (``tests/test_network_queue.py``).
Pure torch.

Streams: a block is one ``torch.rand(R, 2, N)``; on the CPU it holds exactly the numbers
of ``R`` calls of ``torch.rand(2, N)``, one per slot. A reset, a partial step or overridden
coins plan the rest of the block again from the new state with the same draws, so the
results equal those of one ``torch.rand(2, N)`` per slot, except that a full reset
discards the rest of the block, and in varying mode a reset's ``p``, ``q`` draws come after
the pending block.

The closed form: with ``A_k`` the arrivals and ``S_k`` the service successes counted in
the block up to and including slot ``k``, and ``L`` the queue length before the block, the
deliveries ``d_k = min(d_{k-1} + s_k, L + A_k)`` (service, never more than have arrived)
unroll to ``d_k = S_k + min(0, min_{j <= k} (L + A_j - S_j))``: one running sum (a
matrix product with a lower-triangular matrix of ones) and one running minimum, both
along the block's slots.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

#: about how many uniforms one block draw makes (see :func:`block_slots`)
BLOCK_NUMBERS = 32768
#: the most slots one block of draws serves
MAX_BLOCK_SLOTS = 256
#: below this many envs, torch's ``cummin`` over the slots beats the doubling scan
_CUMMIN_MAX_ENVS = 32


def block_slots(num_envs: int) -> int:
    """Slots served by one block of draws: ``2 * num_envs`` coins a slot, about
    :data:`BLOCK_NUMBERS` a block, at most :data:`MAX_BLOCK_SLOTS` slots."""
    return max(1, min(MAX_BLOCK_SLOTS, BLOCK_NUMBERS // (2 * num_envs)))


class SlotPlan(NamedTuple):
    """The ``R`` slots of a block (row ``k`` of each tensor: the block's ``k``-th slot).

    A few stacked tensors rather than ``R`` views each: thousands of long-lived tensor
    objects per block would slow Python's memory management down.

    Attributes:
        start: int64 ``[3, N]``, ``[slot; arrivals; deliveries]`` before the block.
        slots: int64 ``[R, N]``, the slot counter after each slot.
        arrivals, deliveries: float32 ``[R, N]``, the packets arrived and delivered in the
            block up to and including the slot (see :meth:`state`).
        tails: int64 ``[R, N]``, the storage row the slot's payload is written to (the cell
            after the last queued packet; it joins the queue only if it arrives).
        heads: int64 ``[R, N]``, the row the slot delivers from (the empty row if nothing).
        served: bool ``[R, N]``, a packet is delivered in the slot.
        stamps: int64 ``[R, N]``, the delivered packet's stamp (``-1`` if nothing).
    """

    start: torch.Tensor
    slots: torch.Tensor
    arrivals: torch.Tensor
    deliveries: torch.Tensor
    tails: torch.Tensor
    heads: torch.Tensor
    served: torch.Tensor
    stamps: torch.Tensor

    def state(self, slot: int) -> torch.Tensor:
        """int64 ``[3, N]``, ``[slot; arrivals; deliveries]`` after the block's ``slot``-th
        slot (built on demand: most slots need only the slot counter)."""
        counted = torch.stack([self.arrivals[slot], self.deliveries[slot]]).to(torch.int64)
        return torch.cat([self.slots[slot].unsqueeze(0), counted.add_(self.start[1:])])

    def lengths(self) -> torch.Tensor:
        """int64 ``[R, N]``: the queue lengths after each slot."""
        added = (self.arrivals - self.deliveries).to(torch.int64)
        return added.add_(self.start[1] - self.start[2])


@functools.lru_cache(maxsize=16)
def _ones_lower(slots: int, device: torch.device) -> torch.Tensor:
    """``[slots, slots]`` float32 lower-triangular ones: ``ones_lower @ x`` sums along dim 0."""
    return torch.ones(slots, slots, device=device).tril_()


def step_slot(
    state: torch.Tensor,
    increment: torch.Tensor,
    payload: torch.Tensor,
    payloads: torch.Tensor,
    stamps: torch.Tensor,
    capacity: int,
    env_index: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One slot of ``N`` queues: the state after it, and its delivery's rows.

    Args:
        state: int64 ``[3, N]``, ``[slot; arrivals; deliveries]`` before the slot (the
            counters are the ring pointers, as in :func:`plan_slots`).
        increment: int64 ``[3, N]``, ``[1; arrival coin; service coin]`` (zeros for an env
            that does not step).
        payload: ``[N, *F]``, written to the tail cell (it joins the queue if it arrives).
        payloads, stamps: the storage rings (``[capacity * N + 1, *F]``,
            ``[capacity * N + 2]``; row ``capacity * N`` is the empty packet).
        capacity: ring cells per env; env_index: int64 ``[N]``.

    Returns:
        ``(state after the slot, served bool [N], the row delivered from [N])``.
    """
    after = state + increment
    # a success moves the head on unless the queue is empty: deliveries never overtake
    # arrivals (the packet that just arrived to an empty queue can leave at once)
    torch.minimum(after[2], after[1], out=after[2])
    served = after[2] > state[2]
    num_envs = len(env_index)
    tail_row, head_row = torch.add(env_index, state[1:] & (capacity - 1), alpha=num_envs)
    payloads.index_copy_(0, tail_row, payload)
    stamps.index_copy_(0, tail_row, after[0])
    # envs that deliver nothing read the empty row (zeros, stamp -1)
    return after, served, head_row.masked_fill(~served, capacity * num_envs)


def running_min(values: torch.Tensor) -> torch.Tensor:
    """``values.cummin(0).values`` of a ``[R, N]`` tensor.

    For many envs, ``log2 R`` elementwise minimums over shifted rows (Hillis-Steele) beat
    torch's CPU scan along a non-contiguous dim.
    """
    if values.shape[1] < _CUMMIN_MAX_ENVS:
        return values.cummin(0).values
    shift = 1
    while shift < len(values):
        values = torch.cat([values[:shift], torch.minimum(values[shift:], values[:-shift])])
        shift *= 2
    return values


def plan_slots(
    uniforms: torch.Tensor,
    probabilities: torch.Tensor,
    state: torch.Tensor,
    stamps: torch.Tensor,
    capacity: int,
    env_index: torch.Tensor,
) -> SlotPlan:
    """Simulate ``R`` slots of ``N`` queues from their uniforms and counters.

    Args:
        uniforms: float32 ``[R, 2, N]``, the arrival and service uniforms of each slot
            (a coin is heads where its uniform is below ``[p; q]``).
        probabilities: float32 ``[2, N]``, ``[p; q]``.
        state: int64 ``[3, N]``, ``[slot; arrivals; deliveries]`` before the block; the
            counters double as the ring pointers (packet ``k`` of env ``i`` lives in row
            ``(k mod capacity) * N + i``).
        stamps: int64 ``[capacity * N + 2]``, the stamp ring, then the empty packet's row
            (stamp ``-1``), then a scratch row. The stamps of the block's arrivals are
            written into it now (the slots without arrival write the scratch row); the
            caller ensures room for the longest queue plus ``R`` cells, so no queued
            packet's cell is written.
        capacity: ring cells per env, a power of two.
        env_index: int64 ``[N]``, ``0 .. N - 1``.
    """
    num_slots, num_envs = uniforms.shape[0], uniforms.shape[2]
    empty_row, scratch_row = len(stamps) - 2, len(stamps) - 1
    coins = torch.lt(uniforms, probabilities, out=torch.empty_like(uniforms))  # 0./1.
    coins = coins.view(num_slots, 2 * num_envs)
    arrived_now = coins[:, :num_envs]
    counts = _ones_lower(num_slots, uniforms.device) @ coins  # [R, 2N], up to each slot
    arrivals, successes = counts[:, :num_envs], counts[:, num_envs:]
    arrived, delivered = state[1], state[2]
    # a queue of R or more packets never empties in the block: R stands for any such length
    # (so the float32 counts stay exact)
    length = (arrived - delivered).clamp_max(num_slots).to(counts.dtype)
    deliveries = running_min(arrivals - successes + length).clamp_max_(0).add_(successes)
    # relative to `state`, converted to int64 at once: the slot counter after each slot,
    # and the packet numbers at the tail and at the head before it
    relative = counts.new_empty(num_slots, 3, num_envs)
    relative[:, 0] = torch.arange(1, num_slots + 1, device=counts.device).unsqueeze(1)
    torch.sub(arrivals, arrived_now, out=relative[:, 1])
    relative[0, 2], relative[1:, 2] = 0, deliveries[:-1]
    served = deliveries > relative[:, 2]
    counters = relative.to(torch.int64).add_(state)
    slots, rows = counters[:, 0], counters[:, 1:]
    rows.bitwise_and_(capacity - 1).mul_(num_envs).add_(env_index)  # their storage rows
    tail_rows, head_rows = rows[:, 0], rows[:, 1]
    arrival_rows = tail_rows.masked_fill(arrived_now == 0, scratch_row)
    stamps.scatter_(0, arrival_rows.flatten(), slots.flatten())
    head_rows.masked_fill_(~served, empty_row)  # nothing delivered: the empty row
    delivered_stamps = stamps.index_select(0, head_rows.flatten()).view(num_slots, num_envs)
    return SlotPlan(
        state, slots, arrivals, deliveries, tail_rows, head_rows, served, delivered_stamps
    )
