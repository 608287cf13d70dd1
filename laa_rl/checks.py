"""Argument checks shared by every layer: a ``ValueError`` that names the value and its range.

The bottom of the package with :mod:`laa_rl.keys` (it imports nothing from ``laa_rl``), so
the network, systems, estimators, filters and the training code all check their arguments
with the same functions and the same messages::

    check_positive("dt", 0.0)            ->  dt must be in (0, inf], got 0.0
    check_finite_positive("dt", inf)     ->  dt must be in (0, inf), got inf
    check_probability("p", 1.5)          ->  p must lie in (0, 1], got 1.5
    check_choice("stale", "drop", ("ignore", "restart"))
                                         ->  stale='drop' is not one of ('ignore', 'restart')

The config-level checks, which name a setting as written (``eval.num_episodes=-3 must be an
integer >= 1``), are in :mod:`laa_rl.validate`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

__all__ = [
    "all_finite",
    "check_choice",
    "check_finite_positive",
    "check_int",
    "check_positive",
    "check_probability",
    "check_seed",
]


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """``float(value)`` if it is ``> 0`` (``>= 0`` with ``allow_zero``; ``inf`` allowed, NaN
    never), else a ``ValueError`` naming ``name``, the value and the allowed range."""
    value = float(value)
    ok = value >= 0.0 if allow_zero else value > 0.0
    if math.isnan(value) or not ok:
        allowed = "[0, inf]" if allow_zero else "(0, inf]"
        raise ValueError(f"{name} must be in {allowed}, got {value!r}")
    return value


def check_finite_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """As :func:`check_positive`, but ``inf`` is refused too."""
    value = check_positive(name, value, allow_zero=allow_zero)
    if math.isinf(value):
        allowed = "[0, inf)" if allow_zero else "(0, inf)"
        raise ValueError(f"{name} must be in {allowed}, got {value!r}")
    return value


def check_probability(name: str, value: float | int | torch.Tensor) -> None:
    """Raise ``ValueError`` unless every entry of ``value`` lies in ``(0, 1]``.

    NaN is rejected too (it lies in no range), and so are bools (``True`` is no probability,
    even though Python reads it as 1).
    """
    if isinstance(value, bool) or (isinstance(value, torch.Tensor) and value.dtype == torch.bool):
        raise ValueError(f"{name} must be a number in (0, 1], got the bool {value!r}")
    if isinstance(value, torch.Tensor):
        bad = ~((value > 0) & (value <= 1))
        if bool(bad.any()):
            first = value[bad].flatten()[0].item()
            raise ValueError(f"{name} must lie in (0, 1], got {first!r} (in {name}={value!r})")
        return
    if not (isinstance(value, float | int) and 0 < value <= 1) or math.isnan(value):
        raise ValueError(f"{name} must lie in (0, 1], got {value!r}")


def check_choice(name: str, value: object, allowed: Iterable[object]) -> None:
    """A ``ValueError`` naming ``name``, ``value`` and the allowed options when ``value`` is
    not one of them."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not one of {allowed}")


def check_int(name: str, value: object, low: int) -> int:
    """``value`` if it is an int ``>= low`` (bools refused), else a ``ValueError`` naming
    ``name``, the value and the bound."""
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return value


def check_seed(seed: object) -> None:
    """A ``ValueError`` unless ``seed`` is ``None`` or an int (bools refused)."""
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise ValueError(f"seed must be an int or None, got {seed!r}")


def all_finite(x: torch.Tensor) -> bool:
    """True iff no entry of ``x`` is NaN or +-inf (always True for integer dtypes). One host
    sync.

    The sum of finite entries is finite unless it overflows, so the common case costs one
    reduction; only a non-finite sum (a NaN/inf entry, or an overflow) pays for the exact
    ``isfinite(x).all()``.
    """
    if not x.dtype.is_floating_point:
        return True
    return math.isfinite(x.sum().item()) or bool(torch.isfinite(x).all())
