"""A batched discrete-time FCFS queue: Bernoulli(p) arrivals, geometric(q) service.

Pure torch (no TorchRL). ``N`` independent queues advance together, one slot per
:meth:`FCFSQueue.step`, following the timing contract of :mod:`laa_rl.keys`:

1. slot counter ``t -> t + 1``;
2. **arrival**: with probability ``p`` the payload given to ``step`` joins the tail with
   stamp ``t + 1``;
3. **service**: if the queue is non-empty, its head is delivered with probability ``q``
   (so a packet arriving to an empty queue may leave in its own slot, system time 0, and at
   most one packet leaves per slot).

Storage is a per-env ring buffer of payloads and stamps (:mod:`laa_rl.network.storage`),
infinite in effect: it doubles its capacity (for every env, keeping order) whenever a queue
could overflow, so no packet is ever dropped and ``arrivals == deliveries + length`` holds
per env and per episode. Varying mode: every reset env draws its ``p < q`` log-uniformly
(:mod:`laa_rl.network.rates`). The slots are simulated a block at a time
(:mod:`laa_rl.network.slots`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from laa_rl.checks import check_int
from laa_rl.network.base import MODES, BatchedNetwork, Delivery
from laa_rl.network.slots import SlotPlan, block_slots, plan_slots, step_slot
from laa_rl.network.storage import allocate_rings, grow_rings, queued_rows
from laa_rl.ring_buffer import grown_capacity

__all__ = ["MODES", "Delivery", "FCFSQueue"]


class FCFSQueue(BatchedNetwork):
    """``N`` independent discrete-time FCFS queues with an infinite (growing) buffer.

    Args:
        num_envs: number of independent queues ``N``.
        payload_shape: shape of one packet's payload (e.g. ``(measurement_dim,)``).
        p: arrival probability per slot in ``(0, 1]``: float or ``N`` entries (fixed mode).
        q: service success probability per slot in ``(0, 1]``: float or ``N`` entries.
        mode: ``"fixed"`` (``p``, ``q`` as given) or ``"varying"`` (log-uniform redraw per
            env at every reset; ``p`` and ``q`` are then ignored).
        q_range: ``(low, high)`` of the varying-mode ``q``, ``0 < low < high <= 1``.
        p_low: lower end of the varying-mode ``p``, ``0 < p_low < q_range[0]``.
        allow_unstable: accept ``p >= q`` (the queue then grows without bound).
        check_finite: raise ``ValueError`` if a payload holds NaN/inf (one host sync per
            step; switch off for speed).
        capacity: initial ring-buffer capacity per env (slots of storage).
        dtype: dtype of the payload storage. ``p`` and ``q`` are float32.
        device: device of every tensor and of the generator.
        seed: seed of the queue's own ``torch.Generator`` (``None``: drawn from torch's
            global RNG, so ``torch.manual_seed`` still makes runs reproducible).

    Attributes (all ``[N]``): ``slot`` (int64, ``t``), ``length`` (int64, packets waiting or
    in service), ``p``, ``q`` (float32), ``arrivals`` and ``deliveries`` (int64, counted since
    the env's last reset).

    Random numbers are drawn in blocks of slots, and a block's slots are simulated at once
    (:mod:`laa_rl.network.slots`, which says what that changes in the streams).

    Examples:
        Two queues, their coins given by hand (``arrive``, ``succeed``) to follow a slot:

        >>> import torch
        >>> from laa_rl.network import FCFSQueue
        >>> queue = FCFSQueue(2, payload_shape=(1,), p=0.5, q=0.6, seed=0)
        >>> both, neither = torch.tensor([True, True]), torch.tensor([False, False])
        >>> out = queue.step(torch.tensor([[1.0], [10.0]]), arrive=both, succeed=neither)
        >>> out.delivered, queue.length  # slot 1: y(1) joins both queues, none served
        (tensor([False, False]), tensor([1, 1]))
        >>> first = torch.tensor([True, False])
        >>> out = queue.step(torch.tensor([[2.0], [20.0]]), arrive=first, succeed=both)
        >>> out.payload.squeeze(-1), out.stamp  # slot 2: the heads (stamp 1) leave
        (tensor([ 1., 10.]), tensor([1, 1]))
        >>> queue.slot, queue.length, queue.arrivals, queue.deliveries
        (tensor([2, 2]), tensor([1, 0]), tensor([2, 1]), tensor([1, 1]))
        >>> queue.queued_stamps(0)  # env 0 still holds y(2)
        tensor([2])

        Coins drawn from the seeded generator (Bernoulli ``p``, ``q``); a partial reset
        empties only the envs of its mask:

        >>> out = queue.step(torch.zeros(2, 1))
        >>> queue.slot
        tensor([3, 3])
        >>> queue.reset(torch.tensor([True, False]))
        >>> queue.slot, queue.length[0]
        (tensor([0, 3]), tensor(0))
    """

    # the state (:mod:`laa_rl.network.base`); the plan of a block is derived again
    _SAVED = (
        *BatchedNetwork._SAVED,
        *("_state_now", "_payloads", "_stamps", "capacity", "_longest_bound"),
        *("_uniforms", "_pos", "_plan_start", "_plan_end", "_block_slots"),
    )
    _PAYLOADS = ("_payloads",)
    _MOVED = ("_env_index",)

    def __init__(
        self,
        num_envs: int,
        payload_shape: Sequence[int] = (),
        p: float | torch.Tensor = 0.1,
        q: float | torch.Tensor = 0.3,
        *,
        mode: str = "fixed",
        q_range: tuple[float, float] = (1e-2, 1.0),
        p_low: float = 1e-3,
        allow_unstable: bool = False,
        check_finite: bool = True,
        capacity: int = 64,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        check_int("num_envs", num_envs, 1)
        check_int("capacity", capacity, 1)
        self._block_slots = block_slots(num_envs)
        super().__init__(
            num_envs,
            payload_shape,
            p,
            q,
            mode=mode,
            q_range=q_range,
            p_low=p_low,
            stable_check=not allow_unstable,
            check_finite=check_finite,
            dtype=dtype,
            device=device,
            seed=seed,
        )
        self.settings.update(allow_unstable=allow_unstable, capacity=capacity)
        # [slot; arrivals; deliveries] per env: one add advances all three. The per-episode
        # counters double as the ring pointers (tail, head): packet number k of env i lives
        # in cell k mod capacity.
        self._state = torch.zeros(3, num_envs, dtype=torch.int64, device=self.device)
        self._env_index = torch.arange(num_envs, dtype=torch.int64, device=self.device)
        self._allocate(grown_capacity(1, capacity))
        self._longest_bound = 0
        self.reset()

    # The state tensors are replaced, never updated in place, so a caller may keep them.
    # In a planned block, the state after a slot is built only when asked for (the slot
    # counter alone comes from the plan).
    @property
    def _state(self) -> torch.Tensor:
        """int64 ``[3, N]``: ``[slot; arrivals; deliveries]`` (reading it changes nothing:
        in a planned block it is built from the plan)."""
        if self._state_now is None:
            return self._plan.state(self._plan_slot)
        return self._state_now

    @_state.setter
    def _state(self, state: torch.Tensor) -> None:
        self._state_now = state

    @property
    def slot(self) -> torch.Tensor:
        """int64 ``[N]``: the current slot ``t`` (0 at reset)."""
        if self._state_now is None:
            return self._plan.slots[self._plan_slot]
        return self._state_now[0]

    @property
    def arrivals(self) -> torch.Tensor:
        """int64 ``[N]``: packets that joined the queue since the env's last reset."""
        return self._state[1]

    @property
    def deliveries(self) -> torch.Tensor:
        """int64 ``[N]``: packets delivered since the env's last reset."""
        return self._state[2]

    @property
    def length(self) -> torch.Tensor:
        """int64 ``[N]``: packets waiting or in service (``arrivals - deliveries``)."""
        if self._state_now is None:  # in a planned block: the block's lengths, once
            if self._plan_lengths is None:
                self._plan_lengths = self._plan.lengths()
            return self._plan_lengths[self._plan_slot]
        return self._state_now[1] - self._state_now[2]

    # ----------------------------------------------------------------------------- setup
    def _allocate(self, capacity: int) -> None:
        """Fresh, empty storage (:mod:`laa_rl.network.storage`)."""
        self.capacity = capacity
        self._payloads, self._stamps = allocate_rings(
            self.num_envs, self.payload_shape, capacity, self.dtype, self.device
        )

    # ---------------------------------------------------------------- state management
    def _saved(self, name: str) -> Any:
        # (the plan is not saved: the state after its last slot is, and the copy plans
        # its slots again)
        return self._state if name == "_state_now" else getattr(self, name)

    def _loaded(self) -> None:
        self._plan = self._plan_lengths = None

    def _convert(self, device: torch.device, dtype: torch.dtype | None) -> None:
        self._settle_state()
        self._plan = self._plan_lengths = None  # planned again, converted
        super()._convert(device, dtype)

    # ----------------------------------------------------------------------------- reset
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Empty the queues of the envs where ``mask`` (bool ``[N]``) is True (all if None).

        Slot and counters restart at 0; varying mode redraws ``p`` and ``q`` of those envs.
        The other envs are untouched (their packets, slot, counters, ``p`` and ``q``).
        """
        self._follow_conversion()
        if mask is None:
            self._state = torch.zeros_like(self._state)
            # pending draws go: after a full reset the stream depends on the generator's
            # state alone, which is what a checkpoint saves (exact resume at a round start)
            self._discard_block()
            if self.mode == "varying":
                self._pq = self._draw_rates()
        else:
            mask = mask.reshape(self.num_envs).to(device=self.device, dtype=torch.bool)
            self._state = self._state.masked_fill(mask, 0)
            if self.mode == "varying":
                self._pq = torch.where(mask, self._draw_rates(), self._pq)
        self._plan = None  # the slots still to come are planned again from the new state

    # ------------------------------------------------------------------------------ step
    def step(
        self,
        payload: torch.Tensor,
        *,
        arrive: torch.Tensor | None = None,
        succeed: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> Delivery:
        """Advance every queue by one slot (arrival, then service) and return the delivery.

        Args:
            payload: ``[N, *payload_shape]``, the measurement generated in this slot; it
                joins the queue with probability ``p`` (stamp: the new slot).
            arrive: optional bool ``[N]`` overriding the Bernoulli(p) arrival draw.
            succeed: optional bool ``[N]`` overriding the Bernoulli(q) service draw
                (used only where the queue is non-empty). Both overrides are for tests and
                trace-driven simulation.
            active: optional bool ``[N]``: only these envs advance (partial steps); the
                others keep their slot and queue and deliver nothing.

        Raises:
            ValueError: ``payload`` of the wrong shape, or (``check_finite``) non-finite.
        """
        payload = self._checked_payload(payload)
        if (
            arrive is not None
            or succeed is not None
            or active is not None
            or self._block_slots == 1
        ):
            return self._step_one(payload, arrive, succeed, active)
        plan = self._plan
        if plan is None or self._pos == self._plan_end:
            plan = self._make_plan()
        slot_in_plan = self._pos - self._plan_start
        self._pos += 1
        # Arrival. The tail cell is always free (length < capacity), so writing it for
        # every env is harmless where nothing arrives: it stays outside the queue.
        self._payloads.index_copy_(0, plan.tails[slot_in_plan], payload)
        self._state_now, self._plan_slot = None, slot_in_plan
        delivered = self._payloads.index_select(0, plan.heads[slot_in_plan])
        return Delivery(plan.served[slot_in_plan], delivered, plan.stamps[slot_in_plan])

    def _make_plan(self) -> SlotPlan:
        """Simulate the slots left in the block of draws at once (:class:`SlotPlan`)."""
        if self._pos == self._block_slots:
            self._draw_block()
        self._ensure_room(self._block_slots - self._pos)
        self._plan_lengths = None
        self._plan = plan_slots(
            self._uniforms[self._pos :],
            self._pq,
            self._state,
            self._stamps,
            self.capacity,
            self._env_index,
        )
        self._plan_start, self._plan_end = self._pos, self._block_slots
        return self._plan

    def _step_one(
        self,
        payload: torch.Tensor,
        arrive: torch.Tensor | None,
        succeed: torch.Tensor | None,
        active: torch.Tensor | None,
    ) -> Delivery:
        """One slot with overridden coins or a partial step (the plan is then redone)."""
        self._ensure_room(1)
        increment = self._increments_of_slot(arrive, succeed)  # [1; arrive; succeed]
        if active is not None:
            active = active.reshape(self.num_envs).to(device=self.device, dtype=torch.int64)
            increment = increment * active
        self._state, served, head_row = step_slot(
            self._state,
            increment,
            payload,
            self._payloads,
            self._stamps,
            self.capacity,
            self._env_index,
        )
        delivered = self._payloads.index_select(0, head_row)
        return Delivery(served, delivered, self._stamps.index_select(0, head_row))

    def _increments_of_slot(
        self, arrive: torch.Tensor | None, succeed: torch.Tensor | None
    ) -> torch.Tensor:
        """Int64 ``[3, N]``: ``[1; arrival; service success]`` of this slot (one row of the
        block of draws is used up unless both coins are given)."""
        if arrive is None or succeed is None:
            if self._pos == self._block_slots:
                self._draw_block()
            drawn_arrive, drawn_succeed = self._uniforms[self._pos] < self._pq
            self._pos += 1
            arrive = drawn_arrive if arrive is None else arrive
            succeed = drawn_succeed if succeed is None else succeed
        self._drop_plan()  # the state moves off the plan
        slot_tick = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        coins = [c.reshape(self.num_envs).to(self.device, torch.bool) for c in (arrive, succeed)]
        return torch.stack([slot_tick, *coins]).to(torch.int64)

    def _draw_block(self) -> None:
        """The uniforms of the coins of the next ``K`` slots, ``[K, 2, N]``."""
        shape = (self._block_slots, 2, self.num_envs)
        self._uniforms = torch.rand(shape, generator=self.generator, device=self.device)
        self._drop_plan()
        self._pos = 0

    def _settle_state(self) -> torch.Tensor:
        """The state, built now from the plan if the last planned slot left it pending."""
        if self._state_now is None:
            self._state_now = self._plan.state(self._plan_slot)
        return self._state_now

    def _drop_plan(self) -> None:
        """Forget the planned slots (the state after the last one is kept)."""
        if getattr(self, "_plan", None) is not None:
            self._settle_state()
        self._plan = self._plan_lengths = None

    def _discard_block(self) -> None:
        self._drop_plan()
        self._uniforms = None
        self._pos = self._plan_start = self._plan_end = self._block_slots

    def _ensure_room(self, slots: int) -> None:
        """Grow the buffer unless it holds the longest queue plus ``slots`` arrivals with a
        quarter to spare.

        ``_longest_bound`` is a host-side upper bound of the longest queue after the slots
        asked for so far (a queue grows by at most one a slot; resets only shorten them),
        so the true maximum is read from the device (one sync) only when the bound comes
        within a quarter of the capacity.
        """
        self._longest_bound += slots
        if 4 * (self._longest_bound + 1) > 3 * self.capacity:
            self._longest_bound = int(self.length.max()) + slots
            need = self._longest_bound + 1
            if 4 * need > 3 * self.capacity:
                self.grow(grown_capacity(self.capacity, 2 * need))

    def grow(self, capacity: int) -> None:
        """Re-allocate every ring buffer with ``capacity`` cells (a power of two).

        Every queued packet keeps its sequence number, so order and content are unchanged.
        """
        if capacity < self.capacity or capacity & (capacity - 1):
            raise ValueError(f"capacity must be a power of two >= {self.capacity}, got {capacity}")
        oldest = self._state[2]  # the oldest packet of env i: number deliveries[i]
        self._payloads, self._stamps = grow_rings(self._payloads, self._stamps, capacity, oldest)
        self.capacity = capacity

    def queued_stamps(self, env: int) -> torch.Tensor:
        """Stamps of env ``env``'s queued packets, head first (for inspection and tests)."""
        first, last = int(self._state[2, env]), int(self._state[1, env])
        rows = queued_rows(env, first, last, self.capacity, self.num_envs)
        return self._stamps[rows.to(self.device)]
