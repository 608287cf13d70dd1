"""The LAA's network as a plain ``nn.Module``: input features, the LSTM cell, the output map.

:class:`LAANet` is the one-slot function of the paper's section IV on tensors,
``(y^(t-1), y~(t), Delta(t), h(t-1), c(t-1)) -> (y^(t), h(t), c(t))``, with the scale
buffers it reads; it knows no tensordict, key or episode. :class:`~laa_rl.estimators.laa.LAA`
wraps it as an estimator (keys, recurrent state, resets, the whole-sequence path), as
``tensordict.nn.TensorDictModule`` wraps a module. See :mod:`laa_rl.estimators.laa` for the
architecture, the ``relative`` / ``raw`` forms and the scales.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.laa_scaling import (
    AGE_GRID_SIZE,
    component_mask,
    fit_hold_error,
    hold_error_at,
    scale_buffer,
    wrap_angle,
)

PARAMETERISATIONS = ("relative", "raw")
AGE_TRANSFORMS = ("log1p", "scale", "none")
INCREMENT_SCALES = ("constant", "age")
NUM_AGE_GROUPS = 2  # (state, control), see laa_rl.keys


class LAANet(nn.Module):
    """``phi`` -> LSTM cell -> FC1 + ReLU -> FC2 -> ``psi`` on plain tensors, any leading
    batch shape.

    Args:
        measurement_dim: size of ``y(t)``.
        target_dim: number of estimated components, the first ``target_dim`` of ``y(t)``.

    Keyword Args:
        use_age: the age ``Delta(t)`` (2 entries) is an input (``False``: the No-Age
            ablation; :meth:`forward` then takes ``age=None``).
        hidden_size: LSTM and FC1 width.
        parameterisation: ``"relative"`` or ``"raw"``; feature_scale, delta_scale,
            angle_components, invariant_components, age_transform, age_scale,
            increment_scale: see :class:`~laa_rl.estimators.laa.LAA`, which passes them on.
    """

    def __init__(
        self,
        measurement_dim: int,
        target_dim: int,
        *,
        use_age: bool = True,
        hidden_size: int = 64,
        parameterisation: str = "relative",
        feature_scale: Sequence[float] | None = None,
        delta_scale: Sequence[float] | None = None,
        angle_components: Sequence[int] = (),
        invariant_components: Sequence[int] = (),
        age_transform: str = "scale",
        age_scale: float = 100.0,
        increment_scale: str = "constant",
    ) -> None:
        super().__init__()
        if not 0 < target_dim <= measurement_dim:
            raise ValueError(
                f"target_dim={target_dim} must be in [1, measurement_dim={measurement_dim}]"
            )
        if hidden_size < 1:
            raise ValueError(f"hidden_size={hidden_size} must be >= 1")
        check_choice("parameterisation", parameterisation, PARAMETERISATIONS)
        check_choice("age_transform", age_transform, AGE_TRANSFORMS)
        check_positive("age_scale", age_scale)
        check_choice("increment_scale", increment_scale, INCREMENT_SCALES)
        if increment_scale == "age" and (not use_age or parameterisation != "relative"):
            raise ValueError(
                "increment_scale='age' needs use_age=True and parameterisation='relative' "
                f"(got use_age={use_age}, parameterisation={parameterisation!r})"
            )
        angle_mask = component_mask("angle_components", angle_components, measurement_dim)
        invariant = component_mask("invariant_components", invariant_components, measurement_dim)
        self.measurement_dim = int(measurement_dim)
        self.target_dim = int(target_dim)
        self.use_age = bool(use_age)
        self.hidden_size = int(hidden_size)
        self.parameterisation = parameterisation
        self.age_transform = age_transform
        self.age_scale = float(age_scale)
        self.angle_components = tuple(int(i) for i in angle_components)
        self.invariant_components = tuple(int(i) for i in invariant_components)
        self.increment_scale = increment_scale

        self.lstm = nn.LSTMCell(self.input_size, hidden_size)
        self.fc1 = nn.Linear(hidden_size, hidden_size)
        self.fc2 = nn.Linear(hidden_size, target_dim)
        if parameterisation == "relative":
            with torch.no_grad():  # start as the hold estimator: increment ~ 0
                self.fc2.weight.mul_(1e-2)
                self.fc2.bias.zero_()
        self.register_buffer(
            "feature_scale", scale_buffer(feature_scale, measurement_dim, "feature_scale")
        )
        self.register_buffer("delta_scale", scale_buffer(delta_scale, target_dim, "delta_scale"))
        # sigma_c(Delta) on the age grid, [AGE_GRID_SIZE, target_dim]; fitted with the scales
        self.register_buffer("hold_error", torch.ones(AGE_GRID_SIZE, target_dim))
        given = torch.tensor([feature_scale is not None, delta_scale is not None])
        self.register_buffer("scale_given", given)
        self.register_buffer("angle_mask", angle_mask, persistent=False)
        absolute_mask = invariant.logical_not().to(torch.get_default_dtype())  # 0 at invariant
        self.register_buffer("absolute_mask", absolute_mask, persistent=False)
        self._has_angles = bool(self.angle_components)  # skip the wrap when there are none
        self._has_invariant = bool(self.invariant_components)

    @property
    def input_size(self) -> int:
        """``|I(t)|``: target_dim + measurement_dim (+ 2 age entries if ``use_age``)."""
        return self.target_dim + self.measurement_dim + (NUM_AGE_GROUPS if self.use_age else 0)

    @property
    def dtype(self) -> torch.dtype:
        """The float dtype of the weights and scales (what :meth:`forward` computes in)."""
        return self.feature_scale.dtype

    def features(
        self, prev: torch.Tensor, y_tilde: torch.Tensor, age: torch.Tensor | None
    ) -> torch.Tensor:
        """``phi(I(t))``: the network input built from the raw ``I(t)`` parts."""
        if self.parameterisation == "raw":
            parts = [prev, y_tilde] + ([age] if age is not None else [])
            return torch.cat(parts, dim=-1)
        anchor = y_tilde[..., : self.target_dim]
        rel_prev = (prev - anchor) / self.delta_scale
        if self._has_angles:
            y_tilde = torch.where(self.angle_mask, wrap_angle(y_tilde), y_tilde)
        absolute = y_tilde / self.feature_scale
        if self._has_invariant:  # a multiply by ones would change nothing
            absolute = absolute * self.absolute_mask
        parts = [rel_prev, absolute]
        if age is not None:
            if self.age_transform == "log1p":
                age = torch.sign(age) * torch.log1p(age.abs())
            elif self.age_transform == "scale":
                age = age / self.age_scale
            parts.append(age)
        return torch.cat(parts, dim=-1)

    def hold_error_at(self, age: torch.Tensor) -> torch.Tensor:
        """``sigma(Delta)`` [*B, target_dim]: the fitted hold error at the state-group age
        ``age[..., 0]`` (slots), log-linear between grid points, flat past the grid."""
        return hold_error_at(self.hold_error, age)

    def output_scale(self, age: torch.Tensor | None) -> torch.Tensor:
        """What one unit of FC2's output is worth, per target component (units of y)."""
        if self.increment_scale == "age":
            return self.hold_error_at(age)
        return self.delta_scale

    def decode(
        self, out: torch.Tensor, y_tilde: torch.Tensor, age: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``psi``: the FC2 output as an estimate in the units of ``y``."""
        if self.parameterisation == "raw":
            return out
        return y_tilde[..., : self.target_dim] + self.output_scale(age) * out

    def forward(
        self,
        prev: torch.Tensor,
        y_tilde: torch.Tensor,
        age: torch.Tensor | None,
        h: torch.Tensor,
        c: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One slot, differentiable: ``(y^(t), h(t), c(t))`` from ``y^(t-1)`` [*B, target_dim],
        ``y~(t)`` [*B, measurement_dim], ``Delta(t)`` [*B, 2] (``None`` without age) and
        ``h, c`` [*B, hidden]."""
        x = self.features(prev, y_tilde, age)
        lead = x.shape[:-1]
        h, c = self.lstm(
            x.reshape(-1, x.shape[-1]),
            (h.reshape(-1, self.hidden_size), c.reshape(-1, self.hidden_size)),
        )
        out = self.fc2(torch.relu(self.fc1(h)))
        h = h.reshape(*lead, self.hidden_size)
        c = c.reshape(*lead, self.hidden_size)
        return self.decode(out.reshape(*lead, self.target_dim), y_tilde, age), h, c

    @torch.no_grad()
    def fit_scaling(
        self,
        y_tilde: torch.Tensor,
        truth: torch.Tensor,
        age: torch.Tensor | None = None,
        *,
        min_scale: float = 1e-3,
    ) -> None:
        """Fit the scales not given at construction from samples of ``y~`` and ``y``
        [S, measurement_dim] (float32) and, when given, their state-group ages [S] (slots)
        for the hold-error curve (kept as it is without them).

        ``delta_scale`` becomes the std of ``y - y~`` over the target components,
        ``feature_scale`` the RMS of the wrapped ``y~``; all floored at ``min_scale``. The
        ``raw`` form fits the hold-error curve only (the balanced loss reads it).
        """
        hold_delta = (truth - y_tilde)[:, : self.target_dim]
        if age is not None:
            self.hold_error.copy_(fit_hold_error(hold_delta, age, min_scale=min_scale))
        if self.parameterisation == "raw":
            self.scale_given.fill_(True)
            return
        if not bool(self.scale_given[0]):
            wrapped = torch.where(self.angle_mask, wrap_angle(y_tilde), y_tilde)
            self.feature_scale.copy_(wrapped.pow(2).mean(0).sqrt().clamp_min(min_scale))
        if not bool(self.scale_given[1]):
            self.delta_scale.copy_(hold_delta.std(0).clamp_min(min_scale))
        self.scale_given.fill_(True)

    @property
    def scaling_fitted(self) -> bool:
        """True once both scales are set (given or fitted)."""
        return bool(self.scale_given.all())

    def extra_repr(self) -> str:
        return (
            f"input_size={self.input_size}, target_dim={self.target_dim}, "
            f"use_age={self.use_age}, parameterisation={self.parameterisation!r}, "
            f"increment_scale={self.increment_scale!r}"
        )
