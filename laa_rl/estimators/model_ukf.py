"""A UKF for any model given as a torch callable, with aged, intermittent packets.

:class:`ModelUKFEstimator` is the paper's infinite-buffer UKF (as the cartpole's
:class:`~laa_rl.estimators.UKFEstimator`) for a system whose model is a transition
``f(x, u, dt)`` on the estimated part of the measurement, batched over leading dims, as
filterpy's ``UnscentedKalmanFilter`` takes ``fx``. The measurement of the state is the state
itself (``hx`` the identity on ``y[..., :target_dim]``, ``R = meas_var I``); the control is
the rest of ``y``.

Aged packets: between packets the filter predicts one slot at a time; a packet of stamp
``s = t - round(age)`` newer than the anchor ``a`` (the newest stamp used) is applied to the
prior at ``s`` (the anchor's posterior predicted ``s - a`` slots), and the posterior is
predicted to ``t``. The recurrent state (``mean``, ``cov``, ``anchor_mean``, ``anchor_cov``,
``since_anchor``, ``held_control``) lives in the tensordict, so partial resets need nothing
more; the prior at ``s`` is recomputed from the anchor, which gives the numbers a stored
history gives (the same predictions, in the same order). Stale packets (``s <= a``) are
ignored.

``control_model="held"``: the control of the newest packet used is applied between packets,
and ``control_var * b b^T`` is added to ``Q``, ``b`` the one-slot response of the model to a
unit control at ``linearize_at`` (central difference), ``control_var`` the variance of the
unknown change of control. ``"known"``: the control part of y~(t) is the control applied
from ``t - 1`` to ``t`` (the age layer's known-control mode), and no catch-up needs a past
control: each catch-up step uses the control of the newest packet (the known controls of
the slots in between are not stored, so ``"known"`` is exact only for packets of age 0 and
is refused here). Estimates are float64; the whole-sequence path steps slot by slot.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.filtering.packets import check_ages, packet_lag
from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints
from laa_rl.estimators.filtering.unscented import unscented_predict, unscented_update

__all__ = ["ModelUKFEstimator"]

_F64 = torch.float64
State = dict[str, torch.Tensor]
Transition = Callable[[torch.Tensor, torch.Tensor, float], torch.Tensor]


class ModelUKFEstimator(EstimatorBase):
    """Batched infinite-buffer UKF of the model ``transition`` (see the module docstring).

    Args:
        transition: ``f(x [..., n], u [..., m], dt) -> x' [..., n]`` in torch (float64).
        target_dim: ``n``, the estimated part of y (the filter's state).
        measurement_dim: the size of y (``n + m``).
        dt: slot length, s, passed to ``transition``.
        control_model: ``"held"`` (the controls come over the network).
        process_var: ``Q = process_var I`` (per slot), plus the held control's term.
        control_var: variance of the unknown control change (``"held"``), control units^2.
        linearize_at: the state at which ``b`` is taken (default zeros).
        meas_var: ``R = meas_var I`` (the measurement is exact in the paper).
        alpha, beta, kappa: Merwe's sigma-point parameters.
        age_key, out_key, **keys_and_mode: as every estimator (``measurement_key``, ...).
    """

    fast_sequence = False

    def __init__(
        self,
        transition: Transition,
        target_dim: int,
        measurement_dim: int,
        *,
        dt: float = 1.0,
        control_model: str = "held",
        process_var: float = 1e-9,
        control_var: float = 0.0,
        linearize_at: Sequence[float] | None = None,
        meas_var: float = 1e-9,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        **keys_and_mode: Any,
    ) -> None:
        check_choice("control_model", control_model, ("held",))
        check_positive("meas_var", meas_var)
        check_positive("process_var", process_var, allow_zero=True)
        check_positive("control_var", control_var, allow_zero=True)
        check_positive("dt", dt)
        if not callable(transition):
            raise ValueError(f"transition={transition!r} must be a callable f(x, u, dt)")
        n, m = int(target_dim), int(measurement_dim) - int(target_dim)
        if n < 1 or m < 0:
            raise ValueError(f"need 1 <= target_dim={target_dim} <= measurement_dim")
        self.state_specs = {
            "mean": ((n,), _F64),
            "cov": ((n, n), _F64),
            "anchor_mean": ((n,), _F64),
            "anchor_cov": ((n, n), _F64),
            "since_anchor": ((1,), torch.int64),
            "held_control": ((m,), _F64),
        }
        super().__init__(measurement_dim, target_dim, age_key, out_key, **keys_and_mode)
        self.transition, self.dt, self.control_model = transition, float(dt), control_model
        self.points = MerweScaledSigmaPoints(n, alpha, beta, kappa)
        self.meas_var = float(meas_var)
        self.R = meas_var * torch.eye(n, dtype=_F64)
        Q = process_var * torch.eye(n, dtype=_F64)
        if control_var > 0 and m > 0:
            b = self.control_response(linearize_at)
            Q = Q + control_var * b @ b.mT
        self.Q = Q

    def control_response(self, at: Sequence[float] | None = None) -> torch.Tensor:
        """``B [n, m]``: the one-slot response to a unit control at ``at`` (central
        difference of ``transition`` around zero control)."""
        n, m = self.target_dim, self.measurement_dim - self.target_dim
        state = torch.zeros(n, dtype=_F64) if at is None else torch.tensor(at, dtype=_F64)
        if state.shape != (n,):
            raise ValueError(f"linearize_at={list(at)} must have target_dim={n} entries")
        unit = torch.eye(m, dtype=_F64)
        plus = self.fx(state.expand(m, n), unit)
        minus = self.fx(state.expand(m, n), -unit)
        return ((plus - minus) / 2.0).mT

    def fx(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """One slot of the model, ``transition(state, control, dt)``."""
        return self.transition(state, control, self.dt)

    def predict(self, mean, cov, control) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented prediction of one slot: mean ``[K, n]``, cov ``[K, n, n]``, control
        ``[K, m]`` (filterpy's ``predict``)."""
        n_sigma = 2 * self.target_dim + 1
        held = control[:, None, :].expand(-1, n_sigma, -1)
        return unscented_predict(mean, cov, lambda s: self.fx(s, held), self.points, self.Q)

    def update(self, mean, cov, z) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented update with ``z = x + v`` (filterpy's ``update``, ``hx`` the identity)."""
        return unscented_update(mean, cov, z, self.R, lambda s: s, self.points)

    def _predict_rows(self, steps: torch.Tensor, mean, cov, control):
        """Each row ``i`` predicted ``steps[i]`` slots (rows with 0 unchanged)."""
        for j in range(int(steps.max()) if steps.numel() else 0):
            rows = (steps > j).nonzero()[:, 0]
            new_mean, new_cov = self.predict(mean[rows], cov[rows], control[rows])
            mean, cov = mean.index_copy(0, rows, new_mean), cov.index_copy(0, rows, new_cov)
        return mean, cov

    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, False)
        n = self.target_dim
        init = inp.is_init
        z, control_in = inp.measurement[:, :n], inp.measurement[:, n:]
        mean, cov, held = st["mean"], st["cov"], st["held_control"]
        anchor_mean, anchor_cov = st["anchor_mean"], st["anchor_cov"]
        since = st["since_anchor"][:, 0] + 1
        # one slot of prediction for every env that is not restarting
        mean, cov = self._predict_rows((~init).long(), mean, cov, held)
        lag = packet_lag(inp.age[:, 0])
        new = inp.received & (lag < since) & ~init
        if bool(new.any()):
            rows = new.nonzero()[:, 0]
            # the prior at the stamp: the anchor's posterior predicted s - a = since - lag slots
            prior_mean, prior_cov = self._predict_rows(
                since[rows] - lag[rows], anchor_mean[rows], anchor_cov[rows], held[rows]
            )
            post_mean, post_cov = self.update(prior_mean, prior_cov, z[rows])
            anchor_mean = anchor_mean.index_copy(0, rows, post_mean)
            anchor_cov = anchor_cov.index_copy(0, rows, post_cov)
            held = held.index_copy(0, rows, control_in[rows])
            caught_mean, caught_cov = self._predict_rows(lag[rows], post_mean, post_cov, held[rows])
            mean, cov = mean.index_copy(0, rows, caught_mean), cov.index_copy(0, rows, caught_cov)
            since = since.index_copy(0, rows, lag[rows])
        if bool(init.any()):  # restart from y~(0): mean z, covariance R, age 0
            restart_cov = self.R.expand(init.shape[0], n, n)
            mean, anchor_mean = where_rows(init, z, mean), where_rows(init, z, anchor_mean)
            cov = where_rows(init, restart_cov, cov)
            anchor_cov = where_rows(init, restart_cov, anchor_cov)
            held = where_rows(init, control_in, held)
            since = since.masked_fill(init, 0)
        state = {
            "mean": mean,
            "cov": cov,
            "anchor_mean": anchor_mean,
            "anchor_cov": anchor_cov,
            "since_anchor": since[:, None],
            "held_control": held,
        }
        return mean, state, {}
