"""The online estimator's per-stream state and its slot-by-slot stepping, on checked inputs.

:class:`StreamStepper` holds, per stream, the freshest packet received (``y~``, its stamp
and send time), the stream's clock (the grid's origin, the last slot stepped, the latest
time seen), the packet counters and the last estimate, in numpy (cheap per element), and
steps a core (:mod:`laa_rl.online.cores`) slot by slot: each slot hands the core the inputs
the age layer hands an estimator in the simulator (``y~``, its age in slots, whether it was
refreshed, ``is_init`` on the stream's first slot). :meth:`StreamStepper.state_dict` saves
all of it as tensors. The rules it applies (time to slots, fresher / stale / duplicate,
clock skew) are :mod:`laa_rl.online.estimator`'s; the checks of what it is given are
:mod:`laa_rl.online.inputs`'.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import numpy as np
import torch

from laa_rl.online.cores import CellCore, ModuleCore
from laa_rl.online.fused import FusedLAACell
from laa_rl.online.inputs import check_state

__all__ = ["COUNTERS", "ClockSkewWarning", "StreamStepper"]

#: the packet counters per stream, in the order of ``counts`` [num_streams, 4]
COUNTERS = ("accepted", "stale", "duplicate", "future")


class ClockSkewWarning(UserWarning):
    """A packet's ``sent_at`` lies in the future of the slot it is used at (clamped)."""


class StreamStepper:
    """The per-stream bookkeeping and the stepping of ``core``.

    Args:
        core: the per-slot step of the estimator, one state per stream.
        dt: slot length, seconds.
        num_streams, measurement_dim, target_dim: sizes.
        known_control: ``y~``'s control part is the held applied control (control age 0).
        origin: time of slot 0 for every stream, seconds; ``None``: each stream's first
            ``sent_at``.
    """

    #: the arrays of :meth:`state_dict` besides the core's
    STATE_NAMES = (
        "started",
        "stepped",
        "origin_s",
        "slot",
        "latest_s",
        "held",
        "held_stamp",
        "held_sent_s",
        "pending",
        "held_control",
        "last_estimate",
        "last_age",
        "counts",
    )

    def __init__(
        self,
        core: FusedLAACell | CellCore | ModuleCore,
        *,
        dt: float,
        num_streams: int,
        measurement_dim: int,
        target_dim: int,
        known_control: bool,
        origin: float | None,
    ) -> None:
        self.core = core
        self.dt, self.num_streams = dt, num_streams
        self.measurement_dim, self.target_dim = measurement_dim, target_dim
        self.known_control, self.origin = known_control, origin
        s, m = num_streams, measurement_dim
        self.started = np.zeros(s, dtype=bool)  # a packet has come
        self.origin_s = np.zeros(s)  # seconds of slot 0 of the stream's grid
        self.stepped = np.zeros(s, dtype=bool)  # stepped once: past its start
        self.slot = np.zeros(s, dtype=np.int64)  # the last slot stepped
        self.latest_s = np.full(s, -math.inf)  # the latest time seen
        self.held = np.zeros((s, m))  # y~
        self.held_stamp = np.zeros(s, dtype=np.int64)  # its stamp (slot)
        self.held_sent_s = np.full(s, -math.inf)  # its sent_at
        self.pending = np.zeros(s, dtype=bool)  # a fresher y~ not yet stepped
        self.held_control = np.zeros((s, m - target_dim))  # known control, held
        self.last_estimate = np.full((s, target_dim), math.nan)
        self.last_age = np.zeros(s, dtype=np.int64)
        self.counts = np.zeros((s, len(COUNTERS)), dtype=np.int64)
        self._all = np.arange(s)

    # --- the clock ---------------------------------------------------------------------
    def slot_of(self, time_s: np.ndarray, streams: np.ndarray) -> np.ndarray:
        """The slots (int64) of times ``time_s`` [K] (s) on the grids of ``streams`` [K]."""
        return np.floor((time_s - self.origin_s[streams]) / self.dt + 0.5).astype(np.int64)

    def _slot_one(self, time_s: float, stream: int) -> int:
        """:meth:`slot_of` of one time and stream, in Python floats (the same IEEE ops)."""
        return math.floor((time_s - self.origin_s[stream]) / self.dt + 0.5)

    # --- packets in --------------------------------------------------------------------
    def _stage(self, streams: np.ndarray, payload: np.ndarray, sent_s: np.ndarray) -> None:
        """Make the fresher packets the held ``y~`` (used from the next slot stepped) and
        count each packet: accepted, stale or duplicate."""
        new = ~self.started[streams]
        if new.any():  # a stream's first packet sets its grid (slot 0 at its sent_at)
            rows = streams[new]
            self.origin_s[rows] = sent_s[new] if self.origin is None else self.origin
            self.started[rows] = True
        held_sent = self.held_sent_s[streams]
        fresher = sent_s > held_sent
        if fresher.all():  # the common case: only fresh packets
            self.counts[streams, 0] += 1
            rows, fresh_payload, fresh_sent = streams, payload, sent_s
        else:
            same = (sent_s == held_sent) & (payload == self.held[streams]).all(-1)
            self.counts[streams, 0] += fresher
            self.counts[streams, 1] += ~fresher & ~same
            self.counts[streams, 2] += same
            rows, fresh_payload, fresh_sent = streams[fresher], payload[fresher], sent_s[fresher]
        if rows.size:
            self.held[rows] = fresh_payload
            self.held_sent_s[rows] = fresh_sent
            self.held_stamp[rows] = self.slot_of(fresh_sent, rows)
            self.pending[rows] = True

    def _stage_one(self, s: int, payload: np.ndarray, sent_s: float) -> None:
        """:meth:`_stage` of one packet of stream ``s``, in scalars."""
        if not self.started[s]:
            self.origin_s[s] = sent_s if self.origin is None else self.origin
            self.started[s] = True
        held_sent = self.held_sent_s[s]
        if sent_s > held_sent:
            self.counts[s, 0] += 1
            self.held[s] = payload
            self.held_sent_s[s] = sent_s
            self.held_stamp[s] = self._slot_one(sent_s, s)
            self.pending[s] = True
        elif sent_s == held_sent and bool((payload == self.held[s]).all()):
            self.counts[s, 2] += 1
        else:
            self.counts[s, 1] += 1

    # --- stepping ----------------------------------------------------------------------
    def _advance(self, streams: np.ndarray, target: np.ndarray) -> None:
        """Step ``streams`` [K] slot by slot up to the slots ``target`` [K]. A stream not
        stepped yet starts at the stamp of its freshest packet (``is_init`` there); one
        whose start lies after its target (its first packet sent in the future of now) has
        its stamp clamped to the target (:class:`ClockSkewWarning`)."""
        fresh = ~self.stepped[streams]
        if fresh.any():
            rows = streams[fresh]
            late = self.held_stamp[rows] > target[fresh]
            if late.any():
                self._warn_future(rows[late], self.held_stamp[rows[late]] - target[fresh][late])
                self.held_stamp[rows[late]] = target[fresh][late]
            self.slot[rows] = self.held_stamp[rows] - 1
        steps = target - self.slot[streams]
        most = int(steps.max()) if steps.size else 0
        every = streams.size == self.num_streams and (
            self.num_streams == 1 or bool((streams == self._all).all())
        )
        for j in range(most):
            active = steps > j
            if active.all():
                self._step(None if every else streams)
            else:
                self._step(streams[active])

    def _advance_one(self, s: int, target: int) -> None:
        """:meth:`_advance` of one stream."""
        if not self.stepped[s]:
            if self.held_stamp[s] > target:
                self._warn_future(self._all[s : s + 1], np.array([self.held_stamp[s] - target]))
                self.held_stamp[s] = target
            self.slot[s] = self.held_stamp[s] - 1
        rows = None if self.num_streams == 1 else self._all[s : s + 1]
        for _ in range(int(target - self.slot[s])):
            self._step(rows, one=s)

    def _warn_future(self, rows: np.ndarray, ahead: np.ndarray) -> None:
        warnings.warn(
            f"stream(s) {rows.tolist()}: a packet's sent_at is {ahead.tolist()} slot(s) in "
            "the future of the slot it is used at; its stamp is clamped to that slot (age 0; "
            "clock skew?)",
            ClockSkewWarning,
            stacklevel=4,
        )
        self.counts[rows, 3] += 1

    def _step(self, rows: np.ndarray | None, one: int | None = None) -> None:
        """One slot of ``rows`` (``None``: every stream); ``one``: the single stream
        ``rows`` holds (its rows are then taken as slices, not gathers)."""
        index = slice(None) if rows is None else rows if one is None else slice(one, one + 1)

        def take(a: np.ndarray) -> np.ndarray:
            return a[index]

        slot = take(self.slot) + 1
        stamp = take(self.held_stamp)
        future = stamp > slot
        if future.any():
            ids = self._all[future] if rows is None else rows[future]
            self._warn_future(ids, (stamp - slot)[future])
            stamp = np.where(future, slot, stamp)
            self.held_stamp[ids] = slot[future]
        is_init = ~take(self.stepped)
        y_tilde = take(self.held).copy()
        lag = slot - stamp
        if self.known_control:
            y_tilde = np.concatenate([y_tilde[:, : self.target_dim], take(self.held_control)], 1)
            age = np.stack([lag, np.zeros_like(lag)], -1).astype(np.float64)
        else:
            age = np.repeat(lag[:, None].astype(np.float64), 2, axis=1)
        received = take(self.pending) & ~is_init
        estimate = self.core.step(rows, y_tilde, age, received, is_init, bool(is_init.any()))
        self.slot[index] = slot
        self.stepped[index] = True
        self.pending[index] = False
        self.last_estimate[index] = estimate
        self.last_age[index] = lag

    # --- save and restore --------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every stream's state as plain tensors (``torch.save`` it; it loads with
        ``torch.load(weights_only=True)``): held measurement, stamps, clock, counters and
        the estimator's recurrent state (``core.<name>``); for a KF or a UKF also each
        stream's module-side history (``core.history.<stream>.<name>``,
        :mod:`laa_rl.online.history`)."""
        out = {name: torch.from_numpy(getattr(self, name).copy()) for name in self.STATE_NAMES}
        out.update({f"core.{k}": v.clone() for k, v in self.core.state.items()})
        if isinstance(self.core, ModuleCore):
            out.update({f"core.history.{k}": v for k, v in self.core.history_state().items()})
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict` (checked first: every entry, with its shape and
        dtype, or ``ValueError`` and nothing changed)."""
        rings = set()
        if isinstance(self.core, ModuleCore):  # a ring's capacity is the stream's own
            rings = {f"core.history.{k}" for k in self.core.ring_entries()}
        check_state(self.state_dict(), state, rings)
        for name in self.STATE_NAMES:
            getattr(self, name)[...] = state[name].numpy()
        for key, value in self.core.state.items():
            value.copy_(state[f"core.{key}"])
        if isinstance(self.core, ModuleCore):
            prefix = "core.history."
            self.core.load_history_state(
                {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            )
