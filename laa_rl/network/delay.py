"""Per-packet delays: every packet travels on its own, so packets overtake each other.

:class:`DelayLine` gives the packet generated in slot ``s`` a delay of ``D >= 0`` slots and
delivers it in slot ``s + D`` (``D = 0``: in its own slot, age 0). ``D`` is

* ``"fixed"``: a constant, or one value per env and episode drawn uniformly from
  ``[low, high]`` (TorchRL's ``ObservationDelay`` / gymnasium's ``DelayObservation``
  arguments; with ``p = 1`` the received observation is ``y(t - D)``);
* ``"geometric"``: i.i.d. per packet, ``P(D = k) = (1 - q)^k q`` on ``{0, 1, ...}`` (each packet
  served by its own server, Geo/Geo/infinity);
* ``"uniform"``: i.i.d. per packet on ``{low, ..., high}``;
* ``"pmf"``: i.i.d. per packet, ``P(D = k) = pmf[k]``;
* ``"trace"``: a per-packet log (:mod:`laa_rl.network.traces`) decides which slots send a
  packet, its delay and whether it is lost (``p`` is then unused).

Storage: per env a ring indexed by the slot of delivery (cell ``due mod M``), so each slot
reads one cell. Two packets due in the same slot cannot both be delivered (at most one a
slot): the fresher (later) one takes the cell and the older one counts in ``dropped``;
it would carry nothing new to a receiver that keeps the freshest measurement. Unbounded
delays (geometric) grow the ring when a delay does not fit. Pure torch.

Full steps are planned a block at a time (:meth:`DelayLine._plan_block`): a block's
arrivals and delays are known from its draws (or the trace), so the stamp each of its slots
delivers, the drops, the losses and the counters follow at once from the ring's stamps, and
a slot is then three indexing ops (write the payload, write the stamps, read the payload).
The plan uses the same draws as the slot recursion (which partial steps take), so the
results are the same.
"""

from __future__ import annotations

import torch

from laa_rl.network.base import Delivery
from laa_rl.network.simulator import BLOCK_SLOTS, SlotNetwork
from laa_rl.ring_buffer import grow_ring, grown_capacity

__all__ = ["DELAY_KINDS", "DelayLine"]

DELAY_KINDS = ("fixed", "geometric", "uniform", "pmf", "trace")


class DelayLine(SlotNetwork):
    """``N`` networks that delay each packet independently (module docstring).

    Args:
        num_envs, payload_shape: as in :class:`~laa_rl.network.simulator.SlotNetwork`.
        kind: one of :data:`DELAY_KINDS`.
        pmf: the delay pmf (``kind="pmf"``), a tuple summing to 1.
        trace: ``(sent, delay, lost)`` tensors ``[T]`` of a per-packet log (``"trace"``).
        **kwargs: the shared settings; the parameters ``delay`` (``"fixed"``) or ``low``,
            ``high`` (``"uniform"``) come in ``parameters``.
    """

    own_draws = 1
    # (the pmf's cdf stays a float64 CPU tensor: it is moved where it is used)
    _SAVED = (*SlotNetwork._SAVED, "_payloads", "_stamps", "_capacity")
    _SAVED += ("_block_delays", "_code_now", "_block_codes")
    _MOVED = (*SlotNetwork._MOVED, "_trace_code")
    _PAYLOADS = (*SlotNetwork._PAYLOADS, "_payloads")

    def __init__(
        self, num_envs: int, payload_shape=(), *, kind: str, pmf=None, trace=None, **kwargs
    ):
        if trace is not None:
            kwargs["trace_slots"] = len(trace[0])
        super().__init__(num_envs, payload_shape, **kwargs)
        self.settings.update(kind=kind, pmf=pmf, trace=trace)
        self.kind = kind
        self._cdf = None if pmf is None else torch.tensor(pmf, dtype=torch.float64).cumsum(0)
        self._trace_code = None  # per trace slot: the delay, -1 (no packet) or -2 (lost)
        if trace is not None:
            sent, delay, lost = trace
            code = torch.where(lost, -2, delay).masked_fill(~sent, -1)
            self._trace_code = code.to(self.device)
        self._block_delays = None  # [R, N]: the random delays of the block's packets
        self._code_now = self._block_codes = None  # the trace codes of this slot, the block
        # a power of two with room for a block's slots past the longest delay, so a plan
        # never meets a cell of another due slot (see _plan_block)
        self._capacity = grown_capacity(1, self._max_delay() + 1 + BLOCK_SLOTS)
        self._allocate(self._capacity)
        self.reset()

    def _max_delay(self) -> int:
        """The largest delay the source can give (a start for the unbounded geometric)."""
        if self.kind == "fixed":
            return int(self._ranges["delay"][0][1])
        if self.kind == "uniform":
            return int(self._ranges["high"][0][1])
        if self.kind == "pmf":
            return len(self._cdf) - 1
        if self.kind == "trace":
            return max(int(self._trace_code.max()), 0)
        return 63

    def _allocate(self, capacity: int) -> None:
        rows = capacity * self.num_envs
        self._payloads = torch.zeros(
            rows + 2, *self.payload_shape, dtype=self.dtype, device=self.device
        )
        self._stamps = torch.full((rows + 2,), -1, dtype=torch.int64, device=self.device)

    @property
    def length(self) -> torch.Tensor:
        held = self._stamps[: self._capacity * self.num_envs].view(self._capacity, -1) >= 0
        return held.sum(0)

    def _empty(self, mask: torch.Tensor) -> None:
        ring = self._stamps[: self._capacity * self.num_envs].view(self._capacity, -1)
        ring.masked_fill_(mask, -1)

    # ---------------------------------------------------------------------- delays
    def _arrive(self, coin: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        if self.kind != "trace":
            return coin
        if self._rows_fresh:  # this slot's (sent, lost, delay) rows of the block's
            self._code_now = tuple(kind[self._pos - 1] for kind in self._block_codes)
        else:
            self._code_now = _split_codes(self._trace_code[self._rows_now])
        return self._code_now[0]  # the trace sends a packet (received or lost)

    def _prepare_block(self) -> None:
        """The random delays of the block's slots at once, and room for the longest (or
        the trace's codes of the block's slots)."""
        if self.kind == "trace":
            codes = _split_codes(self._trace_code[self._block_rows])
            self._block_codes = codes
        if self.kind not in ("geometric", "uniform", "pmf"):
            self._plan_block(codes if self.kind == "trace" else None)
            return
        uniform = self._uniforms[:, self._coin_rows].to(torch.float64)
        if self.kind == "uniform":
            low, high = self._episode["low"], self._episode["high"]
            spread = (uniform * (high - low + 1)).to(torch.int64)
            delays = low + torch.minimum(spread, high - low)
        elif self.kind == "pmf":
            cdf = self._cdf.to(self.device)
            delays = torch.searchsorted(cdf, uniform, right=True).clamp_max(len(cdf) - 1)
        else:  # geometric on {0, 1, ...}: P(D >= k) = (1 - q)^k
            log_fail = torch.log1p(-self._pq[1].to(torch.float64)).clamp_max(-1e-300)
            delays = (torch.log1p(-uniform) / log_fail).floor().clamp_max(2**40)
            delays = delays.to(torch.int64)
        self._block_delays = delays
        if self._block_len and self.kind == "geometric":
            self._fit(int(delays.max()) + self._block_len)
        self._plan_block((None, None, delays))

    def _plan_block(self, codes) -> None:
        """Plan the block's slots left (``_pos`` on) from the ring's stamps now.

        ``codes``: the block's ``(sent, lost, delay)`` rows ``[R, N]`` (the trace's; the
        random delays' with ``sent`` and ``lost`` None; None for a fixed delay). A slot
        delivers the freshest packet due then: one held before the block, or the latest of
        the block's arrivals due then; an arrival is dropped where its cell already holds
        a packet (one from before the block, or an earlier arrival due in the same slot).
        The ring has room for the block past the longest delay, so each of these cells
        holds only packets due in its own slot.
        """
        pos, num = self._pos, self.num_envs
        left = self._block_len - pos
        self._planned, bad = left > 0, None
        if not self._planned:
            return
        ahead = torch.arange(left, device=self.device).unsqueeze(1)
        slots = self._slot + 1 + ahead  # [J, N]: the slot counter after each slot
        delay = self._episode["delay"].expand(left, num) if codes is None else codes[2][pos:]
        if codes is None or codes[0] is None:
            counted = arrive = self._uniforms[pos:, 0] < self._pq[0]
            lost = torch.zeros_like(arrive)
        else:  # the trace: sent (counted as an arrival), lost in it, or on its way
            counted, lost = codes[0][pos:], codes[1][pos:]
            arrive = counted & ~lost
        mask, stamps = self._capacity - 1, self._stamps
        scratch = self._capacity * num + 1  # (row scratch - 1: the empty packet)
        due_ahead = ahead + delay  # the due slot, counted from the block's first
        due_row = torch.add(self._env_index, (slots + delay) & mask, alpha=num)
        now_row = torch.add(self._env_index, slots & mask, alpha=num)
        # the freshest stamp due in each slot: the ring's, then the block's arrivals (a sink
        # row for those due after the block)
        freshest = stamps.index_select(0, now_row.flatten()).view(left, num)
        freshest = torch.cat([freshest, freshest.new_full((1, num), -1)])
        sink = torch.where(arrive & (due_ahead < left), due_ahead, left)
        freshest.scatter_reduce_(0, sink, slots, reduce="amax")
        leaves = freshest[:left] >= 0
        dropped = self._collisions(arrive, due_row, due_ahead, slots)
        delivered, stamp = leaves, freshest[:left]
        if self._erasure != "none":
            if self._erasure == "iid":
                erase = self._uniforms[pos:, 2] < self._episode["loss"]
            else:
                erase, bad = self._bursty_block(pos)
            delivered = leaves & ~erase
            lost = lost + (leaves & erase).long()  # (a trace's loss and an erasure: 2)
            stamp = stamp.masked_fill(~delivered, -1)
        # the stamps' writes of a slot in one op: its arrival (a sink where it leaves in its
        # own slot, delay 0), then the slot's cell emptied
        write_stamp = torch.where(arrive & (delay > 0), due_row, scratch)
        increments = torch.stack([counted, delivered, dropped, lost], dim=1).long()
        self._plan = (
            slots,
            torch.where(arrive, due_row, scratch),
            torch.cat([write_stamp, now_row], dim=1),
            torch.cat([slots, torch.full_like(slots, -1)], dim=1),
            torch.where(delivered, now_row, scratch - 1),
            delivered,
            stamp,
            increments.cumsum(0).add_(self._counts),
            bad,
            pos,
        )

    def _collisions(
        self, arrive: torch.Tensor, due_row: torch.Tensor, due_ahead: torch.Tensor, slots
    ) -> torch.Tensor:
        """bool ``[J, N]``: the block's arrivals whose cell already holds a packet (one
        from before the block, or the block's first arrival due in the same slot, found
        by the smallest stamp a due slot gets). A fixed delay has none: its packets' due
        slots increase with their stamps."""
        if self.kind == "fixed":
            return torch.zeros_like(arrive)
        held = self._stamps.index_select(0, due_row.flatten()).view_as(arrive) >= 0
        spot = torch.where(arrive, due_ahead, self._capacity)  # (capacity: a sink)
        first = slots.new_full((self._capacity + 1, self.num_envs), torch.iinfo(slots.dtype).max)
        first.scatter_reduce_(0, spot, slots, reduce="amin")
        return arrive & (held | (first.gather(0, spot) < slots))

    def _planned_slot(self, payload: torch.Tensor, pos: int) -> Delivery:
        slots, write, stamp_rows, stamp_values, read, delivered, stamp, counts, bad, first = (
            self._plan
        )
        k = pos - first
        if bad is not None:
            self._bad = bad[k]
        self._payloads.index_copy_(0, write[k], payload)
        self._stamps.index_copy_(0, stamp_rows[k], stamp_values[k])
        self._slot, self._counts = slots[k], counts[k]
        return Delivery(delivered[k], self._payloads.index_select(0, read[k]), stamp[k])

    def _fit(self, longest: int) -> None:
        """Grow the ring (geometric delays) so that a delay of ``longest`` slots fits."""
        if longest < self._capacity:
            return
        capacity = grown_capacity(self._capacity, 2 * (longest + 1))
        num, first = self.num_envs, self._slot + 1  # the dues still to come
        rings = []
        for storage in (self._payloads, self._stamps):
            ring = storage[: self._capacity * num].view(self._capacity, num, *storage.shape[1:])
            if storage is self._stamps:  # the empty cells of the grown ring hold stamp -1
                ring = ring + 1
            rings.append(grow_ring(ring, capacity, first).flatten(0, 1))
        self._capacity = capacity
        self._allocate(capacity)
        self._payloads[: capacity * num] = rings[0]
        self._stamps[: capacity * num] = rings[1] - 1

    # ------------------------------------------------------------------------ slot
    def _advance(self, payload, slot, arrive, serve, erase, uniforms, active):
        num = self.num_envs
        lost = self._no_envs
        if self.kind == "fixed":
            delay = self._episode["delay"]
        elif self.kind == "trace":
            _, lost, delay = self._code_now
            if active is not None:  # (arrive is already False in inactive envs)
                lost = lost & arrive
            arrive = arrive ^ lost  # sent and not lost: it joins the line
        else:
            delay = self._block_delays[self._pos - 1]  # (a per-slot view of the block's)
        # cell-major rings: the cell of slot s is s mod capacity (a power of two)
        mask, scratch = self._capacity - 1, self._capacity * num + 1
        due_row = torch.add(self._env_index, (slot + delay).bitwise_and_(mask), alpha=num)
        dropped = arrive & (self._stamps.index_select(0, due_row) >= 0)
        write_row = torch.where(arrive, due_row, scratch)
        self._payloads.index_copy_(0, write_row, payload)
        self._stamps.index_copy_(0, write_row, slot)
        now_row = torch.add(self._env_index, slot & mask, alpha=num)
        stamp = self._stamps.index_select(0, now_row)
        leaves = stamp >= 0  # (inactive envs: their current cell was emptied last slot)
        delivered = leaves
        if erase is not None:
            delivered = leaves & ~erase
            # a packet the trace loses and one the channel erases may fall in one slot
            lost = lost + (leaves & erase).long()
            stamp = stamp.masked_fill(~delivered, -1)
        self._stamps.index_fill_(0, now_row, -1)  # (the cell is empty where none leaves)
        out = self._payloads.index_select(0, torch.where(delivered, now_row, scratch - 1))
        return delivered, out, stamp, dropped, lost


def _split_codes(code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A trace's codes (the delay, ``-1``: no packet, ``-2``: lost) as ``(sent bool, lost
    bool, delay int64)``."""
    return code != -1, code == -2, code.clamp_min(0)
