"""How :class:`~laa_rl.transforms.AgeTransform` reads a measurement, and what it writes.

The measurement's groups and dtypes (:class:`Layout`), and the specs of the age layer's
outputs (:func:`group_specs`).

A measurement ``[*B, *F]`` splits along its last dim into the state group,
``measurement[..., :target_dim]``, and the control group, the rest; each group has its own
stamp and age. The split index comes from the transform's ``target_dim`` argument, else
from the base env's ``target_dim`` attribute (laa-rl's systems have one), else it is the
whole measurement (an empty control group).
"""

from __future__ import annotations

import inspect
from typing import NamedTuple

import torch
from torchrl.data import Bounded, Unbounded
from torchrl.envs import EnvBase

from laa_rl.transforms._common import INT64_MAX, float_dtype


class Layout(NamedTuple):
    """The groups and dtypes of a measurement ``[*B, *F]``.

    Attributes:
        split: the split index along the last dim (``F[-1]``, or 1 for a scalar ``F``).
        has_control_part: the control group is not empty.
        age_dtype: the dtype of the ages (the measurement's float dtype, else float32).
        feature_ndim: ``len(F)``.
    """

    split: int
    has_control_part: bool
    age_dtype: torch.dtype
    feature_ndim: int


def base_env_target_dim(parent: EnvBase | None) -> int | None:
    """The base env's ``target_dim`` class/instance attribute, looked up statically (never
    through an env's ``__getattr__``, which batched envs forward to their workers)."""
    env = None if parent is None else parent.base_env
    while env is not None and inspect.getattr_static(env, "base_env", None) is not None:
        env = env.base_env  # nested TransformedEnv
    value = None if env is None else inspect.getattr_static(env, "target_dim", None)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def split_index(target_dim: int | None, measurement_dim: int) -> int:
    """``target_dim`` (``None``: the whole measurement), checked against the size."""
    if target_dim is None:
        target_dim = measurement_dim
    if not 0 <= target_dim <= measurement_dim:
        raise ValueError(
            f"target_dim must lie in [0, {measurement_dim}] (the measurement size), "
            f"got {target_dim}"
        )
    return int(target_dim)


def measurement_layout(
    feature_shape: torch.Size, dtype: torch.dtype, target_dim: int | None
) -> Layout:
    """The :class:`Layout` of a measurement ``[*B, *feature_shape]`` of ``dtype``."""
    measurement_dim = feature_shape[-1] if len(feature_shape) else 1
    split = split_index(target_dim, measurement_dim)
    has_control_part = len(feature_shape) > 0 and split < measurement_dim
    return Layout(split, has_control_part, float_dtype(dtype), len(feature_shape))


def group_specs(batch: torch.Size, device, age_dtype: torch.dtype) -> dict[str, object]:
    """Specs ``[*batch, 2]`` (one entry per group) of the stamps (int64, ``>= 0``), the ages
    (``age_dtype``, ``>= 0``, in slots) and the noisy age's offset (``noisy_age - age >=
    -age``: unbounded)."""
    shape, high = (*batch, 2), torch.finfo(age_dtype).max
    return {
        "stamp": Bounded(0, INT64_MAX, shape=shape, dtype=torch.int64, device=device),
        "age": Bounded(0.0, high, shape=shape, dtype=age_dtype, device=device),
        "offset": Unbounded(shape=shape, dtype=age_dtype, device=device),
    }
