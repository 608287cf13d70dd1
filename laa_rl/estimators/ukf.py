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
The module keeps a ring buffer of the filter's own mean and covariance for every slot
from each env's last stamp to now (rewritten by each catch-up, so the prior at ``s`` is a
lookup conditioned on everything received), and in ``"known"`` mode the applied controls;
the rings are indexed by the module's call counter, so lookups go by lag ``t - s``.

Cost. Each slot is one loop of ``D = max(t - s)`` unscented steps (``D = 1`` when nobody
receives a packet older than the slot): every env needs ``steps_i`` steps ending now (``1``:
the one-slot prediction; ``t - s`` after a packet of stamp ``s``; ``0`` at ``is_init``), so
the rows are sorted by ``steps_i`` and the rows still active at step ``j`` are a prefix,
processed as contiguous slices of a ``[D + 1, N]`` work space (no masks, no per-step
gathers); the history is written back once per slot. One unscented step is six torch ops
around one call of the model on all ``[K, 7, 4]`` sigma points (Cholesky, sigma points and
moments as matmuls with constant maps, ``P = Y Y^T + Q`` as one ``baddbmm``), so its cost is
dominated by the model call. The sequential depth ``D`` is inherent to a nonlinear model.
A packet of age 0 is applied after the one-slot prediction, as in the per-slot algorithm.
Memory: ``2 x N x C x (3 + 9) x 8 + N x C x 8`` bytes, ``C`` the longest gap since the last
packet, rounded up to a power of two. One module instance serves one batch of envs, called
once per slot in order; ``is_init`` restarts an env (mean y~(0), covariance ``R``). Stale
packets (``s <= a``) are ignored or clamped as in
:class:`~laa_rl.estimators.KalmanFilterEstimator`. A covariance that loses positive
definiteness raises ``torch.linalg.LinAlgError`` (checked once per slot).

Whole sequences (:meth:`~laa_rl.estimators.base.EstimatorBase.filter_sequence`, what the
evaluation uses; ``stale="ignore"``): the same filter reordered
(:mod:`laa_rl.estimators.sequence`). First the chain of posteriors, in stamp order: one
unscented step a slot for all envs, plus an update where some env has a packet with that
stamp. Then every event's posterior is propagated to the slots it serves, all events at once
in blocks sorted by length (the rows still going at step ``j`` are a prefix), so the
sequential depth is paid once per block instead of once per slot, on large batches.

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [3], ``cov`` [3, 3] (at slot ``t``),
``since_anchor`` [1] int64 (``t - a``, slots since the newest stamp used), ``held_control``
[1] (N). Estimates are float64.
"""

from __future__ import annotations

import torch

from laa_rl import keys
from laa_rl.estimators.base import (
    EstimatorBase,
    StepInputs,
    check_choice,
    where_rows,
)
from laa_rl.estimators.sequence import PacketEvents, packet_events
from laa_rl.systems.cartpole import cartpole_accelerations, cartpole_integrate, cartpole_step
from laa_rl.systems.params import CartpoleParams, with_overrides

State = dict[str, torch.Tensor]
CONTROL_MODELS = ("known", "held")
_F64 = torch.float64
N_STATE = 3


def _ut_maps(
    wm: torch.Tensor, wc: torch.Tensor, spread: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Constant linear maps of the unscented step (filter order f = (theta, theta_dot, x_dot),
    gym order g = (x, x_dot, theta, theta_dot), x = 0).

    * ``sigma_map`` [3 * 4, 4 * 7]: ``[mean | L]`` ([3, 4], ``L`` the lower Cholesky factor of
      ``P``) -> the 7 sigma points in gym order, component-major ``[4, 7]``:
      ``x``, ``x + sqrt(n + lambda) L[:, k]``, ``x - sqrt(n + lambda) L[:, k]`` (filterpy).
    * ``stats_map`` [7 * 4, 3 + 3 * 7]: propagated points ``[7, 4]`` -> the mean ``sum Wm f(s)``
      and ``Y = (f(s) - m) sqrt|Wc|`` ([3, 7]), so ``P = Y diag(sign Wc) Y^T + Q``.
    """
    n_sig = 2 * N_STATE + 1
    gym_of = (2, 3, 1)  # gym index of theta, theta_dot, x_dot
    coef = torch.zeros(n_sig, N_STATE + 1, dtype=_F64)  # sigma s = coef[s] @ [mean, L cols]
    coef[:, 0] = 1.0
    root = torch.sqrt(spread)
    for k in range(N_STATE):
        coef[1 + k, 1 + k], coef[1 + N_STATE + k, 1 + k] = root, -root
    sigma_map = torch.zeros(N_STATE, N_STATE + 1, 4, n_sig, dtype=_F64)
    for i, gi in enumerate(gym_of):
        sigma_map[i, :, gi, :] = coef.mT
    center = torch.eye(n_sig, dtype=_F64) - wm[None, :]  # dev_s' = sum_s center[s', s] f_s
    scaled = wc.abs().sqrt()[:, None] * center
    stats_map = torch.zeros(n_sig, 4, N_STATE + N_STATE * n_sig, dtype=_F64)
    for i, gi in enumerate(gym_of):
        stats_map[:, gi, i] = wm
        stats_map[:, gi, N_STATE + i * n_sig : N_STATE + (i + 1) * n_sig] = scaled.mT
    sign = torch.sign(wc)
    wsign = None if bool((sign > 0).all()) else sign
    return (
        sigma_map.reshape(N_STATE * (N_STATE + 1), 4 * n_sig),
        stats_map.reshape(n_sig * 4, -1),
        wsign,
    )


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
        check_choice("stale", stale, ("ignore", "clamp"))
        self.params = with_overrides(CartpoleParams, params, overrides)
        for name, val in (("meas_var", meas_var), ("alpha", alpha)):
            if not val > 0:
                raise ValueError(f"{name}={val} must be > 0")
        if not process_var >= 0:
            raise ValueError(f"process_var={process_var} must be >= 0")
        super().__init__(N_STATE + 1, N_STATE, age_key, out_key)
        force_mag = self.params.force_mag
        self.control_model, self.stale = control_model, stale
        self.wm, self.wc, self.spread = merwe_weights(N_STATE, alpha, beta, kappa)
        self.R = meas_var * torch.eye(N_STATE, dtype=_F64)
        self.Q = process_var * torch.eye(N_STATE, dtype=_F64)
        if control_model == "held":
            b = self._force_response()
            self.Q = self.Q + 2 * force_mag**2 * b[:, None] * b[None, :]
        self._sigma_map, self._stats_map, self._wsign = _ut_maps(self.wm, self.wc, self.spread)
        # the whole-sequence step's constants (see _unscented_columns)
        self._root = float(self.spread.sqrt())
        self._q_column = self.Q.reshape(-1, 1)
        # sigma point -> its distinct (theta, theta_dot) point of 5; the weights over those 5
        # (Wm, Wc summed over the points each stands for) and the [5, 7] map that sums the
        # Wc-weighted x_dot deviations likewise
        self._point_of = torch.tensor([0, 1, 2, 0, 3, 4, 0])
        merge = torch.zeros(5, 2 * N_STATE + 1, dtype=_F64)
        merge[self._point_of, torch.arange(2 * N_STATE + 1)] = 1.0
        self._merged_weights = (merge @ self.wm, merge @ self.wc, merge * self.wc)
        self._calls = 0  # module call counter: the clock of the rings below
        self._since_bound = 0  # python upper bound of max(since_anchor)
        self._hist_m: torch.Tensor | None = None  # [C, N, 3], mean at call k % C
        self._hist_p: torch.Tensor | None = None  # [C, N, 3, 3]
        self._ctrl: torch.Tensor | None = None  # [C, N], force applied from call k to k + 1
        self._buf_mc: torch.Tensor | None = None  # [D + 1, N, 3, 4] catch-up work space
        self._buf_p: torch.Tensor | None = None  # [D + 1, N, 3, 3]

    # --- model --------------------------------------------------------------------------
    def fx(self, state: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
        """One slot of the model on filter states ``(theta, theta_dot, x_dot)`` [..., 3]."""
        th, thd, xd = state.unbind(-1)
        gym = torch.stack([torch.zeros_like(th), xd, th, thd], -1)
        nxt = cartpole_step(gym, force, self.params)
        return torch.stack([nxt[..., 2], nxt[..., 3], nxt[..., 1]], -1)

    def _force_response(self) -> torch.Tensor:
        rest = torch.zeros(2, N_STATE, dtype=_F64)
        out = self.fx(rest, torch.tensor([1.0, -1.0], dtype=_F64))
        return (out[0] - out[1]) / 2.0

    def _unscented(
        self,
        mean_l: torch.Tensor,
        cov: torch.Tensor,
        force: torch.Tensor,
        out_m: torch.Tensor,
        out_p: torch.Tensor,
        infos: list[torch.Tensor],
    ) -> None:
        """One unscented prediction of ``K`` rows into ``out_m`` [K, 3], ``out_p`` [K, 3, 3].

        ``mean_l`` [K, 3, 4] holds the mean in column 0; the Cholesky factor of ``cov`` is
        written into the other columns (work space, so no concatenation). ``force`` is
        ``[K, 7]``, one per sigma point (an expanded view: the model needs no broadcasting).

        Seven torch ops around the model: Cholesky (unchecked; ``info`` goes to ``infos``),
        copied next to the mean, ``[mean | L]`` -> sigma points (one matmul with a constant
        map), the model on all 7 points at once ([K, 7, 4], gym order), points -> mean and
        scaled deviations (one matmul), ``P = Y Y^T + Q`` (one ``baddbmm``).
        """
        k = mean_l.shape[0]
        chol, info = torch.linalg.cholesky_ex(cov)
        infos.append(info)
        mean_l[:, :, 1:].copy_(chol)
        sig = (mean_l.view(k, -1) @ self._sigma_map).view(k, 4, -1)
        nxt = cartpole_step(sig.mT, force, self.params)
        stats = nxt.reshape(k, -1) @ self._stats_map
        out_m.copy_(stats[:, :N_STATE])
        y = stats[:, N_STATE:].view(k, N_STATE, -1)
        y_left = y if self._wsign is None else y * self._wsign
        torch.baddbmm(self.Q, y_left, y.mT, out=out_p)

    @staticmethod
    def _check_infos(infos: list[torch.Tensor]) -> None:
        if infos and bool(torch.cat(infos).any()):
            raise torch.linalg.LinAlgError(
                "UKF covariance lost positive definiteness (Cholesky failed); "
                "increase process_var or meas_var"
            )

    def predict(
        self, mean: torch.Tensor, cov: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Unscented prediction of one slot: mean [K, 3], cov [K, 3, 3], force [K]."""
        out_m, out_p, infos = torch.empty_like(mean), torch.empty_like(cov), []
        mean_l = mean.new_empty(mean.shape[0], N_STATE, N_STATE + 1)
        mean_l[:, :, 0] = mean
        force = force.to(_F64)[:, None].expand(-1, 2 * N_STATE + 1)
        self._unscented(mean_l, cov, force, out_m, out_p, infos)
        self._check_infos(infos)
        return out_m, out_p

    def update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Update with an exact-ish measurement of the state (H = I)."""
        s = cov + self.R
        gain = torch.linalg.solve_ex(s, cov)[0].mT
        m = torch.baddbmm(mean[:, :, None], gain, (z - mean)[:, :, None])[:, :, 0]
        p = torch.baddbmm(cov, torch.bmm(gain, s), gain.mT, alpha=-1.0)
        return m, torch.add(p, p.mT).mul_(0.5)

    # --- module-side history ------------------------------------------------------------
    def _ensure_history(self, n_env: int, need: int, init: torch.Tensor) -> None:
        """Rings of ``C >= need`` calls for ``n_env`` envs (grown by doubling)."""
        if self._hist_m is None or self._hist_m.shape[1] != n_env:
            if not bool(init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            cap = self.initial_capacity
            self._hist_m = torch.zeros(cap, n_env, N_STATE, dtype=_F64)
            self._hist_p = torch.zeros(cap, n_env, N_STATE, N_STATE, dtype=_F64)
            self._ctrl = torch.zeros(cap, n_env, dtype=_F64)
            self._new_buffers()
        cap = self._hist_m.shape[0]
        if need <= cap:
            return
        new_cap = cap
        while new_cap < need:
            new_cap *= 2
        back = self._calls - 1 - torch.arange(cap)  # calls held: g-1, ..., g-C
        for name in ("_hist_m", "_hist_p", "_ctrl"):
            old = getattr(self, name)
            new = old.new_zeros(new_cap, *old.shape[1:])
            new[back % new_cap] = old[back % cap]
            setattr(self, name, new)
        self._new_buffers()

    def _new_buffers(self) -> None:
        """Catch-up work space as long as the rings: ``[mean | L]`` and the covariance."""
        cap, n_env = self._hist_m.shape[:2]
        self._buf_mc = self._hist_m.new_empty(cap, n_env, N_STATE, N_STATE + 1)
        self._buf_p = torch.empty_like(self._hist_p)

    def _catch_up(
        self,
        steps: torch.Tensor,
        start_m: torch.Tensor,
        start_p: torch.Tensor,
        held: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Propagate every env ``steps[i]`` slots from ``start`` to now, writing the rings.

        All rows end at the current call, so the work is aligned at its end: with the rows
        sorted by ``steps`` (descending), the rows still active at step ``j`` of ``D =
        max(steps)`` are a prefix, and each step works on contiguous slices of a
        ``[D + 1, N]`` work space (no masks, no gathers): ``D`` unscented steps per slot,
        each on the rows that still need it.
        """
        d_max = int(steps.max())
        if d_max == 0:
            return start_m, start_p
        n_env = steps.shape[0]
        g, cap = self._calls, self._hist_m.shape[0]
        order = torch.argsort(steps, descending=True, stable=True)
        s_sorted = steps.index_select(0, order)
        col0 = d_max - s_sorted  # first column (the start) of each sorted row
        counts = torch.bincount(s_sorted, minlength=d_max + 1).tolist()
        active, n_active = [], 0  # rows active at step j: steps >= d_max - j (python: tiny)
        for d in range(d_max, 0, -1):
            n_active += counts[d]
            active.append(n_active)
        bmc, bp = self._buf_mc, self._buf_p
        bm = bmc[..., 0]  # the means; the other columns take each step's Cholesky factor
        cols = torch.arange(n_env)
        bm[col0, cols] = start_m.index_select(0, order)
        bp[col0, cols] = start_p.index_select(0, order)
        ring_cols = (g - d_max + torch.arange(d_max + 1)) % cap
        if self.control_model == "known":
            forces = self._ctrl[ring_cols[:-1, None], order[None, :]]  # [D, N]
        else:
            forces = held.index_select(0, order).expand(d_max, n_env)
        forces = forces[:, :, None].expand(d_max, n_env, 2 * N_STATE + 1)  # per sigma point
        infos: list[torch.Tensor] = []
        for j, n in enumerate(active):
            self._unscented(
                bmc[j, :n], bp[j, :n], forces[j, :n], bm[j + 1, :n], bp[j + 1, :n], infos
            )
        self._check_infos(infos)
        valid = torch.arange(d_max)[:, None] >= col0[None, :]  # [D, N]: start .. t - 1
        jj, ii = valid.nonzero().unbind(1)
        where = (ring_cols[jj], order[ii])
        self._hist_m.index_put_(where, bm[jj, ii])
        self._hist_p.index_put_(where, bp[jj, ii])
        # back to env order: scatter the sorted rows (no inverse permutation)
        end_m = torch.empty_like(start_m).index_copy_(0, order, bm[d_max])
        return end_m, torch.empty_like(start_p).index_copy_(0, order, bp[d_max])

    # --- one slot -----------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        init = inp.is_init
        n_env = init.shape[0]
        z, u_in = inp.measurement[:, :N_STATE], inp.measurement[:, N_STATE]
        any_init = bool(init.any())
        since = st["since_anchor"][:, 0] + 1
        held, mean, cov = st["held_control"][:, 0], st["mean"], st["cov"]
        if any_init:
            since = since.masked_fill(init, 0)
            held = torch.where(init, u_in, held)
            mean = where_rows(init, z, mean)
            cov = where_rows(init, self.R.expand(n_env, N_STATE, N_STATE), cov)
        if self.control_model == "known" and bool(inp.age[:, 1].any()):
            raise ValueError("control_model='known' needs control age 0 (known_control mode)")
        self._calls += 1
        g = self._calls
        self._since_bound += 1  # upper bound of since.max(): exact max only when needed
        if self._hist_m is None or self._since_bound >= self._hist_m.shape[0]:
            self._since_bound = int(since.max())
        self._ensure_history(n_env, self._since_bound + 1, init)
        cap = self._hist_m.shape[0]
        self._ctrl[(g - 1) % cap] = u_in  # moves call g - 1 -> g

        lag = torch.round(inp.age[:, 0]).clamp_min_(0).to(torch.int64)
        if self.stale == "clamp":  # stamp >= anchor + 1 (but <= t)
            lag = torch.minimum(lag, (since - 1).clamp_min(0))
        new = inp.received & (lag < since)
        if any_init:
            new &= ~init
        steps = torch.ones_like(since).masked_fill_(init, 0) if any_init else torch.ones_like(since)
        late = None  # envs with a packet of age 0: updated after the one-step prediction
        start_m, start_p, held_loop = mean, cov, held
        rows = new.nonzero()[:, 0]
        if rows.numel():
            lag_r = lag.index_select(0, rows)
            early = lag_r > 0
            late = rows[~early]
            er, el = rows[early], lag_r[early]
            if er.numel():
                where = ((g - el) % cap, er)
                z_er = z.index_select(0, er)
                post_m, post_p = self.update(self._hist_m[where], self._hist_p[where], z_er)
                start_m = mean.index_copy(0, er, post_m)
                start_p = cov.index_copy(0, er, post_p)
                steps.index_copy_(0, er, el)
                held_loop = held.index_copy(0, er, u_in.index_select(0, er))
            held = held.index_copy(0, rows, u_in.index_select(0, rows))
            since = since.index_copy(0, rows, lag_r)
        force = held_loop if self.control_model == "held" else None
        mean, cov = self._catch_up(steps, start_m, start_p, force)
        if late is not None and late.numel():
            pick = (t.index_select(0, late) for t in (mean, cov, z))
            post_m, post_p = self.update(*pick)
            mean, cov = mean.index_copy(0, late, post_m), cov.index_copy(0, late, post_p)
        self._hist_m[g % cap] = mean
        self._hist_p[g % cap] = cov
        state = {
            "mean": mean,
            "cov": cov,
            "since_anchor": since[:, None],
            "held_control": held[:, None],
        }
        return mean, state, {}

    # --- a whole sequence -------------------------------------------------------------
    def _unscented_columns(
        self, mean: torch.Tensor, cov: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One unscented prediction of ``K`` rows stored component-major: ``mean`` [3, K],
        ``cov`` [3, 3, K], ``force`` [K]; returns the new (mean, cov) in that layout.

        The large-batch form of :meth:`_unscented` (same sigma points, weights and moments),
        written for few passes over memory: every op is elementwise over contiguous rows, the
        Cholesky factor of the 3 x 3 covariance is written out in closed form (a batched
        LAPACK call per matrix costs more than the whole step), and the structure of the
        sigma points is used. ``L`` is lower triangular in the order (theta, theta_dot,
        x_dot), so the points along its last two columns keep the centre's theta, and those
        along the last one its theta_dot too: the 7 points have 5 distinct (theta,
        theta_dot), and the model's accelerations, which depend on nothing else, are
        evaluated on those 5 (:func:`~laa_rl.systems.cartpole.cartpole_accelerations`,
        then :func:`~laa_rl.systems.cartpole.cartpole_integrate`). A covariance that is not
        positive definite gives NaN, caught by the caller.
        """
        th, thd, xd = mean.unbind(0)
        a00, _, _, a10, a11, _, a20, a21, a22 = cov.reshape(9, -1).unbind(0)
        root = self._root
        l00 = a00.sqrt()
        l10, l20 = a10 / l00, a20 / l00
        l11 = (a11 - l10 * l10).sqrt()
        l21 = (a21 - l20 * l10) / l11
        l22 = (a22 - l20 * l20 - l21 * l21).sqrt()
        d_th, d_thd0, d_thd1 = l00 * root, l10 * root, l11 * root
        d_xd = (l20 * root, l21 * root, l22 * root)
        # the 5 distinct (theta, theta_dot): sigma points 0, 1, 2, 4, 5 (3 and 6 = point 0)
        th5 = torch.stack([th, th + d_th, th, th - d_th, th])
        thd5 = torch.stack([thd, thd + d_thd0, thd + d_thd1, thd - d_thd0, thd - d_thd1])
        xd7 = torch.stack([xd, *(xd + d for d in d_xd), *(xd - d for d in d_xd)])
        xacc5, thacc5 = cartpole_accelerations(th5, thd5, force[None], self.params)
        xd7, th5, thd5 = cartpole_integrate(
            xd7, th5, thd5, xacc5.index_select(0, self._point_of), thacc5, self.params
        )
        w5m, w5c, wc_merge = self._merged_weights
        m_th, m_thd, m_xd = w5m @ th5, w5m @ thd5, self.wm @ xd7
        dev_th, dev_thd, dev_xd = th5 - m_th, thd5 - m_thd, xd7 - m_xd
        xd_weighted5 = wc_merge @ dev_xd  # [5, K]: Wc-weighted x_dot deviations, merged
        c_tt = w5c @ (dev_th * dev_th)
        c_td = w5c @ (dev_th * dev_thd)
        c_dd = w5c @ (dev_thd * dev_thd)
        c_tx = (dev_th * xd_weighted5).sum(0)
        c_dx = (dev_thd * xd_weighted5).sum(0)
        c_xx = self.wc @ (dev_xd * dev_xd)
        new_cov = torch.stack([c_tt, c_td, c_tx, c_td, c_dd, c_dx, c_tx, c_dx, c_xx])
        new_cov += self._q_column
        return torch.stack([m_th, m_thd, m_xd]), new_cov.view(N_STATE, N_STATE, -1)

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, 3] of a sequence (see the module docstring)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        if self.control_model == "known" and bool(inputs.age[..., 1].any()):
            raise ValueError("control_model='known' needs control age 0 (known_control mode)")
        ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
        at_event = inputs.measurement[ev.env, ev.slot]
        z, u_event = at_event[:, :N_STATE], at_event[:, N_STATE]
        force = inputs.measurement[..., N_STATE]  # [N, T]: known: applied from t - 1 to t
        post_m, post_p = self._posteriors(ev, z, u_event, force)
        return self._propagate_to_slots(ev, post_m, post_p, u_event, force)

    def _force_expanded(self, force: torch.Tensor) -> torch.Tensor:
        return force[:, None].expand(-1, 2 * N_STATE + 1)

    def _posteriors(
        self, ev: PacketEvents, z: torch.Tensor, u_event: torch.Tensor, force: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The posteriors at the events' stamps [M, 3], [M, 3, 3]: the filter run in stamp
        order (one unscented step a slot for every env, an update at each event's stamp)."""
        n_env, t_len = ev.latest.shape
        m = ev.env.numel()
        by_stamp = torch.argsort(ev.stamp, stable=True)
        groups = torch.split(by_stamp, torch.bincount(ev.stamp, minlength=t_len).tolist())
        first = groups[0]  # every env restarts at slot 0 (stamp 0)
        work = z.new_empty(n_env, N_STATE, N_STATE + 1)
        mean = work[:, :, 0]
        mean[ev.env[first]] = z[first]
        cov = self.R.expand(n_env, N_STATE, N_STATE).clone()
        held = torch.empty_like(force[:, 0])
        held[ev.env[first]] = u_event[first]
        post_m, post_p = z.new_empty(m, N_STATE), z.new_empty(m, N_STATE, N_STATE)
        post_m[first], post_p[first] = z[first], self.R
        restart_cov = self.R.expand(n_env, N_STATE, N_STATE)
        infos: list[torch.Tensor] = []
        for tau in range(1, t_len):
            f = force[:, tau] if self.control_model == "known" else held
            self._unscented(work, cov, self._force_expanded(f), mean, cov, infos)
            ids = groups[tau]
            if ids.numel() == 0:
                continue
            rows = ev.env.index_select(0, ids)
            z_ids = z.index_select(0, ids)
            pm, pp = self.update(mean.index_select(0, rows), cov.index_select(0, rows), z_ids)
            restart = ev.is_init.index_select(0, ids)
            if bool(restart.any()):
                pm = where_rows(restart, z_ids, pm)
                pp = where_rows(restart, restart_cov[: ids.numel()], pp)
            mean[rows], cov[rows] = pm, pp
            held[rows] = u_event.index_select(0, ids)
            post_m[ids], post_p[ids] = pm, pp
        self._check_infos(infos)
        return post_m, post_p

    def _propagate_to_slots(
        self,
        ev: PacketEvents,
        post_m: torch.Tensor,
        post_p: torch.Tensor,
        u_event: torch.Tensor,
        force: torch.Tensor,
    ) -> torch.Tensor:
        """Every event's posterior propagated over the slots it serves, ``[d_k, d_{k+1})``,
        in blocks of :attr:`block_rows` events sorted by length; returns [N, T, 3]."""
        n_env, t_len = ev.latest.shape
        out = post_m.new_empty(n_env * t_len, N_STATE)
        steps = ev.next_slot - 1 - ev.stamp  # propagation steps of each event
        first_out = ev.slot - ev.stamp  # its first output step: the age at delivery
        base = ev.env * t_len + ev.stamp  # flat index of its stamp
        force_flat = force.reshape(-1)
        for block in torch.split(torch.argsort(steps, descending=True), self.block_rows):
            b_steps, b_base, b_first = steps[block], base[block], first_out[block]
            n_max = int(b_steps[0])
            # rows still going at step j (a prefix): those with steps >= j
            active = torch.bincount(b_steps, minlength=n_max + 1).flip(0).cumsum(0).flip(0)
            active = active.tolist()
            mean = post_m[block].T.contiguous()  # [3, B]
            cov = post_p[block].permute(1, 2, 0).contiguous()  # [3, 3, B]
            now = b_first == 0
            out[b_base[now]] = mean[:, now].T
            held = u_event[block]
            for j in range(1, n_max + 1):
                k = active[j]
                f = force_flat[b_base[:k] + j] if self.control_model == "known" else held[:k]
                mean[:, :k], cov[:, :, :k] = self._unscented_columns(mean[:, :k], cov[:, :, :k], f)
                serving = (b_first[:k] <= j).nonzero()[:, 0]
                out[b_base[serving] + j] = mean[:, serving].T
            if not bool(torch.isfinite(mean).all()):
                raise torch.linalg.LinAlgError(
                    "UKF covariance lost positive definiteness (Cholesky failed); "
                    "increase process_var or meas_var"
                )
        return out.view(n_env, t_len, N_STATE)
