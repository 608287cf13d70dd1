"""Unscented Kalman filter for the cartpole with aged, intermittent packets.

The paper's UKF baseline (Evaluation, after Li et al. 2012), batched in float64 torch.
Filter state ``(theta, theta_dot, x_dot)`` -- the measured components, in the order of the
measurement ``y = (theta, theta_dot, x_dot, F)``; the cart position ``x`` does not enter
their dynamics and is set to 0 when calling the model. The model is
:func:`laa_rl.systems.cartpole.cartpole_step` with the filter's
:class:`~laa_rl.systems.params.CartpoleParams` (by default the env's), so filter and env
never differ.

Where each part lives (:mod:`laa_rl.estimators.filtering`):

* sigma points and weights: Merwe's scaled points (``alpha``, ``beta``, ``kappa``; defaults
  1, 2, 0), :mod:`~laa_rl.estimators.filtering.sigma_points`;
* the prediction, filterpy's ``UnscentedKalmanFilter.predict`` (``P = sum Wc (f(X) - m)
  (f(X) - m)^T + Q``): the reference in :mod:`~laa_rl.estimators.filtering.unscented`, the
  two fast forms in :mod:`~laa_rl.estimators.filtering.cartpole_unscented`;
* the update: the measurement is the state part itself (``H = I_3``, ``R = meas_var I``,
  1e-9 by default: the paper's measurement is exact), and the update draws sigma points
  from the prior at the stamp, for which the unscented update is exactly the linear Kalman
  update ``K = P (P + R)^-1``, ``P+ = P - K (P + R) K^T``
  (:func:`~laa_rl.estimators.filtering.kalman_equations.update`, ``joseph=False``);
* the module-side history and the catch-up: :mod:`laa_rl.estimators.ukf_history`;
* the whole-sequence path: :mod:`laa_rl.estimators.ukf_sequence`.

Process noise: the paper's cartpole has none. ``Q = process_var I`` (1e-9 by default, in
rad^2, (rad/s)^2, (m/s)^2 per slot) keeps ``P`` positive definite over long outages. With
``control_model="held"`` the force is unknown between packets: the filter applies the held
force of the last packet and adds ``force_var * b b^T`` to ``Q``, with ``b`` the one-slot
response of the state to a unit force at the upright rest state (by central difference of
the model) and ``force_var = 2 force_mag^2`` (N^2), the variance of the difference between
two independent forces +-force_mag -- a constant, documented approximation of the
state-dependent force uncertainty.

Aged measurements (as the paper modifies the UKF): between packets the filter predicts;
when a packet of stamp ``s = t - round(age)`` newer than the last one arrives at ``t``, the
posterior at ``s`` is computed from the prior at ``s`` (looked up in the history) and
predicted to ``t`` with the model (the catch-up). A packet of age 0 is applied after the
one-slot prediction. Stale packets (``s <= a``) are ignored or clamped as in
:class:`~laa_rl.estimators.KalmanFilterEstimator`; a negative age raises ``ValueError``.
``is_init`` restarts an env (mean y~(0), covariance ``R``). A covariance that loses
positive definiteness raises ``torch.linalg.LinAlgError`` (checked once per slot).

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [3], ``cov`` [3, 3] (at slot ``t``),
``since_anchor`` [1] int64 (``t - a``, slots since the newest stamp used), ``held_control``
[1] (N). Estimates are float64.
"""

from __future__ import annotations

import torch

from laa_rl import keys
from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.filtering.cartpole_unscented import (
    N_STATE,
    ColumnUnscentedPredict,
    RowUnscentedPredict,
    filter_to_gym,
    gym_to_filter,
)
from laa_rl.estimators.filtering.kalman_equations import update
from laa_rl.estimators.filtering.packets import STALE_POLICIES, check_ages, packet_lag, usable
from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints, merwe_weights
from laa_rl.estimators.sequence import packet_events
from laa_rl.estimators.ukf_history import UnscentedHistory
from laa_rl.estimators.ukf_sequence import posterior_chain, propagate_to_slots
from laa_rl.systems.cartpole import cartpole_step
from laa_rl.systems.params import CartpoleParams, with_overrides

__all__ = ["CONTROL_MODELS", "UKFEstimator", "merwe_weights"]

State = dict[str, torch.Tensor]
CONTROL_MODELS = ("known", "held")
_F64 = torch.float64


class UKFEstimator(EstimatorBase):
    """Batched UKF with an infinite buffer for the cartpole (see the module docstring).

    Args:
        control_model: ``"known"`` (every force known: the age layer's ``known_control``
            mode) or ``"held"`` (the force of the last packet, held).
        params: the cartpole (:class:`~laa_rl.systems.params.CartpoleParams`; default: the
            paper's); ``force_mag`` sets the held-mode force uncertainty.
        process_var: ``Q = process_var I`` per slot.
        meas_var: ``R = meas_var I`` (> 0).
        alpha, beta, kappa: Merwe sigma-point parameters.
        age_key, out_key, stale: as :class:`~laa_rl.estimators.KalmanFilterEstimator`.
        **overrides: fields of ``params`` to replace, e.g. ``integrator="semi-implicit"``
            (so a system config's ``env`` block can be passed as is).
    """

    state_specs = {
        "mean": ((N_STATE,), _F64),
        "cov": ((N_STATE, N_STATE), _F64),
        "since_anchor": ((1,), torch.int64),
        "held_control": ((1,), _F64),
    }
    #: slots the module-side history holds at first (doubled when a gap needs more)
    initial_capacity = 16
    fast_sequence = True
    #: events propagated together by the whole-sequence path
    block_rows = 16384

    def __init__(
        self,
        control_model: str = "known",
        *,
        params: CartpoleParams | None = None,
        process_var: float = 1e-9,
        meas_var: float = 1e-9,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        age_key: str = keys.AGE,
        out_key: str = keys.ESTIMATE,
        stale: str = "ignore",
        **overrides: float | str | None,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, STALE_POLICIES)
        self.params = with_overrides(CartpoleParams, params, overrides)
        check_positive("meas_var", meas_var)
        check_positive("process_var", process_var, allow_zero=True)
        super().__init__(N_STATE + 1, N_STATE, age_key, out_key)
        self.control_model, self.stale = control_model, stale
        self.points = MerweScaledSigmaPoints(N_STATE, alpha, beta, kappa)
        self.meas_var = float(meas_var)
        self.R = meas_var * torch.eye(N_STATE, dtype=_F64)
        self.Q = process_var * torch.eye(N_STATE, dtype=_F64)
        if control_model == "held":
            b = self._force_response()
            self.Q = self.Q + 2 * self.params.force_mag**2 * b[:, None] * b[None, :]
        self.row_predict = RowUnscentedPredict(self.points, self.Q, self.params)
        self.column_predict = ColumnUnscentedPredict(self.points, self.Q, self.params)
        self.history = UnscentedHistory(self.row_predict, self.initial_capacity)

    # --- model and the two steps --------------------------------------------------------
    def fx(self, state: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
        """One slot of the model on filter states ``(theta, theta_dot, x_dot)`` [..., 3]."""
        return gym_to_filter(cartpole_step(filter_to_gym(state), force, self.params))

    def _force_response(self) -> torch.Tensor:
        """``b``: the one-slot response to a unit force at rest (central difference)."""
        rest = torch.zeros(2, N_STATE, dtype=_F64)
        pushed = self.fx(rest, torch.tensor([1.0, -1.0], dtype=_F64))
        return (pushed[0] - pushed[1]) / 2.0

    def predict(
        self, mean: torch.Tensor, cov: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented prediction of one slot: mean [K, 3], cov [K, 3, 3], force [K] (N)."""
        return self.row_predict.predict(mean, cov, force)

    def update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Update with a measurement of the state (``H = I``): mean, z [K, 3], cov [K, 3, 3]."""
        post_mean, post_cov = update(
            mean[:, :, None], cov, z[:, :, None], self.meas_var, joseph=False
        )
        return post_mean[:, :, 0], post_cov

    # --- one slot -----------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, self.control_model == "known")
        init = inp.is_init
        z, force_in = inp.measurement[:, :N_STATE], inp.measurement[:, N_STATE]
        any_init = bool(init.any())
        since = st["since_anchor"][:, 0] + 1
        held, mean, cov = st["held_control"][:, 0], st["mean"], st["cov"]
        if any_init:  # restart from y~(0): mean z, covariance R, age 0
            since = since.masked_fill(init, 0)
            held = torch.where(init, force_in, held)
            mean = where_rows(init, z, mean)
            cov = where_rows(init, self.R.expand(init.shape[0], N_STATE, N_STATE), cov)
        history = self.history
        history.next_call(since, init, force_in)  # known: force_in moved t - 1 -> t
        lag, usable_now = usable(packet_lag(inp.age[:, 0]), since, self.stale)
        new = inp.received & usable_now
        if any_init:
            new &= ~init
        # predictions to make now: 1 a slot (0 at a restart), ``lag`` after an aged packet
        steps = torch.ones_like(since).masked_fill_(init, 0) if any_init else torch.ones_like(since)
        start_mean, start_cov, held_in_catch_up = mean, cov, held
        fresh = None  # envs with a packet of age 0: updated after the one-slot prediction
        rows = new.nonzero()[:, 0]
        if rows.numel():
            lag_rows = lag.index_select(0, rows)
            aged = lag_rows > 0
            fresh = rows[~aged]
            aged_rows, aged_lag = rows[aged], lag_rows[aged]
            if aged_rows.numel():  # the posterior at the stamp, then caught up from there
                prior_mean, prior_cov = history.at_lag(aged_lag, aged_rows)
                post_mean, post_cov = self.update(
                    prior_mean, prior_cov, z.index_select(0, aged_rows)
                )
                start_mean = mean.index_copy(0, aged_rows, post_mean)
                start_cov = cov.index_copy(0, aged_rows, post_cov)
                steps.index_copy_(0, aged_rows, aged_lag)
                held_in_catch_up = held.index_copy(
                    0, aged_rows, force_in.index_select(0, aged_rows)
                )
            held = held.index_copy(0, rows, force_in.index_select(0, rows))
            since = since.index_copy(0, rows, lag_rows)
        catch_up_force = held_in_catch_up if self.control_model == "held" else None
        mean, cov = history.catch_up(steps, start_mean, start_cov, catch_up_force)
        if fresh is not None and fresh.numel():
            picked = (t.index_select(0, fresh) for t in (mean, cov, z))
            post_mean, post_cov = self.update(*picked)
            mean = mean.index_copy(0, fresh, post_mean)
            cov = cov.index_copy(0, fresh, post_cov)
        history.record(mean, cov)
        state = {
            "mean": mean,
            "cov": cov,
            "since_anchor": since[:, None],
            "held_control": held[:, None],
        }
        return mean, state, {}

    # --- a whole sequence -------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, 3] of a sequence (:mod:`laa_rl.estimators.ukf_sequence`)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        check_ages(inputs.age, self.age_key, self.control_model == "known")
        ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
        at_event = inputs.measurement[ev.env, ev.slot]
        z, event_force = at_event[:, :N_STATE], at_event[:, N_STATE]
        force = inputs.measurement[..., N_STATE]  # [N, T]: known: applied from t - 1 to t
        post_mean, post_cov = posterior_chain(self, ev, z, event_force, force)
        return propagate_to_slots(self, ev, post_mean, post_cov, event_force, force)
