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
"""

from __future__ import annotations

import torch

from laa_rl.network.simulator import SlotNetwork

__all__ = ["DROP_POLICIES", "BufferedQueue"]

DROP_POLICIES = ("arrival", "oldest", "newest")


class BufferedQueue(SlotNetwork):
    """``N`` FCFS queues of ``buffer`` packets with a drop policy (module docstring).

    Args:
        num_envs, payload_shape: as in :class:`~laa_rl.network.simulator.SlotNetwork`.
        buffer: ``K``, the packets the system holds (waiting or in service), ``>= 1``.
        drop: the drop policy, one of :data:`DROP_POLICIES`.
        **kwargs: the shared settings of :class:`~laa_rl.network.simulator.SlotNetwork`.
    """

    def __init__(self, num_envs: int, payload_shape=(), *, buffer: int, drop: str, **kwargs):
        super().__init__(num_envs, payload_shape, **kwargs)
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
        self._empty_row, self._sink_row = self._row0 + buffer, self._row0 + buffer + 1
        # the ring's next and previous row of every row (one gather moves a pointer)
        cell = torch.arange(rows, device=self.device) % self._cells
        base = torch.arange(rows, device=self.device) - cell
        ring = cell < buffer
        self._next_row = torch.where(ring, base + (cell + 1) % buffer, base + cell)
        self._prev_row = torch.where(ring, base + (cell - 1) % buffer, base + cell)
        # the rows of the head and of the next free place, and the packets held
        self._head = self._row0.clone()
        self._tail = self._row0.clone()
        self._length = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self.reset()

    @property
    def length(self) -> torch.Tensor:
        return self._length

    def _empty(self, mask: torch.Tensor) -> None:
        self._head = torch.where(mask, self._row0, self._head)
        self._tail = torch.where(mask, self._row0, self._tail)
        self._length = self._length.masked_fill(mask, 0)

    def queued_stamps(self, env: int) -> torch.Tensor:
        """Stamps of env ``env``'s packets, head first (for inspection and tests)."""
        head = int(self._head[env]) - env * self._cells
        cells = (head + torch.arange(int(self._length[env]))) % self.buffer
        return self._stamps[env * self._cells + cells.to(self.device)]

    def _advance(self, payload, slot, arrive, serve, erase, uniforms, active):
        head, tail, length = self._head, self._tail, self._length
        full = length == self.buffer
        dropped = arrive & full
        grows = arrive > full  # joins a free place
        if self.drop == "newest":  # a full buffer's last packet is replaced
            place = torch.where(full, self._prev_row[tail], tail)
            moves = grows
        else:  # "oldest": the full buffer's tail is its head, which is dropped
            place, moves = tail, grows if self.drop == "arrival" else arrive
        write_row = torch.where(arrive if self.drop != "arrival" else grows, place, self._sink_row)
        self._payloads.index_copy_(0, write_row, payload)
        self._stamps.index_copy_(0, write_row, slot)
        self._tail = torch.where(moves, self._next_row[tail], tail)
        if self.drop == "oldest":  # the head made room
            head = torch.where(dropped, self._next_row[head], head)
        length = length + grows
        served = serve & (length > 0)
        delivered, lost = served, self._no_envs
        if erase is not None:
            delivered, lost = served & ~erase, served & erase
        read_row = torch.where(delivered, head, self._empty_row)
        out = self._payloads.index_select(0, read_row)
        stamp = self._stamps.index_select(0, read_row)
        self._head = torch.where(served, self._next_row[head], head)
        self._length = length - served.to(torch.int64)
        return delivered, out, stamp, dropped, lost
