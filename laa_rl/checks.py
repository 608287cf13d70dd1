"""Argument checks shared by every layer: a ``ValueError`` that names the value and its range.

The bottom of the package with :mod:`laa_rl.keys` (it imports nothing from ``laa_rl``), so
the network, systems, estimators, filters and the training code all check their arguments
with the same functions and the same messages::

    check_positive("dt", 0.0)            ->  dt must be in (0, inf], got 0.0
    check_finite_positive("dt", inf)     ->  dt must be in (0, inf), got inf
    check_probability("p", 1.5)          ->  p must lie in (0, 1], got 1.5
    check_choice("stale", "drop", ("ignore", "restart"))
                                         ->  stale='drop' is not one of ('ignore', 'restart')
    check_flag("age.known_control", "maybe")
                                         ->  age.known_control='maybe' must be true or false ...
    check_integer("estimator.hidden_size", 1.5, 1)
                                         ->  estimator.hidden_size=1.5 must be an integer >= 1

The config-level checks, which name a setting as written (``eval.num_episodes=-3 must be an
integer >= 1``), are in :mod:`laa_rl.runs.validate`.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from typing import Any

import torch

__all__ = [
    "FLAG_FALSE",
    "FLAG_TRUE",
    "all_finite",
    "check_choice",
    "check_finite_positive",
    "check_flag",
    "check_int",
    "check_integer",
    "check_number",
    "check_positive",
    "check_probability",
    "check_seed",
    "closest",
]

#: the strings YAML 1.1 reads as booleans (PyYAML's resolver, which OmegaConf's loader keeps):
#: ``known_control: no`` in a YAML file is ``False``, so ``age.known_control=no`` on the
#: command line (a string there: Hydra's grammar knows only true/false) must be too
FLAG_TRUE = ("true", "True", "TRUE", "yes", "Yes", "YES", "on", "On", "ON")
FLAG_FALSE = ("false", "False", "FALSE", "no", "No", "NO", "off", "Off", "OFF")


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """``float(value)`` if it is ``> 0`` (``>= 0`` with ``allow_zero``; ``inf`` allowed, NaN
    never), else a ``ValueError`` naming ``name``, the value and the allowed range. A string
    or a bool is no number (``"0.1"``, ``True`` refused)."""
    allowed = "[0, inf]" if allow_zero else "(0, inf]"
    number = _as_float(value)
    if number is None:
        raise ValueError(f"{name} must be a number in {allowed}, got {value!r}")
    ok = number >= 0.0 if allow_zero else number > 0.0
    if math.isnan(number) or not ok:
        raise ValueError(f"{name} must be in {allowed}, got {number!r}")
    return number


def _as_float(value: object) -> float | None:
    """``float(value)`` for a number (a 0-d tensor, a numpy scalar too); ``None`` for a
    string, a bool or anything ``float`` refuses."""
    if isinstance(value, (str, bytes, bool)):
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, RuntimeError):
        return None


def check_finite_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """As :func:`check_positive`, but ``inf`` is refused too."""
    if _as_float(value) is None:
        allowed = "[0, inf)" if allow_zero else "(0, inf)"
        raise ValueError(f"{name} must be a number in {allowed}, got {value!r}")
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


def check_flag(name: str, value: object) -> bool:
    """``value`` as a bool: a Python bool, or a string YAML 1.1 reads as one
    (:data:`FLAG_TRUE`, :data:`FLAG_FALSE`: ``yes``/``no``, ``on``/``off``, ``true``/``false``
    in YAML's three spellings); anything else (``"maybe"``, ``0``, ``1``, ``None``) is a
    ``ValueError`` naming ``name`` and the value."""
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value in FLAG_TRUE + FLAG_FALSE:
        return value in FLAG_TRUE
    raise ValueError(
        f"{name}={value!r} must be true or false (yes/no and on/off are read as YAML reads them)"
    )


def check_integer(name: str, value: Any, minimum: int | None = None) -> int:
    """``value`` as an int (``8``, ``8.0``; not ``True`` or ``"8"``), else a ``ValueError``
    that names the setting: ``eval.num_episodes=-3 must be an integer >= 1``."""
    ok = not isinstance(value, bool) and (
        isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    )
    if not ok or (minimum is not None and value < minimum):
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{name}={value!r} must be an integer{bound}")
    return int(value)


def check_number(
    name: str,
    value: Any,
    *,
    minimum: float = 0.0,
    strict: bool = False,
    maximum: float | None = None,
    hint: str = "",
) -> float:
    """``value`` as a finite float ``>= minimum`` (``> minimum`` with ``strict``; ``<=
    maximum`` if given), else a ``ValueError`` naming the setting, the value and the range,
    followed by ``hint`` (e.g. ``" (or null: no clipping)"``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value > minimum if strict else value >= minimum)
    ok = ok and (maximum is None or value <= maximum)
    if not ok:
        bound = f"> {minimum:g}" if strict else f">= {minimum:g}"
        if maximum is not None:
            bound += f" and <= {maximum:g}"
        raise ValueError(f"{name}={value!r} must be a finite number {bound}{hint}")
    return float(value)


def closest(name: str, known: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` with the known name closest to ``name`` (``difflib``), or
    ``""`` when none is close: the tail of an unknown-name error."""
    match = difflib.get_close_matches(name, list(known), n=1)
    return f"; did you mean {match[0]!r}?" if match else ""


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
