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
"""

from __future__ import annotations

import torch

from laa_rl.network.simulator import SlotNetwork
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
        self._capacity = grown_capacity(1, self._max_delay() + 1)  # a power of two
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
            self._block_codes = tuple(kind.unbind(0) for kind in codes)
        if self.kind not in ("geometric", "uniform", "pmf"):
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
        self._block_delays = delays.unbind(0)
        if self._block_len and self.kind == "geometric":
            self._fit(int(delays.max()))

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
            lost = lost | (leaves & erase)
            stamp = stamp.masked_fill(~delivered, -1)
        self._stamps.index_fill_(0, now_row, -1)  # (the cell is empty where none leaves)
        out = self._payloads.index_select(0, torch.where(delivered, now_row, scratch - 1))
        return delivered, out, stamp, dropped, lost


def _split_codes(code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A trace's codes (the delay, ``-1``: no packet, ``-2``: lost) as ``(sent bool, lost
    bool, delay int64)``."""
    return code != -1, code == -2, code.clamp_min(0)
