"""Parameters of the network models: checked at construction, constant or drawn per episode.

A scalar parameter of a model (a loss probability, a fixed delay) is either a number, the
same for every env and episode, or a ``[low, high]`` pair: then every env draws its own
value at every reset, uniformly on ``[low, high]`` (integers: each of ``low .. high`` with
equal probability). This is how the varying mode generalises to every discipline, and how
a per-episode uniform delay (TorchRL's ``ObservationDelay`` range) is written. Pure torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "check_pmf",
    "check_unit_interval",
    "draw_parameter",
    "parameter_range",
]

Range = tuple[float, float]


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_unit_interval(name: str, value: object) -> float:
    """``float(value)`` if it is a number in ``[0, 1]`` (bools and NaN refused), else a
    ``ValueError`` naming ``name``, the value and the range."""
    if not _is_number(value) or math.isnan(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return float(value)


def parameter_range(
    name: str, value: object, *, integer: bool = False, low: float = 0.0, high: float = 1.0
) -> Range:
    """``(low, high)`` of a parameter given as a number or a ``[low, high]`` pair.

    Raises ``ValueError`` naming ``name`` and the value unless every end is a number (an
    int when ``integer``; bools refused) in ``[low, high]`` and the pair is ordered.
    """
    ends = list(value) if isinstance(value, (list, tuple)) else [value]
    kind = "an int" if integer else "a number"
    if len(ends) not in (1, 2):
        raise ValueError(f"{name} must be {kind} or a [low, high] pair, got {value!r}")
    for end in ends:
        ok = isinstance(end, int) if integer else _is_number(end)
        if not ok or isinstance(end, bool) or math.isnan(end) or not low <= end <= high:
            raise ValueError(
                f"{name} must be {kind} in [{low:g}, {high:g}] or a [low, high] pair of them, "
                f"got {value!r}"
            )
    if ends[0] > ends[-1]:
        raise ValueError(f"{name}=[low, high] needs low <= high, got {value!r}")
    return (ends[0], ends[-1])


def draw_parameter(
    value_range: Range,
    num_envs: int,
    generator: torch.Generator,
    device: torch.device,
    *,
    integer: bool = False,
) -> torch.Tensor:
    """``[num_envs]`` values of a parameter: the constant, or one uniform draw per env
    (float32, or int64 when ``integer``). A constant draws no random numbers."""
    low, high = value_range
    dtype = torch.int64 if integer else torch.float32
    if low == high:
        return torch.full((num_envs,), low, dtype=dtype, device=device)
    if integer:
        return torch.randint(
            int(low), int(high) + 1, (num_envs,), generator=generator, device=device
        )
    uniforms = torch.rand(num_envs, generator=generator, device=device)
    return (low + (high - low) * uniforms).to(dtype)


def check_pmf(name: str, pmf: Sequence[float]) -> tuple[float, ...]:
    """The pmf as a tuple if it is a non-empty list of numbers ``>= 0`` summing to 1
    (within ``1e-6``), else a ``ValueError`` naming the entry or the sum."""
    if isinstance(pmf, (str, bytes)) or not isinstance(pmf, Sequence) or len(pmf) == 0:
        raise ValueError(f"{name} must be a non-empty list of probabilities, got {pmf!r}")
    for k, weight in enumerate(pmf):
        if not _is_number(weight) or math.isnan(weight) or weight < 0:
            raise ValueError(f"{name}[{k}] must be a number >= 0, got {weight!r}")
    total = math.fsum(pmf)
    if abs(total - 1.0) > 1e-6:
        raise ValueError(f"{name} must sum to 1, got a sum of {total!r} (in {list(pmf)!r})")
    return tuple(float(w) for w in pmf)
