"""How both filters read a packet: its lag behind the current slot, the stale-packet policy,
and the checks on the ages they are given.

A packet delivered at slot ``t`` with state-group age ``Delta`` has the stamp ``s = t - lag``,
``lag = round(Delta)`` (the filters place a measurement with a noisy age at the slot its
age says, as an estimator with a bad clock would). A filter anchored at stamp ``a`` (``since
= t - a`` slots ago) uses the packet iff ``s > a``, i.e. ``lag < since``. A packet with
``s <= a`` (possible with a noisy age, or an out-of-order network; FCFS with the true age
delivers in stamp order) is *stale*: ``stale="ignore"`` drops it, ``stale="clamp"`` moves it
to ``a + 1`` (FCFS packets are newer than the last one), i.e. ``lag = min(lag, since - 1)``.
"""

from __future__ import annotations

import torch

__all__ = ["STALE_POLICIES", "check_ages", "packet_lag", "usable"]

STALE_POLICIES = ("ignore", "clamp")


def check_ages(age: torch.Tensor, age_key: str, known_control: bool) -> None:
    """Raise ``ValueError`` for a negative (or NaN) age, or, with ``known_control``, a
    non-zero control-group age. ``age`` ``[..., 2]`` (state group, control group), slots.

    One or two reductions and syncs (a per-slot cost of the module: kept to the minimum).
    """
    lowest = float(age.min())
    if not lowest >= 0:
        raise ValueError(f"{age_key} must be >= 0 slots; got {lowest}")
    if known_control:
        highest = float(age[..., 1].max())
        if highest != 0:
            raise ValueError(
                "control_model='known' needs control age 0 (the age layer's known_control "
                f"mode); got control ages up to {highest}"
            )


def packet_lag(state_age: torch.Tensor) -> torch.Tensor:
    """``lag = round(age)`` (int64), the slots from a packet's stamp to now."""
    return state_age.round().to(torch.int64)


def usable(lag: torch.Tensor, since: torch.Tensor, stale: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lag, ok)``: the lag after the stale policy and whether the packet is used
    (``lag < since``, the stamp newer than the anchor)."""
    if stale == "clamp":  # stamp >= anchor + 1 (but <= t)
        lag = torch.minimum(lag, (since - 1).clamp_min(0))
    return lag, lag < since
