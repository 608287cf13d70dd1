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

Where each part lives: the checks of every argument, :mod:`laa_rl.online.inputs`; the
per-stream state, its stepping and its saving, :mod:`laa_rl.online.stepping`
(:class:`OnlineEstimator` is a :class:`~laa_rl.online.stepping.StreamStepper` with this API);
the per-slot step of each kind of estimator, :mod:`laa_rl.online.cores`; a model from a
checkpoint or a reference name, :mod:`laa_rl.online.models`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from laa_rl.online.cores import make_core
from laa_rl.online.error_table import ErrorByAge
from laa_rl.online.export import load_exported_step
from laa_rl.online.inputs import (
    InputChecks,
    check_clock,
    check_forward,
    check_packet_fields,
    component_names,
    few,
    finite_times,
    time_one,
)
from laa_rl.online.models import checkpoint_of_name, online_from_checkpoint
from laa_rl.online.stepping import COUNTERS, StreamStepper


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


class OnlineEstimator(StreamStepper):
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

    :meth:`~laa_rl.online.stepping.StreamStepper.state_dict` and
    :meth:`~laa_rl.online.stepping.StreamStepper.load_state_dict` save and restore every
    stream; ``counts`` [num_streams, 4] holds the packet counters (:meth:`stats`).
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
        check_clock(dt, num_streams, origin)
        self.estimator = estimator
        self.error_table = error_table
        self.description = description
        target_dim = int(estimator.target_dim)
        dim = measurement_dim if measurement_dim is not None else estimator.measurement_dim
        if dim is None:
            raise ValueError(f"{description} does not know its measurement_dim: pass it")
        self.components = component_names(components, target_dim)
        if error_table is not None and error_table.rmse.shape[1] != target_dim:
            raise ValueError(
                f"error table has {error_table.rmse.shape[1]} components; {description} "
                f"estimates {target_dim}"
            )
        core = make_core(
            estimator, num_streams=num_streams, target_dim=target_dim, description=description
        )
        super().__init__(
            core,
            dt=float(dt),
            num_streams=num_streams,
            measurement_dim=int(dim),
            target_dim=target_dim,
            known_control=bool(known_control),
            origin=None if origin is None else float(origin),
        )
        self.checks = InputChecks(
            num_streams=num_streams,
            measurement_dim=self.measurement_dim,
            target_dim=target_dim,
            known_control=self.known_control,
            description=description,
        )
        if error_table is not None:  # looked up in numpy (ErrorByAge.at's rule)
            self._error_hi = error_table.age_hi.numpy().astype(np.int64)
            self._error_rmse = error_table.rmse.double().numpy()

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs: Any) -> OnlineEstimator:
        """The model of a checkpoint (a file or a run directory), configured from the
        checkpoint's own config (system, ``dt``, age, known control); keyword arguments go
        to :func:`laa_rl.online.models.estimator_from_checkpoint` (``estimator="laa"`` or a
        baseline's name, ``age_key``) and to the constructor (``num_streams``, ``origin``)."""
        return online_from_checkpoint(cls, path, **kwargs)

    @classmethod
    def from_name(cls, name: str, *, models: str | Path | None = None, **kwargs: Any):
        """The model named ``name`` in ``outputs/reference/models.json`` (or ``models``),
        as :meth:`from_checkpoint`."""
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
            self._receive_one(self.checks.stream_id(stream), measurement, sent_at, received_at)
            return
        streams, single = self.checks.streams(stream)
        payload = self.checks.payload(measurement, streams.size, single)
        sent_s = finite_times("sent_at", sent_at, streams.size)
        if received_at is not None:
            recv_s = finite_times("received_at", received_at, streams.size)
            check_forward("received_at", recv_s, self.latest_s[streams], streams)
            stepped = self.stepped[streams]
            if stepped.any():  # the slots before the reception, without the packet
                rows = streams[stepped]
                self._advance(rows, self.slot_of(recv_s[stepped], rows) - 1)
            self.latest_s[streams] = recv_s
        self._stage(streams, payload, sent_s)

    def _receive_one(self, s: int, measurement: Any, sent_at: Any, received_at: Any) -> None:
        """:meth:`receive` of one packet of stream ``s`` (every check before any change)."""
        payload = self.checks.payload(measurement, 1, True)[0]
        sent_s = time_one("sent_at", sent_at)
        if received_at is not None:
            recv_s = time_one("received_at", received_at)
            if recv_s < self.latest_s[s]:
                one = self._all[s : s + 1]
                check_forward("received_at", np.array([recv_s]), self.latest_s[one], one)
            if self.stepped[s]:  # the slots before the reception, without the packet
                self._advance_one(s, self._slot_one(recv_s, s) - 1)
            self.latest_s[s] = recv_s
        self._stage_one(s, payload, sent_s)

    def receive_packet(self, packet: Mapping[str, Any]) -> None:
        """:meth:`receive` from a mapping with ``measurement`` and ``sent_at`` (and
        optionally ``stream``, ``received_at``); ``ValueError`` naming a missing or unknown
        field."""
        check_packet_fields(packet)
        self.receive(
            packet["measurement"],
            packet["sent_at"],
            packet.get("stream"),
            received_at=packet.get("received_at"),
        )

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
            return self._estimate_one(self.checks.stream_id(stream), now, control)
        if stream is None:
            stream = self._all
        streams, single = self.checks.streams(stream)
        times = finite_times("now", now, streams.size)
        control_u = self.checks.control(control, streams.size)
        started = self.started[streams]
        if not started.all():
            raise ValueError(
                f"stream(s) {few(streams[~started])} have received no packet yet: an "
                "estimate starts from a stream's first measurement"
            )
        check_forward("now", times, self.latest_s[streams], streams)
        self.latest_s[streams] = times
        if control_u is not None:
            self.held_control[streams] = control_u
        self._advance(streams, self.slot_of(times, streams))
        return self._result(streams, single, float(times[0]))

    def _estimate_one(self, s: int, now: Any, control: Any) -> OnlineEstimate:
        """:meth:`estimate` of one stream ``s`` (every check before any change)."""
        now_s = time_one("now", now)
        control_u = self.checks.control(control, 1)
        if not self.started[s]:
            raise ValueError(
                f"stream(s) {[s]} have received no packet yet: an estimate starts from a "
                "stream's first measurement"
            )
        if now_s < self.latest_s[s]:
            one = self._all[s : s + 1]
            check_forward("now", np.array([now_s]), self.latest_s[one], one)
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

    def _result(self, streams: np.ndarray, single: bool, now_s: float) -> OnlineEstimate:
        """The last estimates of ``streams`` at ``now_s`` (``single``: one stream's, unbatched)."""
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

    # --- counters ---------------------------------------------------------------------
    def stats(self, stream: int = 0) -> dict[str, int]:
        """The packet counters of ``stream``: ``accepted``, ``stale``, ``duplicate``,
        ``future`` (stamps clamped for clock skew)."""
        streams, _ = self.checks.streams(stream)
        return dict(zip(COUNTERS, self.counts[int(streams[0])].tolist(), strict=True))
