"""LAA: the paper's LSTM-based approximation architecture (section IV) as a TensorDict module.

Architecture (paper, section IV)
--------------------------------
At slot ``t`` the network reads ``I(t) = [y^(t-1), y~(t), Delta(t)]`` (previous estimate, last
received measurement, its per-group age) and computes::

    h(t), c(t) = LSTMCell(phi(I(t)), (h(t-1), c(t-1)))      hidden size 64
    o(t)       = ReLU(W_FC1 h(t) + b_FC1)                    FC1, 64 units
    y^(t)      = psi(W_FC2 o(t) + b_FC2)                     FC2, linear, target_dim outputs

``|I(t)| = target_dim + measurement_dim + 2`` (12 -> 4 for the linear vehicle, 9 -> 3 for the
cartpole; 10 and 7 with ``use_age=False``). The parameter count is
``4 (n_in 64 + 64 64 + 2 64) + (64 64 + 64) + (64 n_out + n_out)`` (``torch.nn.LSTMCell`` keeps
both biases, as the paper's gate count does).

Input scaling ``phi`` and output map ``psi``
--------------------------------------------
``parameterisation="raw"`` is the paper's form: ``phi`` is the identity and ``psi`` too, so the
network sees positions of +-1000 m, unwrapped angles and ages of hundreds of slots as they are.

``parameterisation="relative"`` (the default) keeps the same input and output sizes but
re-expresses them around the last received measurement ``s~(t) = y~(t)[:target_dim]``:

* ``(y^(t-1) - s~(t)) / delta_scale``: the previous estimate as an increment over ``s~(t)``;
* ``wrap(y~(t)) / feature_scale``: the received measurement, angles (``angle_components``)
  wrapped to [-pi, pi), each component divided by its physical range; components listed in
  ``invariant_components`` (the vehicle's positions) are zeroed here and enter only through
  the increment. The dynamics do not depend on them (away from the walls), and an absolute
  position lets the net recognise, and memorise, individual training episodes (see
  ``docs/training.md`` for the measured effect);
* ``Delta / age_scale`` (``age_transform="scale"``, default, ``age_scale`` = 100 slots), or
  ``sign(Delta) log1p(|Delta|)`` (``"log1p"``), or the raw age (``"none"``);
* the output is an increment: ``y^(t) = s~(t) + delta_scale * o(t)``. FC2 starts near zero, so
  an untrained LAA starts as the hold estimator ``y^(t) = s~(t)``.

``delta_scale`` (per target component, in its units) defaults to the standard deviation of
``y(t) - s~(t)`` on a warm-up rollout (:meth:`LAA.fit_scaling`); ``feature_scale`` to the
root-mean-square of the wrapped measurement on it, unless given. Both are buffers, saved in
the ``state_dict``.

The hold error by age
---------------------
:meth:`LAA.fit_scaling` also fits ``sigma_c(Delta)``, the hold estimator's root-mean-square
error at each state-group age (:mod:`laa_rl.estimators.laa_scaling`). With
``increment_scale="age"`` the output increment is scaled by it,
``y^(t) = s~(t) + sigma(Delta(t)) * o(t)`` (``"constant"``: by ``delta_scale``); the
age-balanced training loss (``train.loss_weighting=hold``, :mod:`laa_rl.losses`) divides each
squared error by ``sigma_c(Delta)^2``.

Recurrent state and resets
--------------------------
The state lives in the tensordict (read at the root, written to ``("next", key)``), named after
``out_key``: ``f"{out_key}_prev"`` (y^(t-1), [*B, target_dim]), ``f"{out_key}_h"`` and
``f"{out_key}_c"`` ([*B, 1, hidden], torchrl ``LSTMModule``'s layout with one layer).
:meth:`LAA.make_tensordict_primer` gives the primer. Where ``is_init`` is set (slot 0 of an
episode) the module restarts: ``h = c = 0`` and ``y^(-1) := y~(0)[:target_dim]``, the state part
of the initial measurement (age 0), so the first increment input is zero.

With ``carry_lstm_state=False`` the incoming ``(h, c)`` is ignored and zero at every slot: the
LSTM then acts as a gated feed-forward net whose only recurrence is the fed-back estimate. This
is the consistent test-time counterpart of replaying Algorithm 1's single transitions without
any stored state (``train.replay_state=zero``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer

from laa_rl import keys
from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.base import (
    check_age,
    check_key,
    check_measurement,
    check_time_dim,
    next_key,
    require_input,
    resolve_recurrent_mode,
    state_key,
)
from laa_rl.estimators.laa_scaling import (
    AGE_GRID_SIZE,
    AGE_GRID_STEP,
    MIN_GRID_SAMPLES,
    component_mask,
    default_hold_error,
    fit_hold_error,
    hold_error_at,
    scale_buffer,
    wrap_angle,
)

__all__ = [
    "AGE_GRID_SIZE",
    "AGE_GRID_STEP",
    "AGE_TRANSFORMS",
    "INCREMENT_SCALES",
    "LAA",
    "MIN_GRID_SAMPLES",
    "NUM_AGE_GROUPS",
    "PARAMETERISATIONS",
    "fit_hold_error",
    "laa_parameter_count",
    "wrap_angle",
]

PARAMETERISATIONS = ("relative", "raw")
AGE_TRANSFORMS = ("log1p", "scale", "none")
INCREMENT_SCALES = ("constant", "age")
NUM_AGE_GROUPS = 2  # (state, control), see laa_rl.keys


def laa_parameter_count(input_size: int, output_size: int, hidden_size: int = 64) -> int:
    """Closed-form parameter count of an LAA (LSTM cell with two biases, FC1, FC2)."""
    lstm = 4 * (input_size * hidden_size + hidden_size * hidden_size + 2 * hidden_size)
    fc1 = hidden_size * hidden_size + hidden_size
    fc2 = hidden_size * output_size + output_size
    return lstm + fc1 + fc2


def _as_dtype(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``x.to(dtype)``, skipping the call when it would be a no-op."""
    return x if x.dtype == dtype else x.to(dtype)


class LAA(TensorDictModuleBase):
    """The paper's LSTM estimator, online inside ``env.rollout`` or a collector.

    Args:
        measurement_dim: size of ``y(t)`` (6 linear vehicle, 4 cartpole).
        target_dim: number of estimated components, the first ``target_dim`` of ``y(t)``.
        use_age: feed ``Delta(t)`` (2 entries: state and control group). ``False`` is the
            paper's No-Age ablation.
        age_key: ``"age"`` (true) or ``"noisy_age"``; can be changed after training.
        out_key: where ``y^(t)`` goes; the recurrent keys are named after it.
        hidden_size: LSTM and FC1 width (64 in the paper).
        parameterisation: ``"relative"`` (default) or ``"raw"`` (paper), see the module doc.
        feature_scale: per-measurement-component range for the relative form (units of y);
            ``None`` fits it in :meth:`fit_scaling`.
        delta_scale: per-target-component increment scale; ``None`` fits it.
        angle_components: measurement indices that are angles in radians (wrapped).
        invariant_components: measurement indices whose absolute value the relative form does
            not feed (their slot of ``y~`` is zero): the vehicle's positions, under which the
            dynamics are translation-invariant away from the walls.
        age_transform: ``"scale"`` (``Delta / age_scale``), ``"log1p"`` or ``"none"``.
        age_scale: divisor for ``age_transform="scale"``, in slots.
        carry_lstm_state: carry ``(h, c)`` across slots (else zero every slot).
        increment_scale: ``"constant"`` (``delta_scale``) or ``"age"`` (the fitted hold
            error at the state-group age, see the module doc; needs ``use_age`` and the
            ``relative`` form).
        measurement_key, is_init_key: the age layer's ``y~(t)`` and the episode-start flag
            (any nested key, as :class:`~laa_rl.estimators.base.EstimatorBase` takes them).
        default_recurrent_mode: the mode outside ``torchrl.modules.set_recurrent_mode``:
            ``True`` makes a call run :meth:`filter_sequence` on a ``[*B, T]`` tensordict,
            as TorchRL's ``LSTMModule`` does in recurrent mode.
    """

    def __init__(
        self,
        measurement_dim: int,
        target_dim: int,
        *,
        use_age: bool = True,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        hidden_size: int = 64,
        parameterisation: str = "relative",
        feature_scale: Sequence[float] | None = None,
        delta_scale: Sequence[float] | None = None,
        angle_components: Sequence[int] = (),
        invariant_components: Sequence[int] = (),
        age_transform: str = "scale",
        age_scale: float = 100.0,
        carry_lstm_state: bool = True,
        increment_scale: str = "constant",
        measurement_key: NestedKey = keys.RECEIVED_MEASUREMENT,
        is_init_key: NestedKey = keys.IS_INIT,
        default_recurrent_mode: bool = False,
    ) -> None:
        super().__init__()
        self.init_kwargs = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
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
        self.age_key = age_key
        self.out_key = out_key
        self.hidden_size = int(hidden_size)
        self.parameterisation = parameterisation
        self.age_transform = age_transform
        self.age_scale = float(age_scale)
        self.angle_components = tuple(int(i) for i in angle_components)
        self.carry_lstm_state = bool(carry_lstm_state)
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
        self._register_load_state_dict_pre_hook(default_hold_error)
        given = torch.tensor([feature_scale is not None, delta_scale is not None])
        self.register_buffer("scale_given", given)
        self.register_buffer("angle_mask", angle_mask, persistent=False)
        self.invariant_components = tuple(int(i) for i in invariant_components)
        absolute_mask = invariant.logical_not().to(torch.get_default_dtype())  # 0 at invariant
        self.register_buffer("absolute_mask", absolute_mask, persistent=False)
        self._has_angles = bool(self.angle_components)  # skip the wrap when there are none
        self._has_invariant = bool(self.invariant_components)

        self.measurement_key = check_key("measurement_key", measurement_key)
        self.is_init_key = check_key("is_init_key", is_init_key)
        self._recurrent_mode = bool(default_recurrent_mode)
        self.prev_key = state_key(out_key, "prev")
        self.h_key = state_key(out_key, "h")
        self.c_key = state_key(out_key, "c")
        self.in_keys = [measurement_key, is_init_key, self.prev_key, self.h_key]
        self.in_keys += [self.c_key] + ([age_key] if use_age else [])
        self.out_keys = [out_key] + [next_key(k) for k in self.state_keys]

    def clone(self, **overrides) -> LAA:
        """A new LAA with the same weights and scales; ``overrides`` replace constructor
        arguments (e.g. ``out_key``, ``age_key``, ``carry_lstm_state``; not the sizes)."""
        kwargs = {**self.init_kwargs, **overrides}
        new = type(self)(**kwargs)
        new.load_state_dict(self.state_dict())
        return new

    # --- sizes and state ---------------------------------------------------------------
    @property
    def input_size(self) -> int:
        """``|I(t)|``: target_dim + measurement_dim (+ 2 age entries if ``use_age``)."""
        return self.target_dim + self.measurement_dim + (NUM_AGE_GROUPS if self.use_age else 0)

    @property
    def state_keys(self) -> list[str]:
        """Recurrent keys in the tensordict: previous estimate, LSTM h, LSTM c."""
        return [self.prev_key, self.h_key, self.c_key]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` registering the recurrent keys (zeros at reset)."""
        hidden = (1, self.hidden_size)
        return TensorDictPrimer(
            {
                self.prev_key: Unbounded(shape=(self.target_dim,)),
                self.h_key: Unbounded(shape=hidden),
                self.c_key: Unbounded(shape=hidden),
            },
            expand_specs=True,
        )

    def effective_state(
        self, td: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(y^(t-1), h, c)`` the cell really uses at each slot of ``td`` (resets applied).

        ``h, c`` are ``[*B, hidden]``. Works on any batch shape, e.g. a ``[N, T]`` rollout.
        """
        y_tilde = _as_dtype(self.measurement_input(td), self.feature_scale.dtype)
        is_init = require_input(td, self.is_init_key, type(self).__name__)
        anchor = y_tilde[..., : self.target_dim]
        prev = td.get(self.prev_key, None)
        h = td.get(self.h_key, None)
        c = td.get(self.c_key, None)
        if prev is None or h is None or c is None:
            if not bool(is_init.all()):
                raise ValueError(
                    f"recurrent keys {self.state_keys} missing outside is_init; add "
                    "LAA.make_tensordict_primer() to the env"
                )
            zeros = anchor.new_zeros(*anchor.shape[:-1], 1, self.hidden_size)
            prev, h, c = anchor, zeros, zeros
        dtype = anchor.dtype
        prev = torch.where(is_init, anchor, _as_dtype(prev, dtype))
        h, c = _as_dtype(h[..., 0, :], dtype), _as_dtype(c[..., 0, :], dtype)
        if not self.carry_lstm_state:
            return prev, torch.zeros_like(h), torch.zeros_like(c)
        keep = is_init.logical_not()
        return prev, h * keep, c * keep

    def measurement_input(self, td: TensorDictBase) -> torch.Tensor:
        """``y~(t)`` [*B, measurement_dim] as stored; checked as the other estimators check
        it (``KeyError`` naming an absent key, ``ValueError`` naming a wrong size, e.g. the
        other system's rollout)."""
        y_tilde = require_input(td, self.measurement_key, type(self).__name__)
        check_measurement(y_tilde, self.measurement_key, self.measurement_dim, self.target_dim)
        return y_tilde

    def age_input(self, td: TensorDictBase) -> torch.Tensor | None:
        """The age entries the net reads (``None`` without age), float [*B, 2] (checked as
        :meth:`measurement_input`)."""
        if not self.use_age:
            return None
        age = require_input(td, self.age_key, type(self).__name__)
        check_age(age, self.age_key)
        return _as_dtype(age, self.feature_scale.dtype)

    # --- the network ---------------------------------------------------------------------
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

    def step(
        self,
        prev: torch.Tensor,
        y_tilde: torch.Tensor,
        age: torch.Tensor | None,
        h: torch.Tensor,
        c: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One slot, differentiable: returns ``(y^(t), h(t), c(t))``; ``h, c`` are [*B, hidden]."""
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

    @property
    def recurrent_mode(self) -> bool:
        """True: a call runs :meth:`filter_sequence` (``torchrl.modules.set_recurrent_mode``
        decides, else ``default_recurrent_mode``), as TorchRL's ``LSTMModule``."""
        return resolve_recurrent_mode(self._recurrent_mode)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``y^(t)`` to ``out_key`` and the next recurrent state to ``("next", ...)``;
        in recurrent mode, every slot of a ``[*B, T]`` tensordict (:meth:`filter_sequence`)."""
        if self.recurrent_mode:
            return self.filter_sequence(tensordict)
        prev, h, c = self.effective_state(tensordict)
        y_tilde = _as_dtype(tensordict.get(self.measurement_key), prev.dtype)  # (checked)
        estimate, h, c = self.step(prev, y_tilde, self.age_input(tensordict), h, c)
        tensordict.set(self.out_key, estimate)
        tensordict.set(next_key(self.prev_key), estimate)
        tensordict.set(next_key(self.h_key), h.unsqueeze(-2))
        tensordict.set(next_key(self.c_key), c.unsqueeze(-2))
        return tensordict

    # --- a whole sequence ------------------------------------------------------------------
    #: the evaluation runs the LAA after the rollout, on its recorded inputs
    fast_sequence = True

    def filter_sequence(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Estimate every slot of a time-stacked tensordict ``[*B, T]`` (time last, as
        ``env.rollout`` returns it) into ``out_key`` ``[*B, T, target_dim]``.

        The same cell as :meth:`forward`, stepped over the time dim on plain tensors (no
        tensordict per slot); the state starts as at ``is_init``, which slot 0 of every row
        must be. The estimate feeds back into the next slot's input, so the loop is
        sequential in time; it is the recurrence of :meth:`forward`, so the estimates equal
        a slot-by-slot rollout.
        """
        n_t = tensordict.batch_size[-1]
        lead = tensordict.batch_size[:-1]
        dtype = self.feature_scale.dtype
        check_time_dim(tensordict)
        y_seq = _as_dtype(self.measurement_input(tensordict), dtype)
        y_seq = y_seq.reshape(-1, n_t, self.measurement_dim)
        is_init = require_input(tensordict, self.is_init_key, type(self).__name__)
        is_init = is_init.reshape(-1, n_t)
        age = self.age_input(tensordict)
        age = None if age is None else age.reshape(-1, n_t, NUM_AGE_GROUPS)
        if not bool(is_init[:, 0].all()):
            raise ValueError(f"filter_sequence needs {self.is_init_key} at slot 0 of every env")
        restarts = is_init.any(0).tolist()
        out = y_seq.new_empty(y_seq.shape[0], n_t, self.target_dim)
        zeros = y_seq.new_zeros(y_seq.shape[0], self.hidden_size)
        prev, h, c = y_seq[:, 0, : self.target_dim], zeros, zeros
        for t in range(n_t):
            y_t = y_seq[:, t]
            if restarts[t]:
                init = is_init[:, t, None]
                prev = torch.where(init, y_t[:, : self.target_dim], prev)
                h, c = h.masked_fill(init, 0.0), c.masked_fill(init, 0.0)
            if not self.carry_lstm_state:
                h, c = zeros, zeros
            prev, h, c = self.step(prev, y_t, None if age is None else age[:, t], h, c)
            out[:, t] = prev
        tensordict.set(self.out_key, out.reshape(*lead, n_t, self.target_dim))
        return tensordict

    # --- scaling ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit_scaling(self, data: TensorDictBase, *, min_scale: float = 1e-3) -> None:
        """Fit the scales not given at construction from a rollout (no-op for ``raw``).

        ``data`` holds ``received_measurement`` (y~) and ``measurement`` (y) over any batch
        shape, and ``age`` for the hold-error curve (kept as it is when absent).
        ``delta_scale`` becomes the std of ``y - y~`` over the target components,
        ``feature_scale`` the RMS of the wrapped ``y~``; all floored at ``min_scale``. The
        hold-error curve is fitted for the ``raw`` form too (the balanced loss reads it).
        """
        y_tilde = data.get(self.measurement_key).reshape(-1, self.measurement_dim).float()
        truth = data.get(keys.MEASUREMENT).reshape(-1, self.measurement_dim).float()
        hold_delta = (truth - y_tilde)[:, : self.target_dim]
        age = data.get(keys.AGE, None)
        if age is not None:
            age = age.reshape(-1, NUM_AGE_GROUPS)[:, 0].float()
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
            f"use_age={self.use_age}, age_key={self.age_key!r}, "
            f"parameterisation={self.parameterisation!r}, "
            f"carry_lstm_state={self.carry_lstm_state}, increment_scale={self.increment_scale!r}"
        )
