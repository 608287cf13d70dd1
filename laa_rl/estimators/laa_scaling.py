"""The LAA's input and output scales and the hold error by age (:mod:`laa_rl.estimators.laa`).

Pure torch functions on the tensors the LAA keeps as buffers: the angle wrap of the
relative form, the per-component scales, and the hold-error curve.

The hold error by age
---------------------
``sigma_c(Delta)`` is the root-mean-square error of the hold estimator ``y(t)[c] - s~(t)[c]``
as a function of the state-group age, fitted on the warm-up rollout
(:meth:`~laa_rl.estimators.laa.LAA.fit_scaling`, :func:`fit_hold_error`) on a grid uniform in
``log1p(Delta)`` (:data:`AGE_GRID_STEP`; ages 0, 0.65, 1.7, 3.5, ... slots), interpolated
log-linearly between grid points and held flat beyond the last populated one; sparse points
are interpolated from their neighbours, the curve is made non-decreasing, and age 0 (where
hold is exact) takes the one-slot value. It serves two purposes:

* ``increment_scale="age"``: the output increment is scaled by it,
  ``y^(t) = s~(t) + sigma(Delta(t)) * o(t)``, so one unit of FC2's output is "the hold
  estimator's typical error at this age", from an age-0 increment of ~0 to the hundreds of
  metres of an outage; ``"constant"`` uses ``delta_scale``;
* the age-balanced training loss (``train.loss_weighting=hold``, :mod:`laa_rl.losses`), which
  divides each squared error by ``sigma_c(Delta)^2``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

#: spacing of the hold-error grid in log1p(age): points at expm1(k * step) slots
AGE_GRID_STEP = 0.5
#: grid points: the last is expm1(31 * 0.5) ~ 5.4e6 slots, beyond any episode
AGE_GRID_SIZE = 32
#: fewer warm-up samples than this at a grid point: interpolated from its neighbours
MIN_GRID_SAMPLES = 32


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    """Wrap angles in radians to [-pi, pi)."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def component_mask(name: str, indices: Sequence[int], size: int) -> torch.Tensor:
    """A bool mask [size], true at ``indices`` (components of a measurement), or a
    ``ValueError`` naming those outside ``[0, size)``."""
    bad = [i for i in indices if not 0 <= i < size]
    if bad:
        raise ValueError(f"{name} {bad} outside [0, {size})")
    mask = torch.zeros(size, dtype=torch.bool)
    mask[[int(i) for i in indices]] = True
    return mask


def scale_buffer(values: Sequence[float] | None, size: int, name: str) -> torch.Tensor:
    """A scale buffer [size] (float32): ``values``, each ``> 0``, or ones for ``None`` (to be
    fitted)."""
    if values is None:
        return torch.ones(size)
    out = torch.as_tensor(list(values), dtype=torch.float32)
    if out.shape != (size,):
        raise ValueError(f"{name} must have {size} entries, got {list(values)}")
    if not bool((out > 0).all()):
        raise ValueError(f"{name} entries must be > 0, got {list(values)}")
    return out


def grid_position(age: torch.Tensor) -> torch.Tensor:
    """Where an age (slots) lies on the hold-error grid, in grid steps of ``log1p(age)``."""
    return torch.log1p(age.clamp_min(0.0)) / AGE_GRID_STEP


def hold_error_at(hold_error: torch.Tensor, age: torch.Tensor) -> torch.Tensor:
    """``sigma(Delta)`` [*B, C]: the curve ``hold_error`` [AGE_GRID_SIZE, C] at the
    state-group age ``age[..., 0]`` (slots), log-linear between grid points, flat past the
    grid.

    Stacked curves ``[K, AGE_GRID_SIZE, C]`` (K models, :mod:`laa_rl.ensemble`) read ages
    ``[K, *B, ...]``: curve k at the ages of row k, the same values as one curve at a time.
    """
    position = grid_position(age[..., 0])
    position = position.clamp(max=AGE_GRID_SIZE - 1.0)
    low = position.floor().long().clamp(max=AGE_GRID_SIZE - 2)
    frac = (position - low).unsqueeze(-1)
    log_error = hold_error.log()
    if hold_error.dim() == 2:
        return torch.exp(torch.lerp(log_error[low], log_error[low + 1], frac))
    rows = low.reshape(low.shape[0], -1, 1).expand(-1, -1, log_error.shape[-1])
    below = log_error.gather(1, rows).reshape(frac.shape[:-1] + log_error.shape[-1:])
    above = log_error.gather(1, rows + 1).reshape(below.shape)
    return torch.exp(torch.lerp(below, above, frac))


def fit_hold_error(
    hold_delta: torch.Tensor, age: torch.Tensor, *, min_scale: float = 1e-3
) -> torch.Tensor:
    """``sigma_c`` on the age grid [AGE_GRID_SIZE, C] from samples of ``y - y~`` [S, C] and
    their state-group ages [S] (slots).

    Each sample goes to its nearest grid point in ``log1p(age)``; a point with at least
    :data:`MIN_GRID_SAMPLES` samples gets their root-mean-square; the others are
    interpolated (log-linearly) between populated neighbours and held flat past the last
    one; the curve is then made non-decreasing in age and floored at ``min_scale``, and age
    0 (hold's error is 0 there) takes the value of the next point (about one slot).
    """
    point = torch.round(grid_position(age)).long()
    point = point.clamp(max=AGE_GRID_SIZE - 1)
    channels = hold_delta.shape[-1]
    sums = hold_delta.new_zeros(AGE_GRID_SIZE, channels).index_add_(0, point, hold_delta.pow(2))
    counts = torch.bincount(point, minlength=AGE_GRID_SIZE).to(hold_delta.dtype)
    populated = counts >= MIN_GRID_SAMPLES
    if not bool(populated.any()):  # too little data: one RMS for every age
        rms = hold_delta.pow(2).mean(0).sqrt().clamp_min(min_scale)
        return rms.expand(AGE_GRID_SIZE, channels).clone()
    log_rms = (sums / counts.clamp_min(1.0).unsqueeze(-1)).sqrt().clamp_min(min_scale).log()
    grid = torch.arange(AGE_GRID_SIZE, dtype=hold_delta.dtype)
    known = grid[populated]
    filled = torch.stack([_interp(grid, known, log_rms[populated, c]) for c in range(channels)], -1)
    filled = filled.exp().cummax(0).values.clamp_min(min_scale)
    # age 0 is a fresh measurement, which hold gets exactly right: give it the one-slot
    # error, so a fresh slot weighs like a one-slot-old one and not 1 / min_scale^2
    filled[0] = filled[1]
    return filled


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """``numpy.interp`` in torch: linear between ``(xp, fp)``, flat outside (xp ascending)."""
    right = torch.searchsorted(xp, x).clamp(1, max(len(xp) - 1, 1))
    left = right - 1
    if len(xp) == 1:
        return fp.expand_as(x).clone()
    frac = ((x - xp[left]) / (xp[right] - xp[left])).clamp(0.0, 1.0)
    return fp[left] + frac * (fp[right] - fp[left])
