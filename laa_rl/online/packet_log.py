"""Recorded packet logs (CSV) through an :class:`~laa_rl.online.OnlineEstimator`, what
``scripts/estimate.py`` runs (``docs/online.md`` has the format).

Input: a CSV with a header, one row per received packet:

* ``received_at``, ``sent_at``: seconds on the estimator's clock;
* the measurement columns, in the model's order (``measurement_dim`` of them): every
  column that is not one of the others;
* optional ``stream`` (an integer id, default 0) and ``truth_<component>`` (the true state
  at ``received_at``, for plots and scores only; never read by the estimator).

Rows are processed in order of ``received_at`` (stable: ties keep the file's order).
Output: one row per requested time: after every packet (at its ``received_at``), or on a
``period`` grid from the first reception past the last, with ``time``, ``stream``, ``slot``,
``age_s``, ``estimate_<component>`` and ``error_<component>`` (the expected RMSE at that
age, the error bar).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

RESERVED = ("received_at", "sent_at", "stream")
TRUTH_PREFIX = "truth_"


@dataclass
class PacketLog:
    """A packet log sorted by reception: ``received_at``, ``sent_at`` float64 [P] (s),
    ``stream`` int64 [P], ``measurement`` float64 [P, M], ``truth`` float64 [P, D] or None,
    the measurement column names and the truth's component names."""

    received_at: torch.Tensor
    sent_at: torch.Tensor
    stream: torch.Tensor
    measurement: torch.Tensor
    truth: torch.Tensor | None
    measurement_columns: list[str]
    truth_components: list[str]

    def __len__(self) -> int:
        return int(self.received_at.numel())


def read_packet_log(path: str | Path) -> PacketLog:
    """Read a packet log; ``ValueError`` naming the row and column of a missing or
    non-numeric field, or a missing ``received_at`` / ``sent_at`` column."""
    path = Path(path)
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = list(reader.fieldnames or [])
        missing = [c for c in ("received_at", "sent_at") if c not in columns]
        if missing:
            raise ValueError(f"{path}: no column(s) {missing}; it has {columns}")
        measured = [c for c in columns if c not in RESERVED and not c.startswith(TRUTH_PREFIX)]
        truth_cols = [c for c in columns if c.startswith(TRUTH_PREFIX)]
        rows = [_numbers(path, i + 2, row, columns) for i, row in enumerate(reader)]
    if not rows:
        raise ValueError(f"{path} holds no packet")
    table = torch.tensor(rows, dtype=torch.float64)
    at = {c: i for i, c in enumerate(columns)}
    order = torch.argsort(table[:, at["received_at"]], stable=True)
    table = table[order]
    stream = table[:, at["stream"]] if "stream" in at else torch.zeros(len(rows))
    if bool((stream != stream.round()).any()) or bool((stream < 0).any()):
        raise ValueError(f"{path}: stream ids must be integers >= 0")
    return PacketLog(
        received_at=table[:, at["received_at"]],
        sent_at=table[:, at["sent_at"]],
        stream=stream.to(torch.int64),
        measurement=table[:, [at[c] for c in measured]],
        truth=table[:, [at[c] for c in truth_cols]] if truth_cols else None,
        measurement_columns=measured,
        truth_components=[c.removeprefix(TRUTH_PREFIX) for c in truth_cols],
    )


def _numbers(path: Path, line: int, row: dict, columns: list[str]) -> list[float]:
    out = []
    for column in columns:
        text = row.get(column)
        try:
            out.append(float(text))
        except (TypeError, ValueError):
            raise ValueError(f"{path}, line {line}: {column}={text!r} is not a number") from None
    return out


def request_times(log: PacketLog, period: float | None) -> torch.Tensor:
    """The times to estimate at: every packet's ``received_at``, or a ``period`` grid (s)
    from the first reception to the first grid time at or after the last."""
    if period is None:
        return log.received_at
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period={period} must be a finite number of seconds > 0")
    first, last = float(log.received_at[0]), float(log.received_at[-1])
    count = int(math.ceil((last - first) / period - 1e-9)) + 1
    return first + period * torch.arange(count, dtype=torch.float64)


def estimate_log(
    online, log: PacketLog, *, period: float | None = None, progress: Iterable | None = None
) -> list[dict]:
    """Run ``log`` through ``online`` and return the output rows (see the module doc).

    With ``period=None`` each packet is received, then its stream estimated at its
    ``received_at``; on a grid, every packet received up to a grid time is taken before the
    estimates of every started stream at that time. ``progress`` wraps the loop (a tqdm)."""
    if log.measurement.shape[1] != online.measurement_dim:
        raise ValueError(
            f"the log has {log.measurement.shape[1]} measurement columns "
            f"{log.measurement_columns}; {online.description} takes "
            f"measurement_dim={online.measurement_dim}"
        )
    components = online.components
    rows: list[dict] = []
    times = request_times(log, period)
    steps = range(len(log) if period is None else times.numel())
    next_packet = 0
    for index in progress(steps) if progress is not None else steps:
        now = float(times[index])
        if period is None:
            _receive(online, log, index)
            streams = [int(log.stream[index])]
        else:
            while next_packet < len(log) and float(log.received_at[next_packet]) <= now:
                _receive(online, log, next_packet)
                next_packet += 1
            streams = np.flatnonzero(online.started).tolist()
        for stream in streams:
            rows.append(_row(online.estimate(now, stream), stream, now, components))
    return rows


def _receive(online, log: PacketLog, i: int) -> None:
    online.receive(
        log.measurement[i],
        float(log.sent_at[i]),
        int(log.stream[i]),
        received_at=float(log.received_at[i]),
    )


def _row(out, stream: int, now: float, components: list[str]) -> dict:
    row = {"time": now, "stream": stream, "slot": int(out.slot), "age_s": float(out.age_s)}
    for name, value in zip(components, out.estimate.tolist(), strict=True):
        row[f"estimate_{name}"] = value
    for name, value in zip(components, out.error.tolist(), strict=True):
        row[f"error_{name}"] = value
    return row


def write_rows(path: str | Path, rows: list[dict]) -> None:
    """Write the output rows as CSV (``error_*`` is empty where there is no error table)."""
    if not rows:
        raise ValueError("no estimate to write")
    with Path(path).open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v != v else v for k, v in row.items()})  # NaN -> empty
