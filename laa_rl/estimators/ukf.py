"""Unscented Kalman filter for any model given as torch callables, with aged, intermittent
packets.

The paper's UKF baseline (Evaluation, after Li et al. 2012), batched in float64 torch, for a
model ``x(t+1) = f(x(t), u(t), dt)`` (filterpy's ``fx``) of the state part of the
measurement ``y = [x, u]``: the first ``target_dim`` components are the state, measured
directly (``hx`` the identity, ``R = meas_var I``, 1e-9 by default: the paper's measurement is
exact), the rest the control. The model is a
:class:`~laa_rl.estimators.filtering.transition_model.TransitionModel` (built from
``transition``, or given as ``model``); the paper's cartpole is
:class:`~laa_rl.estimators.filtering.cartpole_unscented.CartpoleModel` (the default, state
``(theta, theta_dot, x_dot)``, control the force: :func:`laa_rl.systems.cartpole.cartpole_step`
with the filter's :class:`~laa_rl.systems.params.CartpoleParams`, by default the env's), which
brings its own fast predictions; Pendulum-v1's is
:func:`laa_rl.systems.pendulum.pendulum_step`.

Where each part lives (:mod:`laa_rl.estimators.filtering`):

* sigma points and weights: Merwe's scaled points (``alpha``, ``beta``, ``kappa``; defaults
  1, 2, 0), :mod:`~laa_rl.estimators.filtering.sigma_points`;
* the prediction, filterpy's ``UnscentedKalmanFilter.predict`` (``P = sum Wc (f(X) - m)
  (f(X) - m)^T + Q``): the model's row and column predictors
  (:mod:`~laa_rl.estimators.filtering.transition_model`; the cartpole's in
  :mod:`~laa_rl.estimators.filtering.cartpole_unscented`);
* the update: the measurement is the state part itself and the update draws sigma points
  from the prior at the stamp, for which the unscented update is exactly the linear Kalman
  update ``K = P (P + R)^-1``, ``P+ = P - K (P + R) K^T``
  (:func:`~laa_rl.estimators.filtering.kalman_equations.update`, ``joseph=False``);
* the module-side history and the catch-up: :mod:`laa_rl.estimators.ukf_history`;
* the packets of a whole sequence: :mod:`laa_rl.estimators.packet_events`.

Process noise: ``Q = process_var I`` (1e-9 by default: the paper's cartpole has none; it keeps
``P`` positive definite over long outages), or a given ``[n, n]`` matrix. Control models:

``"known"``
    every applied control is known: under the age layer's ``known_control`` mode the control
    part of y~(t) is u(t-1) with age 0 (a non-zero control age raises ``ValueError``); the
    module keeps the controls since the anchor, so a catch-up re-applies each.
``"held"``
    the control of the last packet used is applied between packets, and ``control_var b b^T``
    is added to ``Q``, ``b`` the one-slot response to a unit control at ``linearize_at``
    (default zeros; central difference of the model) and ``control_var`` the variance of the
    unknown change of control (the model's default: 0, the cartpole's ``2 force_mag^2``) --
    a constant, documented approximation of the state-dependent control uncertainty.

Aged measurements (as the paper modifies the UKF): between packets the filter predicts;
when a packet of stamp ``s = t - round(age)`` newer than the last one arrives at ``t``, the
posterior at ``s`` is computed from the prior at ``s`` (looked up in the history) and
predicted to ``t`` with the model (the catch-up). A packet of age 0 is applied after the
one-slot prediction. Stale packets (``s <= a``) are ignored or clamped as in
:class:`~laa_rl.estimators.KalmanFilterEstimator`; a negative age raises ``ValueError``.
``is_init`` restarts an env (mean y~(0), covariance ``R``). A covariance that loses
positive definiteness raises ``torch.linalg.LinAlgError`` (checked once per slot).

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [n], ``cov`` [n, n] (at slot ``t``),
``since_anchor`` [1] int64 (``t - a``, slots since the newest stamp used), ``held_control``
[m]. Estimates are float64.

Whole sequences (``stale="ignore"``): the same filter reordered with the packet events of
:func:`~laa_rl.estimators.packet_events.packet_events`: :meth:`UKFEstimator._posterior_chain`
runs the filter in stamp order (one unscented prediction a slot for every env, an update
where some env has an event with that stamp), giving every event's posterior at its stamp;
:meth:`UKFEstimator._estimates` predicts every posterior over the slots it serves,
``[d_k, d_{k+1})``, all events at once in blocks sorted by length (the rows still going at
step ``j`` are a prefix), with the model's column predictor: the sequential depth is paid
once per block instead of once per slot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.filtering.cartpole_unscented import CartpoleModel
from laa_rl.estimators.filtering.kalman_equations import update
from laa_rl.estimators.filtering.packets import STALE_POLICIES, check_ages, packet_lag, usable
from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints, merwe_weights
from laa_rl.estimators.filtering.transition_model import (
    Transition,
    TransitionModel,
    check_factorizations,
    not_positive_definite,
)
from laa_rl.estimators.packet_events import PacketEvents, packet_events
from laa_rl.estimators.ukf_history import RING_NAMES, UnscentedHistory
from laa_rl.systems.params import CartpoleParams, with_overrides

__all__ = ["CONTROL_MODELS", "UKFEstimator", "merwe_weights"]

State = dict[str, torch.Tensor]
CONTROL_MODELS = ("known", "held")
_F64 = torch.float64


class UKFEstimator(EstimatorBase):
    """Batched UKF with an infinite buffer for a model given as torch callables (see the
    module docstring); by default the paper's cartpole.

    Args:
        control_model: ``"known"`` (every control known: the age layer's ``known_control``
            mode) or ``"held"`` (the control of the last packet, held).
        transition: ``f(x [..., n], u [..., m], dt) -> x' [..., n]`` in torch (filterpy's
            ``fx``), batched over leading dims; ``None``: the model is ``model``, else the
            cartpole of ``params``.
        target_dim: ``n``, the state part of y (its first components); needed with
            ``transition``, checked otherwise.
        measurement_dim: the size of y (``n + m``); default ``n + 1`` with ``transition``.
        dt: slot length, s, passed to ``transition`` (default 1).
        model: a :class:`~laa_rl.estimators.filtering.transition_model.TransitionModel`
            (instead of ``transition``: a model with its own fast predictions).
        params: the cartpole's physics when neither ``transition`` nor ``model`` is given
            (:class:`~laa_rl.systems.params.CartpoleParams` or a mapping of its fields,
            e.g. a system config's ``env`` block; default: the paper's).
        process_var: ``Q = process_var I`` per slot, or a ``[n, n]`` matrix ``Q``.
        control_var: variance of the unknown control change (``"held"``; default: the
            model's ``default_control_var``).
        linearize_at: the state at which ``b`` (the control response) is taken (zeros).
        meas_var: ``R = meas_var I`` (> 0).
        alpha, beta, kappa: Merwe sigma-point parameters.
        age_key, out_key, stale: as :class:`~laa_rl.estimators.KalmanFilterEstimator`.
        measurement_key, received_key, is_init_key, default_recurrent_mode: as every
            estimator (:class:`~laa_rl.estimators.base.EstimatorBase`).

    Examples:
        A constant-velocity model of ``(position, velocity)`` with an acceleration as
        control, on hand-made inputs of two slots (a restart, then a fresh packet):

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from laa_rl.estimators import UKFEstimator
        >>> def move(x, u, dt):
        ...     p, v = x[..., 0], x[..., 1]
        ...     return torch.stack([p + dt * v, v + dt * u[..., 0]], -1)
        >>> ukf = UKFEstimator("known", transition=move, target_dim=2, dt=0.1)
        >>> inputs = TensorDict(
        ...     {
        ...         "received_measurement": torch.tensor([[[0.0, 1.0, 0.0], [0.1, 1.0, 0.0]]]),
        ...         "age": torch.zeros(1, 2, 2),
        ...         "received": torch.tensor([[[False], [True]]]),
        ...         "is_init": torch.tensor([[[True], [False]]]),
        ...     },
        ...     [1, 2],
        ... )
        >>> ukf.filter_sequence(inputs)["estimate"].shape
        torch.Size([1, 2, 2])

        The paper's cartpole with the force held between packets, on custom keys:

        >>> cartpole = UKFEstimator("held", measurement_key=("net", "y"), out_key="est")
        >>> cartpole.in_keys[0], cartpole.target_dim, cartpole.measurement_dim
        (('net', 'y'), 3, 4)
    """

    #: slots the module-side history holds at first (doubled when a gap needs more)
    initial_capacity = 16
    fast_sequence = True
    #: events propagated together by the whole-sequence path
    block_rows = 16384

    def __init__(
        self,
        control_model: str = "known",
        *,
        transition: Transition | None = None,
        target_dim: int | None = None,
        measurement_dim: int | None = None,
        dt: float | None = None,
        model: TransitionModel | None = None,
        params: CartpoleParams | Mapping[str, Any] | None = None,
        process_var: float | Sequence | torch.Tensor = 1e-9,
        control_var: float | None = None,
        linearize_at: Sequence[float] | None = None,
        meas_var: float = 1e-9,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        stale: str = "ignore",
        **keys_and_mode: Any,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, STALE_POLICIES)
        check_positive("meas_var", meas_var)
        self.model = self._model_of(transition, model, params, target_dim, measurement_dim, dt)
        n, m = self.model.state_dim, self.model.control_dim
        self.params = getattr(self.model, "params", None)
        self.state_specs = {
            "mean": ((n,), _F64),
            "cov": ((n, n), _F64),
            "since_anchor": ((1,), torch.int64),
            "held_control": ((m,), _F64),
        }
        super().__init__(n + m, n, age_key, out_key, **keys_and_mode)
        self.control_model, self.stale = control_model, stale
        self.n, self.m = n, m
        self.points = MerweScaledSigmaPoints(n, alpha, beta, kappa)
        self.meas_var = float(meas_var)
        self.R = meas_var * torch.eye(n, dtype=_F64)
        self.Q = _process_noise(process_var, n)
        control_var = self.model.default_control_var if control_var is None else control_var
        check_positive("control_var", control_var, allow_zero=True)
        if control_model == "held" and control_var > 0 and m > 0:
            b = self.model.control_response(linearize_at)
            self.Q = self.Q + control_var * b @ b.mT
        self.row_predict = self.model.row_predictor(self.points, self.Q)
        self.column_predict = self.model.column_predictor(self.points, self.Q)
        self.history = UnscentedHistory(self.row_predict, n, m, self.initial_capacity)

    #: the entries of :meth:`history_state` whose leading dim is a ring's capacity
    history_rings = RING_NAMES

    def history_state(self) -> dict[str, torch.Tensor]:
        """The module-side history (what the tensordict state does not hold) as tensors: the
        rings of priors ``mean`` ``[C, N, n]``, ``cov`` ``[C, N, n, n]`` and applied controls
        ``control`` ``[C, N, m]`` (``[0, 0, ...]`` before the first slot), the call counter
        and the lag bound. A module given it by :meth:`load_history_state` continues
        exactly as this one."""
        return self.history.state()

    def load_history_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`history_state`."""
        self.history.load_state(dict(state))

    @staticmethod
    def _model_of(
        transition: Transition | None,
        model: TransitionModel | None,
        params: CartpoleParams | Mapping[str, Any] | None,
        target_dim: int | None,
        measurement_dim: int | None,
        dt: float | None,
    ) -> TransitionModel:
        """The filter's model from the arguments (see the class docstring)."""
        given = [k for k, v in (("transition", transition), ("model", model)) if v is not None]
        if len(given) > 1 or (given and params is not None):
            raise ValueError(
                f"give one of transition, model or params (the cartpole's), got "
                f"{[*given, 'params'] if params is not None else given}"
            )
        if transition is not None:
            if target_dim is None:
                raise ValueError("transition needs target_dim (the state part of y)")
            m = 1 if measurement_dim is None else int(measurement_dim) - int(target_dim)
            if m < 0:
                raise ValueError(
                    f"need target_dim={target_dim} <= measurement_dim={measurement_dim}"
                )
            return TransitionModel(transition, target_dim, m, 1.0 if dt is None else dt)
        if model is None:
            if isinstance(params, Mapping):
                params = with_overrides(CartpoleParams, None, params)
            model = CartpoleModel(with_overrides(CartpoleParams, params, {}))
        sizes = (model.state_dim, model.state_dim + model.control_dim, model.dt)
        for name, value, want in zip(
            ("target_dim", "measurement_dim", "dt"),
            (target_dim, measurement_dim, dt),
            sizes,
            strict=True,
        ):
            if value is not None and value != want:
                raise ValueError(f"{name}={value} differs from the model's {want}")
        return model

    def predict(
        self, mean: torch.Tensor, cov: torch.Tensor, control: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented prediction of one slot: mean [K, n], cov [K, n, n], control [K, m]."""
        return self.row_predict.predict(mean, cov, control)

    def update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Update with a measurement of the state (``H = I``): mean, z [K, n], cov [K, n, n]."""
        post_mean, post_cov = update(
            mean[:, :, None], cov, z[:, :, None], self.meas_var, joseph=False
        )
        return post_mean[:, :, 0], post_cov

    # --- one slot -----------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, self.control_model == "known")
        n = self.n
        init = inp.is_init
        z, control_in = inp.measurement[:, :n], inp.measurement[:, n:]
        any_init = bool(init.any())
        since = st["since_anchor"][:, 0] + 1
        held, mean, cov = st["held_control"], st["mean"], st["cov"]
        if any_init:  # restart from y~(0): mean z, covariance R, age 0
            since = since.masked_fill(init, 0)
            held = where_rows(init, control_in, held)
            mean = where_rows(init, z, mean)
            cov = where_rows(init, self.R.expand(init.shape[0], n, n), cov)
        history = self.history
        history.next_call(since, init, control_in)  # known: control_in moved t - 1 -> t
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
                    0, aged_rows, control_in.index_select(0, aged_rows)
                )
            held = held.index_copy(0, rows, control_in.index_select(0, rows))
            since = since.index_copy(0, rows, lag_rows)
        catch_up_control = held_in_catch_up if self.control_model == "held" else None
        mean, cov = history.catch_up(steps, start_mean, start_cov, catch_up_control)
        if fresh is not None and fresh.numel():
            picked = (t.index_select(0, fresh) for t in (mean, cov, z))
            post_mean, post_cov = self.update(*picked)
            mean = mean.index_copy(0, fresh, post_mean)
            cov = cov.index_copy(0, fresh, post_cov)
        history.record(mean, cov)
        state = {"mean": mean, "cov": cov, "since_anchor": since[:, None], "held_control": held}
        return mean, state, {}

    # --- a whole sequence -------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, n] of a sequence (see the module docstring)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        check_ages(inputs.age, self.age_key, self.control_model == "known")
        ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
        at_event = inputs.measurement[ev.env, ev.slot]
        z, event_control = at_event[:, : self.n], at_event[:, self.n :]
        control = inputs.measurement[..., self.n :]  # [N, T, m]: known: from t - 1 to t
        post_mean, post_cov = self._posterior_chain(ev, z, event_control, control)
        return self._estimates(ev, post_mean, post_cov, event_control, control)

    def _posterior_chain(
        self,
        ev: PacketEvents,
        z: torch.Tensor,
        event_control: torch.Tensor,
        control: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The posteriors at the events' stamps, ``[M, n]`` and ``[M, n, n]``: ``z`` [M, n]
        and ``event_control`` [M, m] are each event's measurement (its control held after
        it), ``control`` [N, T, m] the control applied from ``t - 1`` to ``t`` (known)."""
        n_env, t_len = ev.latest.shape
        n = self.n
        by_stamp = torch.argsort(ev.stamp, stable=True)
        groups = torch.split(by_stamp, torch.bincount(ev.stamp, minlength=t_len).tolist())
        first = groups[0]  # every env restarts at slot 0 (stamp 0)
        mean_chol = z.new_empty(n_env, n, n + 1)  # the mean, then a work space
        mean = mean_chol[:, :, 0]
        mean[ev.env[first]] = z[first]
        restart_cov = self.R.expand(n_env, n, n)
        cov = restart_cov.clone()
        held = torch.empty_like(control[:, 0])
        held[ev.env[first]] = event_control[first]
        post_mean, post_cov = z.new_empty(z.shape[0], n), z.new_empty(z.shape[0], n, n)
        post_mean[first], post_cov[first] = z[first], self.R
        known = self.control_model == "known"
        infos: list[torch.Tensor] = []
        for stamp in range(1, t_len):
            applied = control[:, stamp] if known else held
            self.row_predict(mean_chol, cov, applied, mean, cov, infos)
            ids = groups[stamp]
            if ids.numel() == 0:
                continue
            rows = ev.env.index_select(0, ids)
            z_ids = z.index_select(0, ids)
            new_mean, new_cov = self.update(
                mean.index_select(0, rows), cov.index_select(0, rows), z_ids
            )
            restart = ev.is_init.index_select(0, ids)
            if bool(restart.any()):
                new_mean = where_rows(restart, z_ids, new_mean)
                new_cov = where_rows(restart, restart_cov[: ids.numel()], new_cov)
            mean[rows], cov[rows] = new_mean, new_cov
            held[rows] = event_control.index_select(0, ids)
            post_mean[ids], post_cov[ids] = new_mean, new_cov
        check_factorizations(infos)
        return post_mean, post_cov

    def _estimates(
        self,
        ev: PacketEvents,
        post_mean: torch.Tensor,
        post_cov: torch.Tensor,
        event_control: torch.Tensor,
        control: torch.Tensor,
    ) -> torch.Tensor:
        """Every event's posterior predicted over the slots it serves, in blocks of
        :attr:`block_rows` events sorted by length; the estimates ``[N, T, n]``."""
        n_env, t_len = ev.latest.shape
        out = post_mean.new_empty(n_env * t_len, self.n)
        steps = ev.next_slot - 1 - ev.stamp  # predictions of each event
        first_out = ev.slot - ev.stamp  # its first output step: the age at delivery
        base = ev.env * t_len + ev.stamp  # flat index of its stamp
        control_flat = control.reshape(n_env * t_len, -1)
        known = self.control_model == "known"
        for block in torch.split(torch.argsort(steps, descending=True), self.block_rows):
            block_steps, block_base, block_first = steps[block], base[block], first_out[block]
            depth = int(block_steps[0])
            # rows still going at step j (a prefix): those with steps >= j
            active = torch.bincount(block_steps, minlength=depth + 1).flip(0).cumsum(0).flip(0)
            active = active.tolist()
            mean = post_mean[block].T.contiguous()  # [n, B]
            cov = post_cov[block].permute(1, 2, 0).contiguous()  # [n, n, B]
            now = block_first == 0
            out[block_base[now]] = mean[:, now].T
            held = event_control[block]
            for j in range(1, depth + 1):
                k = active[j]
                applied = control_flat[block_base[:k] + j] if known else held[:k]
                mean[:, :k], cov[:, :, :k] = self.column_predict(
                    mean[:, :k], cov[:, :, :k], applied
                )
                serving = (block_first[:k] <= j).nonzero()[:, 0]
                out[block_base[serving] + j] = mean[:, serving].T
            if not bool(torch.isfinite(mean).all()):  # a covariance that is not PD
                raise not_positive_definite()
        return out.view(n_env, t_len, self.n)


def _process_noise(process_var: float | Sequence | torch.Tensor, n: int) -> torch.Tensor:
    """``Q`` [n, n]: ``process_var I`` for a number, else the matrix given."""
    if isinstance(process_var, (int, float)):
        check_positive("process_var", process_var, allow_zero=True)
        return process_var * torch.eye(n, dtype=_F64)
    q = torch.as_tensor(process_var, dtype=_F64)
    if q.shape != (n, n):
        raise ValueError(f"process_var as a matrix must be [{n}, {n}], got {list(q.shape)}")
    return q
