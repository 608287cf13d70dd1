"""Finite-buffer single-server disciplines: one ring of ``K`` cells per env (pure torch).

:class:`BufferedQueue` holds at most ``K`` packets (waiting or in service) per env, served
in FCFS order by one server whose every slot succeeds with probability ``q`` (or when a
delivery-opportunity trace says), as in :mod:`laa_rl.keys`. A packet that arrives to a
full buffer is handled by the drop policy:

* ``"arrival"``: the arriving packet is dropped (tail drop);
* ``"oldest"``: the oldest packet (the head, even in service) is dropped and the arrival
  joins the tail (head drop, push-out);
* ``"newest"``: the last packet in the buffer is replaced by the arrival.

With memoryless (geometric) service the packet "in service" is simply the head, so the
age-of-information disciplines are instances: LCFS with preemption is ``K = 1, "oldest"``
(the newest packet replaces the one in service), blocking Geo/Geo/1/1 is ``K = 1,
"arrival"``, and Geo/Geo/1/2* is ``K = 2, "newest"`` (one in service, one waiting place that
the newest arrival takes). Each dropped packet counts in ``dropped``.

A slot of every policy is one row of :func:`slot_table` per env (its state and coins give
the next state, the cells written and read, and the flags), so the disciplines share one
code path of a few indexing ops a slot.
"""

from __future__ import annotations

import functools

import torch

from laa_rl.network.base import Delivery
from laa_rl.network.simulator import SlotNetwork

__all__ = ["DROP_POLICIES", "MAX_BUFFER", "BufferedQueue", "slot_table"]

DROP_POLICIES = ("arrival", "oldest", "newest")
#: the largest finite buffer: the slot table has ``8 K (K + 1)`` rows (29 MB at 256)
MAX_BUFFER = 256
#: the slot table's columns (the last four in the order of the counters)
NEXT, WRITE, READ, ARRIVED, DELIVERED, DROPPED, LOST = range(7)


@functools.lru_cache(maxsize=16)
def slot_table(buffer: int, drop: str) -> torch.Tensor:
    """int64 ``[8 K (K + 1), 7]``: what one slot does, for every state and coins.

    Row ``8 s + c``: an env in state ``s = head K1 + length`` (``K1 = K + 1``; ``head`` the
    ring cell of the oldest packet, ``0 <= length <= K`` packets held) whose slot has the
    coins ``c = arrive + 2 serve + 4 erase``. Columns (:data:`NEXT` ...): ``8 s'`` (the state
    after the slot, times 8, so the next row is ``8 s' + c'``), the cell the arrival is
    written to (``K + 1``: a write sink, where nothing joins), the cell delivered from (``K``:
    the empty packet), and the slot's arrival, delivered, dropped and lost flags (0/1). The module
    docstring says what each drop policy does; with ``erase`` a served packet is lost.
    """
    k1 = buffer + 1
    code = torch.arange(8 * buffer * k1)
    state, coins = code // 8, code % 8
    head, length = state // k1, state % k1
    arrive, serve, erase = coins & 1, (coins >> 1) & 1, (coins >> 2) & 1
    full = (length == buffer).long()
    dropped = arrive * full
    grows = arrive - dropped  # joins a free place
    tail = (head + length) % buffer
    if drop == "newest":  # a full buffer's last packet is replaced
        place, written = torch.where(full.bool(), (tail - 1) % buffer, tail), arrive
    elif drop == "oldest":  # a full buffer's tail cell is its head, which is dropped
        place, written = tail, arrive
        head = (head + dropped) % buffer
    else:
        place, written = tail, grows
    write = torch.where(written.bool(), place, buffer + 1)
    length = length + grows
    served = serve * (length > 0).long()
    delivered, lost = served * (1 - erase), served * erase
    read = torch.where(delivered.bool(), head, buffer)
    after = ((head + served) % buffer) * k1 + length - served
    return torch.stack([8 * after, write, read, arrive, delivered, dropped, lost], dim=1)


class BufferedQueue(SlotNetwork):
    """``N`` FCFS queues of ``buffer`` packets with a drop policy (module docstring).

    A slot is one row of :func:`slot_table` per env, looked up from its state and coins:
    a few indexing ops a slot, whatever the discipline.

    Args:
        num_envs, payload_shape: as in :class:`~laa_rl.network.simulator.SlotNetwork`.
        buffer: ``K``, the packets the system holds (waiting or in service),
            ``1 <= K <=`` :data:`MAX_BUFFER`.
        drop: the drop policy, one of :data:`DROP_POLICIES`.
        **kwargs: the shared settings of :class:`~laa_rl.network.simulator.SlotNetwork`.
    """

    _SAVED = (*SlotNetwork._SAVED, "_payloads", "_stamps", "_state8")
    _MOVED = (*SlotNetwork._MOVED, "_row0", "_table")
    _PAYLOADS = (*SlotNetwork._PAYLOADS, "_payloads")

    def __init__(self, num_envs: int, payload_shape=(), *, buffer: int, drop: str, **kwargs):
        if not 1 <= buffer <= MAX_BUFFER:
            raise ValueError(
                f"buffer must be 1..{MAX_BUFFER} packets, got {buffer} (buffer=None: the "
                "infinite FCFS queue)"
            )
        super().__init__(num_envs, payload_shape, **kwargs)
        self.settings.update(buffer=buffer, drop=drop)
        self.buffer, self.drop = buffer, drop
        # env-major cells: cell c of env i is row i * (K + 2) + c; cell K is the empty packet
        # (zeros, stamp -1) read when nothing is delivered, cell K + 1 a write sink
        self._cells = buffer + 2
        rows = num_envs * self._cells
        self._payloads = torch.zeros(
            rows, *self.payload_shape, dtype=self.dtype, device=self.device
        )
        self._stamps = torch.full((rows,), -1, dtype=torch.int64, device=self.device)
        self._row0 = self._env_index * self._cells
        self._table = slot_table(buffer, drop).to(self.device)
        # 8 x (head cell x (K + 1) + packets held), per env: the row of the table, less coins
        self._state8 = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self.reset()

    @property
    def length(self) -> torch.Tensor:
        return (self._state8 // 8) % (self.buffer + 1)

    def _empty(self, mask: torch.Tensor) -> None:
        self._state8 = self._state8.masked_fill(mask, 0)

    def queued_stamps(self, env: int) -> torch.Tensor:
        """Stamps of env ``env``'s packets, head first (for inspection and tests)."""
        head = int(self._state8[env]) // 8 // (self.buffer + 1)
        cells = (head + torch.arange(int(self.length[env]))) % self.buffer
        return self._stamps[env * self._cells + cells.to(self.device)]

    def _prepare_block(self) -> None:
        """Full steps look up their coins' code (``arrive + 2 serve + 4 erase``), drawn
        for the block's slots left at once (the Gilbert-Elliott channel's states too)."""
        pos = self._pos
        left = self._block_len - pos
        self._planned, bad = left > 0, None
        if not self._planned:
            return
        uniforms = self._uniforms[pos:]
        code = (uniforms[:, 0] < self._pq[0]).long()
        if self._opportunities is None:
            code.add_(uniforms[:, 1] < self._pq[1], alpha=2)
        else:
            code.add_(self._opportunities[self._block_rows[pos:]], alpha=2)
        if self._erasure == "iid":
            code.add_(uniforms[:, 2] < self._episode["loss"], alpha=4)
        elif self._erasure == "gilbert_elliott":
            erase, bad = self._bursty_block(pos)
            code.add_(erase, alpha=4)
        ahead = torch.arange(1, left + 1, device=self.device).unsqueeze(1)
        self._plan = (code, self._slot + ahead, bad, pos)

    def _planned_slot(self, payload: torch.Tensor, pos: int) -> Delivery:
        codes, slots, bad, first = self._plan
        slot = slots[pos - first]
        if bad is not None:
            self._bad = bad[pos - first]
        step = self._table.index_select(0, self._state8 + codes[pos - first])
        write_row, read_row = (step[:, WRITE : READ + 1] + self._row0.unsqueeze(1)).unbind(1)
        self._payloads.index_copy_(0, write_row, payload)
        self._stamps.index_copy_(0, write_row, slot)
        out = self._payloads.index_select(0, read_row)
        stamp = self._stamps.index_select(0, read_row)
        self._state8, self._slot = step[:, NEXT], slot
        self._counts = self._counts + step[:, ARRIVED:].T  # (the counters' order)
        return Delivery(step[:, DELIVERED].bool(), out, stamp)

    def _advance(self, payload, slot, arrive, serve, erase, uniforms, active):
        code = torch.add(self._state8, arrive)
        code.add_(serve, alpha=2)
        if erase is not None:
            code.add_(erase, alpha=4)
        step = self._table.index_select(0, code)
        write_row = self._row0 + step[:, WRITE]
        self._payloads.index_copy_(0, write_row, payload)
        self._stamps.index_copy_(0, write_row, slot)
        read_row = self._row0 + step[:, READ]
        out = self._payloads.index_select(0, read_row)
        stamp = self._stamps.index_select(0, read_row)
        self._state8 = step[:, NEXT]
        delivered, dropped, lost = step[:, DELIVERED:].bool().unbind(1)
        return delivered, out, stamp, dropped, lost
