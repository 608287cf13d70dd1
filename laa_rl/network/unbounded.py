"""The infinite-buffer FCFS queue with an erasure channel or a delivery-opportunity trace.

:class:`UnboundedFCFS` runs :class:`~laa_rl.network.FCFSQueue` (its storage, block plan and
slot recursion) behind the coins of :class:`~laa_rl.network.simulator.SlotNetwork`, which
adds the erasures and the traces. The plain FCFS queue (no loss, Bernoulli service) stays
:class:`~laa_rl.network.FCFSQueue` itself. Pure torch.
"""

from __future__ import annotations

import torch
from torch import nn

from laa_rl.network.queue import FCFSQueue
from laa_rl.network.simulator import SlotNetwork

__all__ = ["UnboundedFCFS"]


class UnboundedFCFS(SlotNetwork):
    """``N`` FCFS queues with an infinite (growing) buffer, behind the shared coins.

    The queue is :class:`~laa_rl.network.FCFSQueue` itself, its slots block-planned; the
    erasure channel acts on what it delivers. With Bernoulli service it draws its arrival
    and service coins from this network's generator (one stream: the queue shares the
    generator and ``p``, ``q``); with a delivery-opportunity trace it plans each block of
    this network's coins (the arrival uniforms, the trace's service), and a partial step,
    which puts the envs' trace rows out of line with the block's, takes both coins slot by
    slot.

    Args:
        num_envs, payload_shape: as in :class:`~laa_rl.network.simulator.SlotNetwork`.
        capacity: the initial ring capacity of the queue (it doubles when needed).
        **kwargs: the shared settings of :class:`~laa_rl.network.simulator.SlotNetwork`.
    """

    def __init__(self, num_envs: int, payload_shape=(), *, capacity: int = 64, **kwargs):
        super().__init__(num_envs, payload_shape, **kwargs)
        self.settings["capacity"] = capacity
        # a submodule (its state is saved and converted with it), read as a plain attribute
        queue = FCFSQueue(
            num_envs,
            payload_shape,
            0.5,
            1.0,
            check_finite=False,
            capacity=capacity,
            dtype=self.dtype,
            device=self.device,
            seed=0,
        )
        self.add_module("queue", queue)
        self.queue = queue
        self._share_stream()
        # a load restores the queue's own copy of the shared generator and p, q: share again
        self.register_load_state_dict_post_hook(_share_after_load)
        self.reset()

    def _share_stream(self) -> None:
        """The queue draws from this network's generator (with Bernoulli service: with this
        episode's ``p``, ``q``; with a trace it plans the blocks this network gives it)."""
        self.queue.generator = self.generator
        if self._opportunities is None:
            self.queue._pq = self._pq

    @property
    def arrivals(self) -> torch.Tensor:
        # the queue's own count (with Bernoulli service it flips its arrival coins itself)
        return self.queue.arrivals

    @property
    def length(self) -> torch.Tensor:
        return self.queue.length

    def manual_seed(self, seed: int | None) -> None:
        super().manual_seed(seed)
        if hasattr(self, "queue"):
            self.queue._discard_block()  # its pending draws go too

    def _empty(self, mask: torch.Tensor) -> None:
        if hasattr(self, "queue"):
            if self._opportunities is None:
                self.queue._pq = self._pq  # (varying mode: this episode's)
            self.queue.reset(mask)

    def _prepare_block(self) -> None:
        """With a service trace, the queue plans the block from its coins: the arrival
        uniforms, and the trace's service as uniforms 0 (serve) or 1 (not) against 0.5."""
        if self._opportunities is None or not hasattr(self, "queue"):
            return
        queue, service = self.queue, self._opportunities[self._block_rows]
        queue._drop_plan()
        queue._uniforms = torch.stack([self._uniforms[:, 0], (~service).float()], dim=1)
        queue._pq = torch.stack([self._pq[0], torch.full_like(self._pq[1], 0.5)])
        queue._block_slots, queue._pos = len(service), self._pos

    def _advance(self, payload, slot, arrive, serve, erase, uniforms, active):
        if self._opportunities is None or (active is None and self._rows_fresh):
            delivery = self.queue.step(payload, active=active)  # planned
        else:  # a partial step: the envs' trace rows are out of line with the block's
            delivery = self.queue.step(payload, arrive=arrive, succeed=serve, active=active)
        delivered, out, stamp = delivery
        lost = self._no_envs
        if erase is not None:
            lost = delivered & erase
            delivered = delivered ^ lost
            out = torch.where(lost.view(-1, *[1] * len(self.payload_shape)), 0, out)
            stamp = stamp.masked_fill(lost, -1)
        return delivered, out, stamp, self._no_envs, lost

    def _convert(self, device: torch.device, dtype: torch.dtype | None) -> None:
        super()._convert(device, dtype)
        self.queue._follow_conversion()  # (converted by the same .to(), its buffer says)
        self._share_stream()


def _share_after_load(network: nn.Module, incompatible_keys: object) -> None:
    """``load_state_dict``'s post hook: the queue draws from the network's generator."""
    network._share_stream()
