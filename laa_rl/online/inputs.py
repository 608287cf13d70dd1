"""What a caller hands :class:`~laa_rl.online.OnlineEstimator`, checked before anything
changes: the settings, times, stream ids, payloads, controls, packet fields and saved
states.

Each check returns the value in the form the estimator keeps (numpy, float64 / int64) or
raises a ``ValueError`` naming the value and what is allowed, so a bad packet or call leaves
the estimator as if it never came (``docs/online.md``, "Packets"). The single-stream forms
(:func:`time_one`, :meth:`InputChecks.stream_id`) skip numpy for the common case of one
packet a call.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

__all__ = [
    "OPTIONAL_PACKET_FIELDS",
    "PACKET_FIELDS",
    "InputChecks",
    "as_array",
    "check_clock",
    "check_forward",
    "check_packet_fields",
    "check_state",
    "component_names",
    "few",
    "finite_times",
    "time_one",
]

#: the fields of a packet (:meth:`~laa_rl.online.OnlineEstimator.receive_packet`):
#: required, optional
PACKET_FIELDS = ("measurement", "sent_at")
OPTIONAL_PACKET_FIELDS = ("stream", "received_at")


def as_array(name: str, value: Any, what: str) -> np.ndarray:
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


def few(values: np.ndarray, limit: int = 8) -> str:
    """``values`` as a list for a message, the first ``limit`` of a long one."""
    if values.size <= limit:
        return str(values.tolist())
    return f"{str(values[:limit].tolist())[:-1]}, ... ({values.size} in all)]"


def time_one(name: str, value: Any) -> float:
    """One time in seconds as a float; ``ValueError`` unless a finite real."""
    if type(value) is float or type(value) is int:
        if not math.isfinite(value):
            raise ValueError(f"{name}={[value]} must be finite (seconds)")
        return float(value)
    return float(finite_times(name, value, 1)[0])


def finite_times(name: str, value: Any, count: int) -> np.ndarray:
    """``value`` as float64 [count] seconds; ``ValueError`` unless finite reals."""
    if value is None:
        raise ValueError(f"{name} is missing (a time in seconds on the estimator's clock)")
    if type(value) is float or type(value) is int:  # the common case, quickly
        if not math.isfinite(value):
            raise ValueError(f"{name}={[value]} must be finite (seconds)")
        return np.full(count, float(value))
    t = as_array(name, value, "a time in seconds")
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


def check_clock(dt: Any, num_streams: Any, origin: Any) -> None:
    """``ValueError`` unless ``dt`` is finite seconds > 0, ``num_streams`` an integer >= 1
    and ``origin`` finite seconds or ``None``."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r} must be a finite number of seconds > 0")
    if isinstance(num_streams, bool) or not isinstance(num_streams, int) or num_streams < 1:
        raise ValueError(f"num_streams={num_streams!r} must be an integer >= 1")
    if origin is not None and not math.isfinite(float(origin)):
        raise ValueError(f"origin={origin!r} must be finite seconds (or None)")


def component_names(components: Sequence[str] | None, target_dim: int) -> list[str]:
    """The names of the ``target_dim`` estimated components (default ``y0, y1, ...``);
    ``ValueError`` for another count."""
    names = [f"y{i}" for i in range(target_dim)] if components is None else components
    if len(names) != target_dim:
        raise ValueError(f"components={list(names)} must name {target_dim} components")
    return [str(c) for c in names]


def check_forward(name: str, times: np.ndarray, latest: np.ndarray, streams: np.ndarray) -> None:
    """``ValueError`` where ``times`` [K] lie before the ``latest`` [K] times ``streams``
    [K] have seen: time cannot go backwards."""
    back = times < latest
    if back.any():
        raise ValueError(
            f"{name}={few(times[back])} s is before the latest time stream(s) "
            f"{few(streams[back])} have seen ({few(latest[back])} s): time "
            "cannot go backwards"
        )


def check_packet_fields(packet: Any) -> None:
    """``ValueError`` unless ``packet`` is a mapping with the :data:`PACKET_FIELDS` (not
    ``None``) and no field besides them and the :data:`OPTIONAL_PACKET_FIELDS`."""
    if not isinstance(packet, Mapping):
        raise ValueError(f"a packet is a mapping of fields, got {type(packet).__name__}")
    missing = [f for f in PACKET_FIELDS if packet.get(f) is None]
    unknown = sorted(set(packet) - set(PACKET_FIELDS) - set(OPTIONAL_PACKET_FIELDS))
    if missing or unknown:
        raise ValueError(
            f"packet fields: missing {missing}, unknown {unknown}; a packet has "
            f"{list(PACKET_FIELDS)} and optionally {list(OPTIONAL_PACKET_FIELDS)}"
        )


def check_state(own: Mapping[str, torch.Tensor], state: Mapping[str, Any], rings: set[str]) -> None:
    """``ValueError`` unless ``state`` has exactly the entries of ``own`` with their shapes
    and dtypes; an entry of ``rings`` (a ring buffer: its capacity is the saved stream's
    own) may differ in its leading dim."""
    missing = sorted(set(own) - set(state))
    unknown = sorted(set(state) - set(own))
    if missing or unknown:
        raise ValueError(f"state: missing entries {missing}, unknown entries {unknown}")
    for name, value in own.items():
        given = state[name]
        ring_ok = (
            name in rings and isinstance(given, torch.Tensor) and given.shape[1:] == value.shape[1:]
        )
        if not ring_ok and (not isinstance(given, torch.Tensor) or given.shape != value.shape):
            shape = list(given.shape) if isinstance(given, torch.Tensor) else type(given)
            raise ValueError(f"state[{name!r}] is {shape}; this estimator has {list(value.shape)}")
        if given.dtype != value.dtype:
            raise ValueError(f"state[{name!r}] has dtype {given.dtype}; expected {value.dtype}")


class InputChecks:
    """The checks that compare a call with the estimator's sizes.

    Args:
        num_streams: stream ids ``0 .. num_streams - 1``.
        measurement_dim: entries of a payload; ``target_dim``: of the state part (the rest
            is the control).
        known_control: the model takes the applied control (``control=``).
        description: how the model is named in the errors.
    """

    def __init__(
        self,
        *,
        num_streams: int,
        measurement_dim: int,
        target_dim: int,
        known_control: bool,
        description: str,
    ) -> None:
        self.num_streams, self.measurement_dim = num_streams, measurement_dim
        self.control_dim = measurement_dim - target_dim
        self.known_control, self.description = known_control, description
        self._all = np.arange(num_streams)

    def stream_id(self, stream: int | None) -> int:
        """One stream's id (``None``: stream 0); ``ValueError`` out of range."""
        s = 0 if stream is None else stream
        if not 0 <= s < self.num_streams:
            raise ValueError(self._range_message([s]))
        return s

    def streams(self, stream: Any) -> tuple[np.ndarray, bool]:
        """``(ids int64 [K], single)``; ``ValueError`` for ids out of range or repeated."""
        if stream is None:
            stream = 0
        if type(stream) is int:  # one stream, quickly
            if not 0 <= stream < self.num_streams:
                raise ValueError(self._range_message([stream]))
            return self._all[stream : stream + 1], True
        ids = as_array("stream", stream, "a stream id")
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

    def payload(self, measurement: Any, count: int, single: bool) -> np.ndarray:
        """The payload as float64 [count, measurement_dim]; ``ValueError`` naming the
        packet's shape or dtype and the model's when they do not fit."""
        if measurement is None:
            raise ValueError("measurement is missing (the packet's payload)")
        y = as_array("measurement", measurement, "a payload")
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
        return _finite_rows("measurement", y, count, self.measurement_dim)

    def control(self, control: Any, count: int) -> np.ndarray | None:
        """The applied control as float64 [count, control_dim] (known control), or None."""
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
                f"control, {self.control_dim} entries per stream)"
            )
        u = as_array("control", control, "a control")
        if u.dtype.kind != "f":
            raise ValueError(f"control has dtype {u.dtype}; it is floating point")
        if u.size != count * self.control_dim:
            raise ValueError(
                f"control has shape {list(u.shape)}; {self.description} takes "
                f"{self.control_dim} entries per stream ({count} stream(s))"
            )
        return _finite_rows("control", u, count, self.control_dim)


def _finite_rows(name: str, values: np.ndarray, count: int, dim: int) -> np.ndarray:
    """``values`` as float64 ``[count, dim]``; NaN or inf entries refused, naming ``name``."""
    rows = values.astype(np.float64).reshape(count, dim)
    if not np.isfinite(rows).all():
        raise ValueError(f"{name} {rows.tolist()} has NaN or inf entries: refused")
    return rows
