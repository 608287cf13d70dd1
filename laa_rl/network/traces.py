"""Measured network traces, read and quantised to the system's slot ``dt`` (pure torch).

Two formats:

* **per-packet log** (CSV with a header holding ``sent_at`` and ``received_at``, seconds,
  one row per packet, sorted by ``sent_at``; an empty ``received_at`` is a lost packet).
  The row sent in slot ``floor((sent_at - t0) / dt)`` (``t0`` the first ``sent_at``) is the
  packet of that slot; it is delivered ``floor(received_at / dt) - floor(sent_at / dt)``
  slots later. A system measures once a slot, so rows sharing a sent slot are one packet:
  the one received first is kept (their number is reported as ``merged_rows``). Slots
  without a row send nothing. The trace lasts ``T`` slots, up to its last sent slot.
* **delivery-opportunity trace** (mahimahi's format: one integer timestamp in ms a line,
  non-decreasing; the trace repeats with the last timestamp as its period). A slot holds a
  delivery opportunity when a timestamp falls in it; several in one slot are one (at most
  one packet leaves a queue per slot).

Every error names the file, the row (1-based, as an editor shows it) and the value.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import torch

__all__ = ["MAX_TRACE_SLOTS", "PacketTrace", "load_opportunity_trace", "load_packet_trace"]

#: the longest trace kept in memory (slots); a longer one is refused with its size
MAX_TRACE_SLOTS = 2**26
_EPS = 1e-9  # slots: float rounding of time / dt (0.3 / 0.1 = 2.9999999999999996)


class PacketTrace(NamedTuple):
    """A per-packet log on the slot grid (each tensor ``[T]``, slot ``k`` of the trace).

    Attributes:
        sent: bool, a packet was sent in the slot.
        delay: int64, its delay in slots (``0``: delivered in its own slot); 0 where none.
        lost: bool, that packet was never received.
        merged_rows: rows merged into another of their slot (see the module docstring).
    """

    sent: torch.Tensor
    delay: torch.Tensor
    lost: torch.Tensor
    merged_rows: int


def _slot_of(seconds: float, dt: float) -> int:
    return math.floor(seconds / dt + _EPS)


def _number(path: Path, row: int, column: str, cell: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise ValueError(f"{path}: row {row}: {column}={cell!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{path}: row {row}: {column}={cell!r} is not finite")
    return value


def _check_size(path: Path, slots: int) -> None:
    if slots > MAX_TRACE_SLOTS:
        raise ValueError(
            f"{path}: the trace spans {slots} slots, more than the {MAX_TRACE_SLOTS} kept in "
            "memory; cut it or use a coarser dt"
        )


def _open(path: str | Path) -> tuple[Path, list[str]]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"trace file {str(path)!r} does not exist")
    lines = path.read_text().splitlines()
    if not any(line.strip() for line in lines):
        raise ValueError(f"trace file {str(path)!r} is empty")
    return path, lines


def load_packet_trace(path: str | Path, dt: float) -> PacketTrace:
    """The per-packet CSV log ``path`` on the grid of ``dt`` seconds (module docstring).

    Raises:
        ValueError: a missing or empty file, missing columns, a non-numeric cell, a
            ``sent_at`` smaller than the row before, ``received_at < sent_at``, or a trace
            longer than :data:`MAX_TRACE_SLOTS` (naming the file, the row and the value).
    """
    dt = _check_dt(dt)
    path, lines = _open(path)
    reader = csv.DictReader(lines)
    missing = {"sent_at", "received_at"} - set(reader.fieldnames or [])
    if missing:
        raise ValueError(
            f"{path}: the header {reader.fieldnames} lacks the column(s) {sorted(missing)}"
        )
    packets: dict[int, int | None] = {}  # sent slot -> delay (None: lost)
    first = previous = None
    merged = 0
    for row, record in enumerate(reader, start=2):
        sent = _number(path, row, "sent_at", (record["sent_at"] or "").strip())
        received_cell = (record["received_at"] or "").strip()
        if previous is not None and sent < previous:
            raise ValueError(
                f"{path}: row {row}: sent_at={sent!r} is smaller than the row before "
                f"({previous!r}); the rows must be sorted by sent_at"
            )
        previous = sent
        first = sent if first is None else first
        delay = None
        if received_cell:
            received = _number(path, row, "received_at", received_cell)
            if received < sent:
                raise ValueError(f"{path}: row {row}: received_at={received!r} < sent_at={sent!r}")
            delay = _slot_of(received, dt) - _slot_of(sent, dt)
        slot = _slot_of(sent - first, dt)
        _check_size(path, slot + 1)
        if slot in packets:
            merged += 1
            kept = packets[slot]
            if kept is None or (delay is not None and delay < kept):
                packets[slot] = delay
        else:
            packets[slot] = delay
    if first is None:
        raise ValueError(f"trace file {str(path)!r} has a header but no packet rows")
    num_slots = max(packets) + 1
    sent_mask = torch.zeros(num_slots, dtype=torch.bool)
    delays = torch.zeros(num_slots, dtype=torch.int64)
    lost = torch.zeros(num_slots, dtype=torch.bool)
    slots = torch.tensor(list(packets), dtype=torch.int64)
    sent_mask[slots] = True
    lost[slots] = torch.tensor([d is None for d in packets.values()])
    delays[slots] = torch.tensor([0 if d is None else d for d in packets.values()])
    return PacketTrace(sent_mask, delays, lost, merged)


def load_opportunity_trace(path: str | Path, dt: float) -> torch.Tensor:
    """bool ``[T]``: the slots of the mahimahi trace ``path`` that hold a delivery
    opportunity, ``T = floor(period / dt)`` (the period: its last timestamp).

    Raises:
        ValueError: a missing or empty file, an entry that is not an integer ``>= 0``, an
            entry smaller than the one before, or a period shorter than one slot.
    """
    dt = _check_dt(dt)
    path, lines = _open(path)
    stamps_ms: list[int] = []
    for row, line in enumerate(lines, start=1):
        cell = line.strip()
        if not cell:
            continue
        if not cell.isdigit():
            raise ValueError(f"{path}: row {row}: {cell!r} is not an integer >= 0 (ms)")
        stamp = int(cell)
        if stamps_ms and stamp < stamps_ms[-1]:
            raise ValueError(
                f"{path}: row {row}: {stamp} ms is smaller than the row before "
                f"({stamps_ms[-1]} ms); the timestamps must be sorted"
            )
        stamps_ms.append(stamp)
    period_slots = _slot_of(stamps_ms[-1] / 1000.0, dt)
    if period_slots < 1:
        raise ValueError(
            f"{path}: its period ({stamps_ms[-1]} ms, the last timestamp) is shorter than one "
            f"slot (dt={dt} s)"
        )
    _check_size(path, period_slots)
    slots = torch.tensor([_slot_of(ms / 1000.0, dt) for ms in stamps_ms], dtype=torch.int64)
    opportunity = torch.zeros(period_slots, dtype=torch.bool)
    opportunity[slots % period_slots] = True
    return opportunity


def _check_dt(dt: object) -> float:
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < dt < math.inf:
        raise ValueError(f"dt must be a number of seconds in (0, inf), got {dt!r}")
    return float(dt)
