"""Unscented Kalman filter for the cartpole with aged, intermittent packets.

The paper's UKF baseline (Evaluation, after Li et al. 2012), batched in float64 torch.
Filter state ``(theta, theta_dot, x_dot)`` -- the measured components, in the order of the
measurement ``y = (theta, theta_dot, x_dot, F)``; the cart position ``x`` does not enter
their dynamics and is set to 0 when calling the model. The model is
:func:`laa_rl.systems.cartpole.cartpole_step` (explicit Euler by default; pass
``integrator``), so filter and env never differ.

Unscented transform: Merwe scaled sigma points (``alpha``, ``beta``, ``kappa``; defaults
1, 2, 0), with the weights and the ``sqrt((n + lambda) P)`` (lower Cholesky; columns) of
filterpy's ``MerweScaledSigmaPoints``. Prediction = filterpy's ``UnscentedKalmanFilter.predict``
(``P = sum Wc (f(s) - m)(f(s) - m)^T + Q``). The measurement is the state part itself
(``H = I_3``, ``R = meas_var I``, 1e-9 by default: the paper's measurement is exact), so the
update draws sigma points from the prior at the stamp, for which the unscented update is
exactly the linear Kalman update ``K = P (P + R)^-1``, ``P+ = P - K (P + R) K^T``
(symmetrised).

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
posterior at ``s`` is computed from the prior at ``s`` and propagated to ``t`` with the model.
The module keeps, per env, a ring buffer of the filter's own mean and covariance for every
slot from the last stamp to now (rewritten by each catch-up, so the prior at ``s`` is a
lookup conditioned on everything received), and in ``"known"`` mode the applied controls.
The catch-up is one loop of ``max(t - s)`` steps per slot over the envs that received, masked
-- inherently sequential for a nonlinear model. Memory: ``N x C x (3 + 9 + 1) x 8`` bytes,
``C`` the longest gap since the last packet, rounded up to a power of two. One module
instance serves one batch of envs, called once per slot in order; ``is_init`` restarts an
env (mean y~(0), covariance ``R``). Stale packets (``s <= a``) are ignored or clamped as in
:class:`~laa_rl.estimators.KalmanFilterEstimator`.

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [3], ``cov`` [3, 3] (at slot ``t``),
``anchor_stamp`` [1] int64, ``slot`` [1] int64, ``held_control`` [1] (N). Estimates are
float64.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from laa_rl import keys
from laa_rl.estimators.base import (
    EstimatorBase,
    StepInputs,
    check_choice,
    inferred_stamp,
    where_rows,
)

State = dict[str, torch.Tensor]
CONTROL_MODELS = ("known", "held")
_F64 = torch.float64
N_STATE = 3


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[torch.Tensor, ...]:
    """(Wm, Wc, n + lambda) of Merwe's scaled sigma points (as filterpy computes them)."""
    lam = alpha**2 * (n + kappa) - n
    wm = torch.full((2 * n + 1,), 0.5 / (n + lam), dtype=_F64)
    wc = wm.clone()
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + (1 - alpha**2 + beta)
    return wm, wc, torch.tensor(n + lam, dtype=_F64)


class UKFEstimator(EstimatorBase):
    """Batched UKF with an infinite buffer for the cartpole (see the module docstring).

    Args:
        control_model: ``"known"`` (every force known: the age layer's ``known_control``
            mode) or ``"held"`` (the force of the last packet, held).
        dt, half_length, mass_cart, mass_pole, gravity, vel_limit, integrator: the model
            (as :class:`~laa_rl.systems.CartpoleEnv`; s, m, kg, kg, m/s^2, m/s).
        force_mag: force magnitude in N (only for the held-mode force uncertainty).
        process_var: ``Q = process_var I`` per slot.
        meas_var: ``R = meas_var I`` (> 0).
        alpha, beta, kappa: Merwe sigma-point parameters.
        age_key, out_key, stale: as :class:`~laa_rl.estimators.KalmanFilterEstimator`.
        step_fn: the model ``f(gym_state [..., 4], force [...], **kw)``; default
            :func:`laa_rl.systems.cartpole.cartpole_step`.
    """

    state_specs = {
        "mean": ((N_STATE,), _F64),
        "cov": ((N_STATE, N_STATE), _F64),
        "anchor_stamp": ((1,), torch.int64),
        "slot": ((1,), torch.int64),
        "held_control": ((1,), _F64),
    }
    #: slots the module-side history holds at first (doubled when a gap needs more)
    initial_capacity = 16

    def __init__(
        self,
        control_model: str = "known",
        *,
        dt: float = 0.01,
        force_mag: float = 10.0,
        half_length: float = 1.0,
        mass_cart: float = 5.0,
        mass_pole: float = 1.0,
        gravity: float = 9.8,
        vel_limit: float | None = 10.0,
        integrator: str = "euler",
        process_var: float = 1e-9,
        meas_var: float = 1e-9,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        age_key: str = keys.AGE,
        out_key: str = keys.ESTIMATE,
        stale: str = "ignore",
        step_fn: Callable[..., torch.Tensor] | None = None,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, ("ignore", "clamp"))
        check_choice("integrator", integrator, ("euler", "semi-implicit"))
        for name, val in (("meas_var", meas_var), ("alpha", alpha), ("dt", dt)):
            if not val > 0:
                raise ValueError(f"{name}={val} must be > 0")
        if not process_var >= 0:
            raise ValueError(f"process_var={process_var} must be >= 0")
        super().__init__(N_STATE + 1, N_STATE, age_key, out_key)
        if step_fn is None:
            from laa_rl.systems.cartpole import cartpole_step as step_fn
        self.step_fn = step_fn
        self.model_kwargs = dict(
            dt=dt,
            half_length=half_length,
            mass_cart=mass_cart,
            mass_pole=mass_pole,
            gravity=gravity,
            vel_limit=vel_limit,
            integrator=integrator,
        )
        self.control_model, self.stale = control_model, stale
        self.wm, self.wc, self.spread = merwe_weights(N_STATE, alpha, beta, kappa)
        self.R = meas_var * torch.eye(N_STATE, dtype=_F64)
        self.Q = process_var * torch.eye(N_STATE, dtype=_F64)
        if control_model == "held":
            b = self._force_response()
            self.Q = self.Q + 2 * force_mag**2 * b[:, None] * b[None, :]
        self._hist_m: torch.Tensor | None = None  # [N, C, 3]
        self._hist_p: torch.Tensor | None = None  # [N, C, 3, 3]
        self._ctrl: torch.Tensor | None = None  # [N, C], force applied at slot k (known)

    # --- model --------------------------------------------------------------------------
    def fx(self, state: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
        """One slot of the model on filter states ``(theta, theta_dot, x_dot)`` [..., 3]."""
        th, thd, xd = state.unbind(-1)
        gym = torch.stack([torch.zeros_like(th), xd, th, thd], -1)
        nxt = self.step_fn(gym, force, **self.model_kwargs)
        return torch.stack([nxt[..., 2], nxt[..., 3], nxt[..., 1]], -1)

    def _force_response(self) -> torch.Tensor:
        rest = torch.zeros(2, N_STATE, dtype=_F64)
        out = self.fx(rest, torch.tensor([1.0, -1.0], dtype=_F64))
        return (out[0] - out[1]) / 2.0

    def predict(
        self, mean: torch.Tensor, cov: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented prediction of one slot: mean [K, 3], cov [K, 3, 3], force [K]."""
        chol = torch.linalg.cholesky(self.spread * cov)  # columns = sigma offsets
        offs = chol.mT  # [K, 3, 3], row k = column k of chol
        sig = torch.cat([mean[:, None], mean[:, None] + offs, mean[:, None] - offs], 1)
        sf = self.fx(sig, force[:, None])
        m = torch.einsum("s,ksi->ki", self.wm, sf)
        dev = sf - m[:, None]
        p = (dev * self.wc[None, :, None]).mT @ dev
        return m, 0.5 * (p + p.mT) + self.Q

    def update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Update with an exact-ish measurement of the state (H = I)."""
        s = cov + self.R
        gain = torch.linalg.solve(s, cov).mT
        m = mean + ((z - mean)[:, None, :] @ gain.mT)[:, 0]
        p = cov - gain @ s @ gain.mT
        return m, 0.5 * (p + p.mT)

    # --- module-side history ------------------------------------------------------------
    def _ensure_history(
        self, n_env: int, need: int, last: torch.Tensor, init: torch.Tensor
    ) -> None:
        if self._hist_m is None or self._hist_m.shape[0] != n_env:
            if not bool(init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            cap = self.initial_capacity
            self._hist_m = torch.zeros(n_env, cap, N_STATE, dtype=_F64)
            self._hist_p = torch.zeros(n_env, cap, N_STATE, N_STATE, dtype=_F64)
            self._ctrl = torch.zeros(n_env, cap, dtype=_F64)
        cap = self._hist_m.shape[1]
        if need <= cap:
            return
        new_cap = cap
        while new_cap < need:
            new_cap *= 2
        slots = last[:, None] - torch.arange(cap)[None, :]
        rows = torch.arange(n_env)[:, None].expand_as(slots)
        ok = slots >= 0
        r, old_i, new_i = rows[ok], slots[ok] % cap, slots[ok] % new_cap
        for name in ("_hist_m", "_hist_p", "_ctrl"):
            old = getattr(self, name)
            new = old.new_zeros(n_env, new_cap, *old.shape[2:])
            new[r, new_i] = old[r, old_i]
            setattr(self, name, new)

    def _catch_up(
        self,
        rows: torch.Tensor,
        stamp: torch.Tensor,
        slot: torch.Tensor,
        mean: torch.Tensor,
        cov: torch.Tensor,
        held: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Propagate posteriors at ``stamp`` [K] to ``slot`` [K], writing the history."""
        lag = slot - stamp
        cap = self._hist_m.shape[1]
        for j in range(int(lag.max())):
            act = lag > j
            k = stamp + j  # step k -> k + 1
            force = self._ctrl[rows, k % cap] if self.control_model == "known" else held
            m_new, p_new = self.predict(mean, cov, force)
            mean, cov = where_rows(act, m_new, mean), where_rows(act, p_new, cov)
            idx = (k + 1) % cap
            r_act, i_act = rows[act], idx[act]
            self._hist_m[r_act, i_act] = m_new[act]
            self._hist_p[r_act, i_act] = p_new[act]
        return mean, cov

    # --- one slot -----------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        init = inp.is_init
        n_env = init.shape[0]
        z, u_in = inp.measurement[:, :N_STATE], inp.measurement[:, N_STATE]
        zero = torch.zeros_like(st["slot"][:, 0])
        slot = torch.where(init, zero, st["slot"][:, 0] + 1)
        anchor = torch.where(init, zero, st["anchor_stamp"][:, 0])
        held = torch.where(init, u_in, st["held_control"][:, 0])
        r_full = self.R.expand(n_env, N_STATE, N_STATE)
        mean = where_rows(init, z, st["mean"])
        cov = where_rows(init, r_full, st["cov"])
        if self.control_model == "known" and bool((inp.age[:, 1] != 0).any()):
            raise ValueError("control_model='known' needs control age 0 (known_control mode)")
        self._ensure_history(n_env, int((slot - anchor).max()) + 1, slot - 1, init)
        cap = self._hist_m.shape[1]
        env = torch.arange(n_env)

        force = u_in if self.control_model == "known" else held  # moves t-1 -> t
        self._ctrl[env, (slot - 1).clamp_min(0) % cap] = u_in
        pred_m, pred_p = self.predict(mean, cov, force)
        mean, cov = where_rows(init, mean, pred_m), where_rows(init, cov, pred_p)
        self._hist_m[env, slot % cap] = mean
        self._hist_p[env, slot % cap] = cov

        stamp = inferred_stamp(slot, inp.age)
        if self.stale == "clamp":
            stamp = torch.maximum(stamp, torch.minimum(anchor + 1, slot))
        new = inp.received & ~init & (stamp > anchor)
        if bool(new.any()):
            rows = env[new]
            s = stamp[new]
            post_m, post_p = self.update(
                self._hist_m[rows, s % cap], self._hist_p[rows, s % cap], z[new]
            )
            self._hist_m[rows, s % cap], self._hist_p[rows, s % cap] = post_m, post_p
            held = torch.where(new, u_in, held)
            cur_m, cur_p = self._catch_up(rows, s, slot[new], post_m, post_p, held[new])
            mean, cov = mean.index_put((rows,), cur_m), cov.index_put((rows,), cur_p)
            anchor = torch.where(new, stamp, anchor)
        state = {
            "mean": mean,
            "cov": cov,
            "anchor_stamp": anchor[:, None],
            "slot": slot[:, None],
            "held_control": held[:, None],
        }
        return mean, state, {}
