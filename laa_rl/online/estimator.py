"""``OnlineEstimator``: a trained estimator on live, timestamped packets (``docs/online.md``).

The simulator hands an estimator, in every slot ``t``, the freshest measurement received so
far ``y~(t)``, its age ``Delta(t) = t - stamp`` (slots) and whether it was refreshed in the
slot; this class builds those same inputs from packets that carry a send time in seconds,
and steps the estimator slot by slot up to the time an estimate is asked for.

Time
----
Seconds map to slots of the model's ``dt``: a time ``tau`` is slot
``round((tau - origin) / dt)`` (the nearest slot; half-way rounds up). ``origin`` is the
stream's first packet's ``sent_at`` (its slot 0, where the estimator starts, as the
simulator's reset starts from ``y(0)`` at age 0), or the ``origin`` given to the
constructor (the same grid for every stream; a stream then starts at its first packet's
slot). A packet's stamp is the slot of its ``sent_at``; ``estimate(now)`` steps the stream
to the slot of ``now`` and returns the estimate of that slot.

Packets
-------
* A packet is used from the first slot stepped after it is received: with ``received_at``
  given, the stream is first stepped to the slot before ``received_at``'s, so the packet
  counts in the slot of its reception (the simulator's delivery slot); without it, in the
  slot of the next ``estimate``.
* Fresher means a later ``sent_at`` than the freshest packet received (in seconds); a packet
  that is not fresher updates nothing and is counted: ``duplicate`` when its ``sent_at`` and
  payload equal the freshest packet's, else ``stale``.
* Clock skew: a stamp later than the slot at which the packet is used (``sent_at`` in the
  future of the estimator's clock) is clamped to that slot (age 0), with a
  :class:`ClockSkewWarning`, and counted (``future``).
* Time going backwards (``now`` or ``received_at`` before the latest time the stream has
  seen) is refused (``ValueError``).
* A bad packet (NaN or inf payload or time, a payload of the wrong size or of a
  non-floating dtype, a missing field, an unknown stream) is refused with a ``ValueError``
  before anything changes: the estimator goes on as if it never came.

Known control (a model trained with ``age.known_control=true``): the control part of
``y~`` is the control the plant applies, given to :meth:`OnlineEstimator.estimate`
(``control=``) and held over every slot stepped until the next ``estimate`` gives another
(zero-order hold), at control age 0; the control part of a packet's payload is then not
used.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laa_rl.online.cores import CellCore, ModuleCore
from laa_rl.online.error_table import ErrorByAge
from laa_rl.online.export import load_exported_step
from laa_rl.online.fused import FusedLAACell, fusable

COUNTERS = ("accepted", "stale", "duplicate", "future")
#: the fields of a packet (:meth:`OnlineEstimator.receive_packet`): required, optional
PACKET_FIELDS = ("measurement", "sent_at")
OPTIONAL_PACKET_FIELDS = ("stream", "received_at")


class ClockSkewWarning(UserWarning):
    """A packet's ``sent_at`` lies in the future of the slot it is used at (clamped)."""


@dataclass
class OnlineEstimate:
    """The estimates of some streams at one time.

    Attributes:
        estimate: float64 [K, target_dim] (``[target_dim]`` for one stream asked as an int),
            the estimate of the state at ``slot``, in the components' units.
        age_s: float64 [K], the age of the measurement it is based on, in seconds
            (``age_slots * dt``).
        age_slots: int64 [K], the same in slots (the state group's).
        error: float64 [K, target_dim], the expected RMSE of the estimator at this age per
            component (empirical, measured in simulation: ``docs/online.md``); NaN where the
            estimator has no error table.
        slot: int64 [K], the slot estimated (of the stream's grid).
        time_s: float, the ``now`` asked for.
    """

    estimate: torch.Tensor
    age_s: torch.Tensor
    age_slots: torch.Tensor
    error: torch.Tensor
    slot: torch.Tensor
    time_s: float


def _array(name: str, value: Any, what: str) -> np.ndarray:
    """``value`` (a number, a list, a numpy array or a tensor) as a numpy array;
    ``ValueError`` naming ``name`` when it is not numbers."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    try:
        out = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}={value!r} is not {what} ({err})") from None
    if out.dtype.kind not in "biuf":
        raise ValueError(f"{name}={value!r} is not {what} (dtype {out.dtype})")
    return out


def _few(values: np.ndarray, limit: int = 8) -> str:
    """``values`` as a list for a message, the first ``limit`` of a long one."""
    if values.size <= limit:
        return str(values.tolist())
    return f"{str(values[:limit].tolist())[:-1]}, ... ({values.size} in all)]"


def _time_one(name: str, value: Any) -> float:
    """One time in seconds as a float; ``ValueError`` unless a finite real."""
    if type(value) is float or type(value) is int:
        if not math.isfinite(value):
            raise ValueError(f"{name}={[value]} must be finite (seconds)")
        return float(value)
    return float(_finite_time(name, value, 1)[0])


def _finite_time(name: str, value: Any, count: int) -> np.ndarray:
    """``value`` as float64 [count] seconds; ``ValueError`` unless finite reals."""
    if value is None:
        raise ValueError(f"{name} is missing (a time in seconds on the estimator's clock)")
    if type(value) is float or type(value) is int:  # the common case, quickly
        if not math.isfinite(value):
            raise ValueError(f"{name}={[value]} must be finite (seconds)")
        return np.full(count, float(value))
    t = _array(name, value, "a time in seconds")
    if t.dtype.kind not in "iuf":
        raise ValueError(f"{name} has dtype {t.dtype}; a time in seconds is a real number")
    t = t.astype(np.float64).reshape(-1)
    if t.size == 1 and count > 1:
        t = np.repeat(t, count)
    if t.size != count:
        raise ValueError(f"{name} has {t.size} entries for {count} packets")
    if not np.isfinite(t).all():
        raise ValueError(f"{name}={t.tolist()} must be finite (seconds)")
    return t


class OnlineEstimator:
    """A trained estimator on timestamped packets, for one stream or a batch of streams.

    Args:
        estimator: an :class:`~laa_rl.estimators.laa.LAA`, an exported LAA step
            (:func:`laa_rl.online.export.load_exported_step`), or any laa-rl estimator module
            (KF, UKF, hold, dead reckoning).
        dt: slot length of the model, seconds (its system's ``dt``).
        num_streams: independent streams, ids ``0 .. num_streams - 1``.
        measurement_dim: size of a packet's payload (default: the estimator's).
        known_control: the model knows the applied control (``control=`` in
            :meth:`estimate`); default: False.
        origin: time of slot 0 for every stream, seconds; ``None``: each stream's first
            ``sent_at``.
        error_table: the estimator's :class:`~laa_rl.online.error_table.ErrorByAge`
            (``None``: the error bar is NaN).
        description: how the model is named in errors (e.g. its checkpoint).
        components: the names of the estimated components (default ``y0, y1, ...``).
    """

    def __init__(
        self,
        estimator: Any,
        *,
        dt: float,
        num_streams: int = 1,
        measurement_dim: int | None = None,
        known_control: bool = False,
        origin: float | None = None,
        error_table: ErrorByAge | None = None,
        description: str = "this estimator",
        components: Sequence[str] | None = None,
    ) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt={dt!r} must be a finite number of seconds > 0")
        if isinstance(num_streams, bool) or not isinstance(num_streams, int) or num_streams < 1:
            raise ValueError(f"num_streams={num_streams!r} must be an integer >= 1")
        if origin is not None and not math.isfinite(float(origin)):
            raise ValueError(f"origin={origin!r} must be finite seconds (or None)")
        self.estimator = estimator
        self.dt = float(dt)
        self.num_streams = num_streams
        self.known_control = bool(known_control)
        self.origin = None if origin is None else float(origin)
        self.error_table = error_table
        self.description = description
        self.target_dim = int(estimator.target_dim)
        dim = measurement_dim if measurement_dim is not None else estimator.measurement_dim
        if dim is None:
            raise ValueError(f"{description} does not know its measurement_dim: pass it")
        self.measurement_dim = int(dim)
        names = [f"y{i}" for i in range(self.target_dim)] if components is None else components
        if len(names) != self.target_dim:
            raise ValueError(f"components={list(names)} must name {self.target_dim} components")
        self.components = [str(c) for c in names]
        if error_table is not None and error_table.rmse.shape[1] != self.target_dim:
            raise ValueError(
                f"error table has {error_table.rmse.shape[1]} components; {description} "
                f"estimates {self.target_dim}"
            )
        self.core = self._make_core(estimator)
        self._init_state()
        if error_table is not None:  # looked up in numpy (ErrorByAge.at's rule)
            self._error_hi = error_table.age_hi.numpy().astype(np.int64)
            self._error_rmse = error_table.rmse.double().numpy()

    # --- construction ------------------------------------------------------------------
    def _make_core(self, estimator: Any) -> FusedLAACell | CellCore | ModuleCore:
        cell = getattr(estimator, "cell_step", None)  # an exported step
        if cell is None and hasattr(estimator, "step") and hasattr(estimator, "hidden_size"):
            if fusable(estimator) is None:  # the LAA, fused (checked against its step)
                try:
                    fused = FusedLAACell(estimator, num_streams=self.num_streams)
                    fused.check()
                    return fused
                except (AttributeError, ValueError) as err:  # an LAA it does not know
                    warnings.warn(
                        f"{self.description}: the fused LAA cell is not used ({err}); the online "
                        "estimator runs LAA.step (same estimates, slower)",
                        stacklevel=3,
                    )
            cell = _laa_cell(estimator)  # an LAA the fused cell does not cover
        if cell is None:
            return ModuleCore(estimator, num_streams=self.num_streams)
        return CellCore(
            cell,
            num_streams=self.num_streams,
            target_dim=self.target_dim,
            hidden_size=int(estimator.hidden_size),
            carry_lstm_state=bool(estimator.carry_lstm_state),
            dtype=estimator.dtype if hasattr(estimator, "dtype") else _weights_dtype(estimator),
        )

    def _init_state(self) -> None:
        """The per-stream bookkeeping, in numpy (cheap per element; saved as tensors)."""
        s, m = self.num_streams, self.measurement_dim
        self.started = np.zeros(s, dtype=bool)  # a packet has come
        self.origin_s = np.zeros(s)  # seconds of slot 0 of the stream's grid
        self.stepped = np.zeros(s, dtype=bool)  # stepped once: past its start
        self.slot = np.zeros(s, dtype=np.int64)  # the last slot stepped
        self.latest_s = np.full(s, -math.inf)  # the latest time seen
        self.held = np.zeros((s, m))  # y~
        self.held_stamp = np.zeros(s, dtype=np.int64)  # its stamp (slot)
        self.held_sent_s = np.full(s, -math.inf)  # its sent_at
        self.pending = np.zeros(s, dtype=bool)  # a fresher y~ not yet stepped
        self.held_control = np.zeros((s, m - self.target_dim))  # known control, held
        self.last_estimate = np.full((s, self.target_dim), math.nan)
        self.last_age = np.zeros(s, dtype=np.int64)
        self.counts = np.zeros((s, len(COUNTERS)), dtype=np.int64)
        self._all = np.arange(s)

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs: Any) -> OnlineEstimator:
        """The model of a checkpoint (a file or a run directory), configured from the
        checkpoint's own config (system, ``dt``, age, known control); keyword arguments go
        to :func:`laa_rl.online.models.estimator_from_checkpoint` (``estimator="laa"`` or a
        baseline's name, ``age_key``) and to the constructor (``num_streams``, ``origin``)."""
        # imported here: models pulls in TorchRL, which an exported step does without
        from laa_rl.online.models import online_from_checkpoint

        return online_from_checkpoint(cls, path, **kwargs)

    @classmethod
    def from_name(cls, name: str, *, models: str | Path | None = None, **kwargs: Any):
        """The model named ``name`` in ``outputs/reference/models.json`` (or ``models``),
        as :meth:`from_checkpoint`."""
        from laa_rl.online.models import checkpoint_of_name  # (TorchRL: as above)

        return cls.from_checkpoint(checkpoint_of_name(name, models), **kwargs)

    @classmethod
    def from_export(cls, path: str | Path, **kwargs: Any) -> OnlineEstimator:
        """The LAA step exported to ``path`` (:func:`laa_rl.online.export.export_laa_step`),
        with the ``dt``, known control and error table stored in it; keyword arguments go to
        the constructor."""
        step = load_exported_step(path)
        meta = step.meta
        if "dt" not in meta:
            raise ValueError(f"{path} does not store the model's dt: export it with dt=")
        table = meta.get("error_by_age")
        options = {
            "dt": float(meta["dt"]),
            "known_control": bool(meta.get("known_control", False)),
            "error_table": None
            if table is None
            else ErrorByAge.from_dict(table, meta["components"]),
            "description": f"the LAA exported to {path}",
            "components": meta.get("components"),
            **kwargs,
        }
        return cls(step, **options)

    # --- the clock ---------------------------------------------------------------------
    def slot_of(self, time_s: np.ndarray, streams: np.ndarray) -> np.ndarray:
        """The slots (int64) of times ``time_s`` [K] (s) on the grids of ``streams`` [K]."""
        return np.floor((time_s - self.origin_s[streams]) / self.dt + 0.5).astype(np.int64)

    def _slot_one(self, time_s: float, stream: int) -> int:
        """:meth:`slot_of` of one time and stream, in Python floats (the same IEEE ops)."""
        return math.floor((time_s - self.origin_s[stream]) / self.dt + 0.5)

    # --- packets -----------------------------------------------------------------------
    def receive(
        self,
        measurement: Any,
        sent_at: Any,
        stream: int | Sequence[int] | torch.Tensor | None = None,
        *,
        received_at: Any = None,
    ) -> None:
        """Take one packet, or a batch (one per stream): its payload ``[measurement_dim]``
        (``[K, measurement_dim]`` for ``K`` streams) and its send time in seconds.

        ``stream``: an id, or ``K`` distinct ids (default: stream 0). ``received_at``: the
        time of reception (seconds; default: the packet counts from the next
        :meth:`estimate`). A bad packet raises ``ValueError`` and changes nothing.
        """
        if stream is None or type(stream) is int:  # one stream: scalar bookkeeping
            self._receive_one(self._stream_id(stream), measurement, sent_at, received_at)
            return
        streams, single = self._streams(stream)
        payload = self._payload(measurement, streams.size, single)
        sent_s = _finite_time("sent_at", sent_at, streams.size)
        if received_at is not None:
            recv_s = _finite_time("received_at", received_at, streams.size)
            self._check_forward("received_at", recv_s, streams)
            stepped = self.stepped[streams]
            if stepped.any():  # the slots before the reception, without the packet
                rows = streams[stepped]
                self._advance(rows, self.slot_of(recv_s[stepped], rows) - 1)
            self.latest_s[streams] = recv_s
        self._stage(streams, payload, sent_s)

    def _receive_one(self, s: int, measurement: Any, sent_at: Any, received_at: Any) -> None:
        """:meth:`receive` of one packet of stream ``s`` (every check before any change)."""
        payload = self._payload(measurement, 1, True)[0]
        sent_s = _time_one("sent_at", sent_at)
        if received_at is not None:
            recv_s = _time_one("received_at", received_at)
            if recv_s < self.latest_s[s]:
                self._check_forward("received_at", np.array([recv_s]), self._all[s : s + 1])
            if self.stepped[s]:  # the slots before the reception, without the packet
                self._advance_one(s, self._slot_one(recv_s, s) - 1)
            self.latest_s[s] = recv_s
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

    def receive_packet(self, packet: Mapping[str, Any]) -> None:
        """:meth:`receive` from a mapping with ``measurement`` and ``sent_at`` (and
        optionally ``stream``, ``received_at``); ``ValueError`` naming a missing or unknown
        field."""
        if not isinstance(packet, Mapping):
            raise ValueError(f"a packet is a mapping of fields, got {type(packet).__name__}")
        missing = [f for f in PACKET_FIELDS if packet.get(f) is None]
        unknown = sorted(set(packet) - set(PACKET_FIELDS) - set(OPTIONAL_PACKET_FIELDS))
        if missing or unknown:
            raise ValueError(
                f"packet fields: missing {missing}, unknown {unknown}; a packet has "
                f"{list(PACKET_FIELDS)} and optionally {list(OPTIONAL_PACKET_FIELDS)}"
            )
        self.receive(
            packet["measurement"],
            packet["sent_at"],
            packet.get("stream"),
            received_at=packet.get("received_at"),
        )

    def _stage(self, streams: np.ndarray, payload: np.ndarray, sent_s: np.ndarray) -> None:
        """Make the fresher packets the held ``y~`` (used from the next slot stepped)."""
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

    # --- estimates ---------------------------------------------------------------------
    def estimate(
        self,
        now: Any,
        stream: int | Sequence[int] | torch.Tensor | None = None,
        *,
        control: Any = None,
    ) -> OnlineEstimate:
        """The estimate of the state at time ``now`` (seconds) of ``stream`` (an id, ids,
        or ``None``: every stream if there are several, else stream 0), with its age and
        error bar.

        Steps each stream slot by slot to the slot of ``now``. ``control``: the applied
        control ``[control_dim]`` (``[K, control_dim]``), required by a known-control model
        and refused by others. ``ValueError`` (nothing changed) for a stream without a
        packet yet, ``now`` before the latest time the stream has seen, or a bad control.
        """
        if type(stream) is int or (stream is None and self.num_streams == 1):
            return self._estimate_one(self._stream_id(stream), now, control)
        if stream is None:
            stream = self._all
        streams, single = self._streams(stream)
        times = _finite_time("now", now, streams.size)
        control_u = self._control(control, streams.size)
        started = self.started[streams]
        if not started.all():
            raise ValueError(
                f"stream(s) {_few(streams[~started])} have received no packet yet: an "
                "estimate starts from a stream's first measurement"
            )
        self._check_forward("now", times, streams)
        self.latest_s[streams] = times
        if control_u is not None:
            self.held_control[streams] = control_u
        self._advance(streams, self.slot_of(times, streams))
        return self._result(streams, single, float(times[0]))

    def _estimate_one(self, s: int, now: Any, control: Any) -> OnlineEstimate:
        """:meth:`estimate` of one stream ``s`` (every check before any change)."""
        now_s = _time_one("now", now)
        control_u = self._control(control, 1)
        if not self.started[s]:
            raise ValueError(
                f"stream(s) {[s]} have received no packet yet: an estimate starts from a "
                "stream's first measurement"
            )
        if now_s < self.latest_s[s]:
            self._check_forward("now", np.array([now_s]), self._all[s : s + 1])
        self.latest_s[s] = now_s
        if control_u is not None:
            self.held_control[s] = control_u[0]
        self._advance_one(s, self._slot_one(now_s, s))
        age = int(self.last_age[s])
        if self.error_table is None:
            error = np.full(self.target_dim, math.nan)
        else:
            error = self._error_rmse[self._error_bin(age)].copy()
        return OnlineEstimate(
            estimate=torch.from_numpy(self.last_estimate[s].copy()),
            age_s=torch.tensor(age * self.dt, dtype=torch.float64),
            age_slots=torch.tensor(age),
            error=torch.from_numpy(error),
            slot=torch.tensor(int(self.slot[s])),
            time_s=now_s,
        )

    def _error_bin(self, age: np.ndarray | int) -> np.ndarray | int:
        """The error-table bins of ages (slots): :meth:`ErrorByAge.at`'s rule."""
        index = np.searchsorted(self._error_hi, age, side="right")
        return np.minimum(index, self._error_hi.size - 1)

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

    def _result(self, streams: np.ndarray, single: bool, now_s: float) -> OnlineEstimate:
        age_slots = self.last_age[streams]
        estimate = self.last_estimate[streams]
        if self.error_table is None:
            error = np.full_like(estimate, math.nan)
        else:
            error = self._error_rmse[self._error_bin(age_slots)]
        slot = self.slot[streams]
        if single:
            estimate, error, age_slots, slot = estimate[0], error[0], age_slots[0], slot[0]
        return OnlineEstimate(
            estimate=torch.from_numpy(estimate),
            age_s=torch.as_tensor(age_slots * self.dt),
            age_slots=torch.as_tensor(age_slots),
            error=torch.from_numpy(error),
            slot=torch.as_tensor(slot),
            time_s=now_s,
        )

    # --- checks ------------------------------------------------------------------------
    def _stream_id(self, stream: int | None) -> int:
        """One stream's id (``None``: stream 0); ``ValueError`` out of range."""
        s = 0 if stream is None else stream
        if not 0 <= s < self.num_streams:
            raise ValueError(self._range_message([s]))
        return s

    def _streams(self, stream: Any) -> tuple[np.ndarray, bool]:
        """``(ids int64 [K], single)``; ``ValueError`` for ids out of range or repeated."""
        if stream is None:
            stream = 0
        if type(stream) is int:  # one stream, quickly
            if not 0 <= stream < self.num_streams:
                raise ValueError(self._range_message([stream]))
            return self._all[stream : stream + 1], True
        ids = _array("stream", stream, "a stream id")
        if ids.dtype.kind not in "iu":
            raise ValueError(f"stream={stream!r} must be an integer id or a sequence of them")
        ids = ids.astype(np.int64).reshape(-1)
        bad = ids[(ids < 0) | (ids >= self.num_streams)]
        if bad.size:
            raise ValueError(self._range_message(bad.tolist()))
        increasing = ids.size < 2 or bool((ids[1:] > ids[:-1]).all())  # distinct, cheaply
        if not increasing and np.unique(ids).size != ids.size:
            raise ValueError(f"stream ids {ids.tolist()} repeat: one packet per stream a call")
        return ids, False

    def _range_message(self, bad: list) -> str:
        return (
            f"stream id(s) {bad} out of range: this estimator has num_streams="
            f"{self.num_streams} (ids 0 .. {self.num_streams - 1})"
        )

    def _payload(self, measurement: Any, count: int, single: bool) -> np.ndarray:
        """The payload as float64 [count, measurement_dim]; ``ValueError`` naming the
        packet's shape or dtype and the model's when they do not fit."""
        if measurement is None:
            raise ValueError("measurement is missing (the packet's payload)")
        y = _array("measurement", measurement, "a payload")
        if y.dtype.kind != "f":
            dtype = measurement.dtype if isinstance(measurement, torch.Tensor) else y.dtype
            raise ValueError(
                f"measurement has dtype {dtype}; a payload is floating point "
                f"(float32 or float64 with measurement_dim={self.measurement_dim} entries)"
            )
        expected = (self.measurement_dim,) if single else (count, self.measurement_dim)
        if y.shape != expected and not (not single and count == 1 and y.ndim == 1):
            raise ValueError(
                f"measurement has shape {list(y.shape)}; {self.description} takes "
                f"{list(expected)} (measurement_dim={self.measurement_dim}"
                f"{'' if single else f', {count} stream(s)'})"
            )
        y = y.astype(np.float64).reshape(count, self.measurement_dim)
        if not np.isfinite(y).all():
            raise ValueError(f"measurement {y.tolist()} has NaN or inf entries: refused")
        return y

    def _control(self, control: Any, count: int) -> np.ndarray | None:
        """The applied control as float64 [count, control_dim] (known control), or None."""
        control_dim = self.measurement_dim - self.target_dim
        if not self.known_control:
            if control is not None:
                raise ValueError(
                    f"control= is for a known-control model; {self.description} reads the "
                    "control from the packets"
                )
            return None
        if control is None:
            raise ValueError(
                f"{self.description} is a known-control model: pass control= (the applied "
                f"control, {control_dim} entries per stream)"
            )
        u = _array("control", control, "a control")
        if u.dtype.kind != "f":
            raise ValueError(f"control has dtype {u.dtype}; it is floating point")
        if u.size != count * control_dim:
            raise ValueError(
                f"control has shape {list(u.shape)}; {self.description} takes "
                f"{control_dim} entries per stream ({count} stream(s))"
            )
        u = u.astype(np.float64).reshape(count, control_dim)
        if not np.isfinite(u).all():
            raise ValueError(f"control {u.tolist()} has NaN or inf entries: refused")
        return u

    def _check_forward(self, name: str, times: np.ndarray, streams: np.ndarray) -> None:
        latest = self.latest_s[streams]
        back = times < latest
        if back.any():
            raise ValueError(
                f"{name}={_few(times[back])} s is before the latest time stream(s) "
                f"{_few(streams[back])} have seen ({_few(latest[back])} s): time "
                "cannot go backwards"
            )

    # --- counters and state ------------------------------------------------------------
    def stats(self, stream: int = 0) -> dict[str, int]:
        """The packet counters of ``stream``: ``accepted``, ``stale``, ``duplicate``,
        ``future`` (stamps clamped for clock skew)."""
        streams, _ = self._streams(stream)
        return dict(zip(COUNTERS, self.counts[int(streams[0])].tolist(), strict=True))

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
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unknown = sorted(set(state) - set(own))
        if missing or unknown:
            raise ValueError(f"state: missing entries {missing}, unknown entries {unknown}")
        rings = set()
        if isinstance(self.core, ModuleCore):  # a ring's capacity is the stream's own
            rings = {f"core.history.{k}" for k in self.core.ring_entries()}
        for name, value in own.items():
            given = state[name]
            ring_ok = (
                name in rings
                and isinstance(given, torch.Tensor)
                and given.shape[1:] == value.shape[1:]
            )
            if not ring_ok and (not isinstance(given, torch.Tensor) or given.shape != value.shape):
                shape = list(given.shape) if isinstance(given, torch.Tensor) else type(given)
                raise ValueError(
                    f"state[{name!r}] is {shape}; this estimator has {list(value.shape)}"
                )
            if given.dtype != value.dtype:
                raise ValueError(f"state[{name!r}] has dtype {given.dtype}; expected {value.dtype}")
        for name in self.STATE_NAMES:
            getattr(self, name)[...] = state[name].numpy()
        for key, value in self.core.state.items():
            value.copy_(state[f"core.{key}"])
        if isinstance(self.core, ModuleCore):
            prefix = "core.history."
            self.core.load_history_state(
                {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            )


def _laa_cell(laa: torch.nn.Module):
    """The LAA's :meth:`~laa_rl.estimators.laa.LAA.step`, reading the age only if it is an
    input of the model."""
    use_age = bool(laa.use_age)

    def cell(prev, y_tilde, age, h, c):
        return laa.step(prev, y_tilde, age if use_age else None, h, c)

    return cell


def _weights_dtype(module: torch.nn.Module) -> torch.dtype:
    return next(module.parameters()).dtype
