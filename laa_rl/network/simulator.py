"""The common part of the slot-by-slot network simulators (pure torch, ``N`` envs at once).

A simulator advances ``N`` independent networks one slot per :meth:`SlotNetwork.step`, in
the order of :mod:`laa_rl.keys`: the slot counter ``t -> t + 1``; the **arrival** of the
new measurement (Bernoulli ``p``, stamp ``t + 1``, or as a trace says); the discipline's
**service** (Bernoulli ``q`` success, or a delivery-opportunity trace); then an
**erasure** of the delivered packet (i.i.d. with probability ``loss``, or Gilbert-Elliott).
At most one packet is delivered per slot.

This base class holds what every discipline shares: ``p`` and ``q`` per env (fixed, or drawn
per episode as :mod:`laa_rl.network.rates` says), the per-episode draws of the model's other
parameters (:mod:`laa_rl.network.params`), the erasure channel, the trace offsets, the
counters and the generator. A discipline (a subclass) implements :meth:`_advance`: what
its storage does in one slot given the coins. The uniforms are drawn a block of slots at a
time (one ``torch.rand(R, rows, N)``: on the CPU the numbers of ``R`` calls of
``torch.rand(rows, N)``) and compared with the probabilities once a block (again after a
reset that redraws them).

Counters (int64 ``[N]``, since the env's last reset): ``arrivals`` (packets that entered the
network), ``deliveries`` (delivered to the receiver), ``dropped`` (discarded by the
discipline: a full buffer, a preempted or replaced packet, one overtaken in its slot of
delivery) and ``lost`` (erased on the link, or lost in a trace), so that
``arrivals == deliveries + dropped + lost + length`` in every env: no packet disappears
uncounted.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence

import torch

from laa_rl.network.base import BatchedNetwork, Delivery
from laa_rl.network.params import Range, draw_parameter

__all__ = ["BLOCK_SLOTS", "GILBERT_ELLIOTT_KEYS", "SlotNetwork"]

#: the most slots one block of draws serves
BLOCK_SLOTS = 64

#: the Gilbert-Elliott channel's parameters: transitions good -> bad and bad -> good per
#: slot, and the loss probability of a delivered packet in each state
GILBERT_ELLIOTT_KEYS = ("good_to_bad", "bad_to_good", "loss_good", "loss_bad")
_COUNTERS = ("slot", "arrivals", "deliveries", "dropped", "lost")


class SlotNetwork(BatchedNetwork, ABC):
    """Base of the batched slot-by-slot network simulators (see the module docstring).

    Args:
        num_envs: ``N``.
        payload_shape: shape of one packet's payload.
        p, q: arrival and service probabilities per slot in ``(0, 1]`` (float or ``N``
            entries), fixed mode.
        mode: ``"fixed"`` or ``"varying"`` (``p``, ``q`` drawn per env at every reset).
        q_range, p_low: the varying-mode ranges (:mod:`laa_rl.network.rates`).
        stable_check: refuse ``p >= q`` (disciplines whose buffer can grow without bound).
        parameters: the model's other scalar parameters, ``name -> ((low, high), integer)``;
            each env draws its value at every reset (a constant when ``low == high``); the
            drawn values are ``self.parameter(name)``.
        loss: i.i.d. erasure probability range of a delivered packet (``None``: none).
        gilbert_elliott: ranges of :data:`GILBERT_ELLIOTT_KEYS` (``None``: no bursty loss);
            every env starts an episode in the good state.
        opportunities: bool ``[T]``, a delivery-opportunity trace replacing the Bernoulli
            ``q`` service coin (``None``: Bernoulli ``q``).
        trace_slots: the period of the model's traces (each env plays them from its own
            random offset, drawn at every reset, and wraps around).
        check_finite, dtype, device, seed: as in :class:`~laa_rl.network.FCFSQueue`.
    """

    #: uniforms per env and slot the discipline draws itself (after the shared coins)
    own_draws = 0
    # the state (saved, restored, converted) and the constants derived from the settings
    _SAVED = (
        *BatchedNetwork._SAVED,
        *("_episode", "_bad", "_offset", "_slot", "_counts", "_empty_payload"),
        *("_uniforms", "_pos", "_block_len", "_slot_coins", "_slot_uniforms"),
        *("_block_rows", "_block_service", "_rows_now", "_rows_fresh", "_planned", "_plan"),
    )
    _MOVED = ("_opportunities", "_env_index", "_all_envs", "_no_envs")
    _PAYLOADS = ("_empty_payload",)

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
        stable_check: bool = False,
        parameters: Mapping[str, tuple[Range, bool]] | None = None,
        loss: Range | None = None,
        gilbert_elliott: Mapping[str, Range] | None = None,
        opportunities: torch.Tensor | None = None,
        trace_slots: int | None = None,
        check_finite: bool = True,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(
            num_envs,
            payload_shape,
            p,
            q,
            mode=mode,
            q_range=q_range,
            p_low=p_low,
            stable_check=stable_check,
            check_finite=check_finite,
            dtype=dtype,
            device=device,
            seed=seed,
        )
        self.settings.update(
            stable_check=stable_check,
            parameters=parameters,
            loss=loss,
            gilbert_elliott=gilbert_elliott,
            opportunities=opportunities,
            trace_slots=trace_slots,
        )
        ranges = dict(parameters or {})
        if loss is not None:
            ranges["loss"] = (loss, False)
        for key in GILBERT_ELLIOTT_KEYS if gilbert_elliott is not None else ():
            ranges[key] = (gilbert_elliott[key], False)
        self._ranges = ranges
        self._episode = {name: self._draw(name) for name in ranges}
        self._erasure = "none" if loss is None else "iid"
        self._erasure = "gilbert_elliott" if gilbert_elliott is not None else self._erasure
        self._bad = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._opportunities = None if opportunities is None else opportunities.to(self.device)
        if self._opportunities is not None:
            trace_slots = len(self._opportunities) if trace_slots is None else trace_slots
        self._trace_slots = trace_slots
        self._offset = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._block_rows = self._block_service = self._rows_now = None
        self._rows_fresh = False
        self._coin_rows = 2 + {"none": 0, "iid": 1, "gilbert_elliott": 2}[self._erasure]
        self._slot = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._counts = torch.zeros(
            len(_COUNTERS) - 1, num_envs, dtype=torch.int64, device=self.device
        )
        self._env_index = torch.arange(num_envs, device=self.device)
        self._all_envs = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self._no_envs = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        # the block of draws (see _draw_block), empty until the first step
        self._uniforms = torch.empty(
            0, self._coin_rows + self.own_draws, num_envs, device=self.device
        )
        self._pos = self._block_len = 0
        self._slot_coins, self._slot_uniforms = [(), (), ()], [()] * 4
        # the rest of the block is planned (_planned_slot, from _plan: a discipline's own
        # tuple of tensors); a partial step ends that
        self._planned, self._plan = False, None
        self._empty_payload = torch.zeros(
            num_envs, *self.payload_shape, dtype=dtype, device=self.device
        )

    # ------------------------------------------------------------------ what it shows
    @property
    def slot(self) -> torch.Tensor:
        """int64 ``[N]``: the current slot ``t`` (0 at reset)."""
        return self._slot

    @property
    def arrivals(self) -> torch.Tensor:
        """int64 ``[N]``: packets that entered the network since the env's last reset."""
        return self._counts[0]

    @property
    def deliveries(self) -> torch.Tensor:
        """int64 ``[N]``: packets delivered to the receiver since the env's last reset."""
        return self._counts[1]

    @property
    def dropped(self) -> torch.Tensor:
        """int64 ``[N]``: packets the discipline discarded since the env's last reset."""
        return self._counts[2]

    @property
    def lost(self) -> torch.Tensor:
        """int64 ``[N]``: packets erased on the link (or lost in a trace) since the reset."""
        return self._counts[3]

    @property
    @abstractmethod
    def length(self) -> torch.Tensor:
        """int64 ``[N]``: packets held by the network (waiting, in service or in flight)."""

    @property
    def trace_offset(self) -> torch.Tensor:
        """int64 ``[N]``: the trace row each env played in slot 1 of its episode."""
        return self._offset

    def parameter(self, name: str) -> torch.Tensor:
        """``[N]``: this episode's value of the model parameter ``name`` per env."""
        return self._episode[name]

    # ---------------------------------------------------------------------- seeding
    def _discard_block(self) -> None:
        if hasattr(self, "_uniforms"):
            self._uniforms, self._pos, self._block_len = self._uniforms[:0], 0, 0

    def _draw(self, name: str) -> torch.Tensor:
        value_range, integer = self._ranges[name]
        return draw_parameter(
            value_range, self.num_envs, self.generator, self.device, integer=integer
        )

    # ----------------------------------------------------------------------- reset
    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Empty the networks of the envs where ``mask`` (bool ``[N]``) is True (all if
        None): counters to 0, parameters drawn again (varying ``p``, ``q``; ranges), the
        channel back to its good state, a new trace offset. Other envs are untouched."""
        self._follow_conversion()
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = mask.reshape(self.num_envs).to(device=self.device, dtype=torch.bool)
        self._slot = self._slot.masked_fill(mask, 0)
        self._counts = self._counts.masked_fill(mask, 0)
        if self.mode == "varying":
            self._pq = torch.where(mask, self._draw_rates(), self._pq)
        for name in self._ranges:
            self._episode[name] = torch.where(mask, self._draw(name), self._episode[name])
        self._bad = self._bad & ~mask
        if self._trace_slots is not None:
            offset = torch.randint(
                0, self._trace_slots, (self.num_envs,), generator=self.generator, device=self.device
            )
            self._offset = torch.where(mask, offset, self._offset)
        self._empty(mask)
        self._flip_coins()  # the rest of the block, with the new probabilities and offsets

    @abstractmethod
    def _empty(self, mask: torch.Tensor) -> None:
        """The discipline empties its storage in the envs of ``mask``."""

    # ------------------------------------------------------------------------ step
    def step(self, payload: torch.Tensor, *, active: torch.Tensor | None = None) -> Delivery:
        """Advance every network by one slot and return what it delivers.

        Args:
            payload: ``[N, *payload_shape]``, the measurement generated in this slot.
            active: optional bool ``[N]``: only these envs advance (partial steps).

        Raises:
            ValueError: ``payload`` of the wrong shape, or (``check_finite``) non-finite.
        """
        payload = self._checked_payload(payload)
        if self._pos == self._block_len:
            self._draw_block()
        pos = self._pos
        self._pos += 1
        if active is None and self._planned:
            return self._planned_slot(payload, pos)
        if self._planned:  # a partial step: slot by slot to the block's end
            self._planned = False
            self._split_coins()
        tick = self._all_envs
        if active is not None:
            tick = active.reshape(self.num_envs).to(device=self.device, dtype=torch.bool)
            active = tick
        slot = self._slot + tick
        if self._trace_slots is not None:
            self._rows_now = self._trace_rows(slot, active)
        arrive = self._arrive(self._slot_coins[0][pos], slot)
        serve = self._slot_coins[1][pos]
        if self._opportunities is not None:
            if self._rows_fresh:
                serve = self._block_service[pos]
            else:
                serve = self._opportunities[self._rows_now]
        if active is not None:
            arrive, serve = arrive & active, serve & active
        erase = None
        if self._erasure == "iid":
            erase = self._slot_coins[2][pos]
        elif self._erasure == "gilbert_elliott":
            erase = self._bursty_erasure(
                self._slot_uniforms[2][pos], self._slot_uniforms[3][pos], active
            )
        own = self._slot_uniforms[self._coin_rows][pos] if self.own_draws else None
        delivered, out, stamp, dropped, lost = self._advance(
            payload, slot, arrive, serve, erase, own, active
        )
        self._slot = slot
        self._counts = self._counts + torch.stack([arrive, delivered, dropped, lost])
        return Delivery(delivered, out, stamp)

    def _draw_block(self) -> None:
        """The uniforms of the next slots at once, ``[R, rows, N]`` (on the CPU the numbers
        of ``R`` calls of ``torch.rand(rows, N)``), and their Bernoulli coins."""
        rows = self._coin_rows + self.own_draws
        slots = max(1, min(BLOCK_SLOTS, 32768 // (rows * self.num_envs)))
        shape = (slots, rows, self.num_envs)
        self._uniforms = torch.rand(shape, generator=self.generator, device=self.device)
        self._pos, self._block_len = 0, slots
        self._flip_coins()

    def _flip_coins(self) -> None:
        """Prepare the block's slots left: the trace rows, the discipline's block
        (:meth:`_prepare_block`) and, unless it planned them, the coins of each slot."""
        if self._trace_slots is not None:  # the rows of the block's slots, if all are full
            ahead = torch.arange(self._block_len, device=self.device).unsqueeze(1)
            first = self._offset + self._slot - self._pos  # row of block slot 0
            self._block_rows = (first + ahead).remainder(self._trace_slots)
            self._rows_fresh = True
            if self._opportunities is not None:
                self._block_service = self._opportunities[self._block_rows].unbind(0)
        self._prepare_block()
        if not self._planned:
            self._split_coins()

    def _split_coins(self) -> None:
        """The block's coins from its uniforms and this episode's probabilities: arrival
        (``p``), service (``q``) and, with i.i.d. loss, erasure (``loss``)."""
        thresholds = [self._pq[0], self._pq[1]]
        if self._erasure == "iid":
            thresholds.append(self._episode["loss"])
        coins = self._uniforms[:, : len(thresholds)] < torch.stack(thresholds)
        # per kind, one view per slot (unbind: cheaper than indexing a tensor every slot)
        self._slot_coins = [kind.unbind(0) for kind in coins.unbind(1)]
        self._slot_uniforms = [kind.unbind(0) for kind in self._uniforms.unbind(1)]

    def _prepare_block(self) -> None:  # noqa: B027 (an optional hook, empty by default)
        """What the discipline derives from a block of uniforms at once (none here); a
        discipline that plans the block's slots left from the state now sets
        ``_planned``."""

    def _planned_slot(self, payload: torch.Tensor, pos: int) -> Delivery:
        """Block slot ``pos`` from the plan (a full step; only where ``_planned``)."""
        raise RuntimeError(
            f"{type(self).__name__} set _planned in _prepare_block without a _planned_slot "
            "to step the plan"
        )

    def _arrive(self, coin: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """bool ``[N]``: a packet enters the network in this slot (``coin``: Bernoulli
        ``p``)."""
        return coin

    def _trace_rows(self, slot: torch.Tensor, active: torch.Tensor | None) -> torch.Tensor:
        """int64 ``[N]``: the trace row each env plays in ``slot`` (its offset, wrapped):
        the block's precomputed rows while every step is a full one, else computed now
        (a partial step puts the envs' slots out of line with the block's)."""
        if active is not None:
            self._rows_fresh = False
        if self._rows_fresh:
            return self._block_rows[self._pos - 1]  # (only for a discipline that asks)
        return (self._offset + slot - 1).remainder(self._trace_slots)

    def _bursty_block(self, pos: int) -> tuple[torch.Tensor, torch.Tensor]:
        """bool ``[J, N]`` ``(erase, bad)`` of the block's slots left (``pos`` on): the
        Gilbert-Elliott channel of :meth:`_bursty_erasure` over full steps at once. A slot
        sets the state whatever it was (its uniform makes both moves agree), keeps it or
        flips it; the state after a slot is the last setting slot's, flipped once per flip
        since (the state before the block where none set it)."""
        move, erase = self._uniforms[pos:, 2], self._uniforms[pos:, 3]
        stay_bad = move >= self._episode["bad_to_good"]
        go_bad = move < self._episode["good_to_bad"]
        ahead = torch.arange(len(move), device=self.device).unsqueeze(1).expand_as(move)
        last_set = torch.where(stay_bad == go_bad, ahead, -1).cummax(0).values
        flips = (go_bad & ~stay_bad).cumsum(0)
        at, was_set = last_set.clamp_min(0), last_set >= 0
        start = torch.where(was_set, go_bad.gather(0, at), self._bad)
        flipped = flips - torch.where(was_set, flips.gather(0, at), 0)
        bad = start ^ flipped.bitwise_and_(1).bool()
        loss = torch.where(bad, self._episode["loss_bad"], self._episode["loss_good"])
        return erase < loss, bad

    def _bursty_erasure(
        self, move: torch.Tensor, erase: torch.Tensor, active: torch.Tensor | None
    ) -> torch.Tensor:
        """bool ``[N]``: the Gilbert-Elliott link erases a packet delivered in this slot
        (its state moves first, once a slot, in active envs)."""
        stay_bad = move >= self._episode["bad_to_good"]
        go_bad = move < self._episode["good_to_bad"]
        bad = torch.where(self._bad, stay_bad, go_bad)
        self._bad = bad if active is None else torch.where(active, bad, self._bad)
        loss = torch.where(self._bad, self._episode["loss_bad"], self._episode["loss_good"])
        return erase < loss

    @abstractmethod
    def _advance(
        self,
        payload: torch.Tensor,
        slot: torch.Tensor,
        arrive: torch.Tensor,
        serve: torch.Tensor,
        erase: torch.Tensor | None,
        uniforms: torch.Tensor,
        active: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One slot of the discipline: ``(delivered bool [N], payload [N, *F] (zeros where
        none), stamp int64 [N] (-1 where none), dropped bool [N], lost [N])``; ``lost`` is
        bool, or int64 where a slot may lose two packets (a trace's own loss and an erasure
        of the packet leaving).

        ``erase`` (bool ``[N]``, ``None``: no erasure channel): a packet leaving the
        network in this slot is lost instead of delivered (it counts in ``lost``).
        ``uniforms`` (``[N]``, with ``own_draws``; else ``None``) is the slot's own uniform
        of the discipline; ``arrive`` and ``serve`` are already False in inactive envs."""
