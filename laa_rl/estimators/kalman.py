"""Time-varying Kalman filter with an infinite buffer for aged, intermittent packets.

The paper's TVKF baseline for the linear vehicle (eq. 7; Schenato 2008): the filter keeps
the posterior at the stamp of the newest measurement it has used (the *anchor*, stamp ``a``)
and its estimate at slot ``t`` is that posterior propagated ``t - a`` slots with the model.
When a packet of stamp ``s > a`` arrives at ``t``, the filter forms the prior at ``s`` from
the anchor, updates it with the packet's state part and makes it the new anchor; the
estimate at ``t`` is then propagated from ``s``. This is the infinite-buffer TVKF:
re-processing from the stamp with every control the filter knows, and predicting between
packets.

Model (eq. 7): ``x(k+1) = F x(k) + B u(k) + w(k)``, ``w ~ N(0, Q)``, ``Q = process_noise_cov
(noise_var)``; measurement ``z = H x + v`` with ``H = I_4`` on the state part of y~ and
``v ~ N(0, R)``, ``R = meas_var * I`` with ``meas_var = 1e-9`` by default: the paper's
measurement is exact; a tiny ``R`` keeps ``S = H P H^T + R`` invertible when ``P`` is tiny (at
reset, or with the noise switched off) and changes the posterior by ~1e-9 (relative).

Cost. ``F`` is time invariant, so the module keeps tables of ``F^k``,
``Qsum_k = sum_{j<k} F^j Q F^{jT}`` and ``Gsum_k = sum_{j<k} F^j B`` (grown by doubling when a
gap needs more). Between packets the estimate is propagated one slot at a time
(``m <- F m + B u``: one ``addmm``, as filterpy's ``predict``); a packet is processed only on
the rows that received one, with the tables: prior at the stamp, update, estimate at ``t``
in O(1) batched ops whatever the gap -- no loop over slots or envs. The per-slot cost is a
handful of torch ops plus, on slots where some env receives, ~50 small ops on those rows.

Control models (``control_model``):

``"known"``
    every applied control is known: under the age layer's ``known_control`` mode the control
    part of y~(t) is u(t-1) with age 0. The module keeps, per env, the open-loop control
    response ``c(t) = F c(t-1) + B u(t-1)``, ``c(0) = 0``, in a ring buffer covering slots
    ``a..t`` (grown when needed), so the control sum from ``a`` to ``k`` is
    ``c(k) - F^{k-a} c(a)`` in closed form. This history is module-side (not in the
    tensordict): one module instance serves one batch of envs, called once per slot in
    order, and ``is_init`` restarts an env's history. A non-zero control age raises
    ``ValueError``.
``"held"``
    the paper's network-control baseline: the control part of the last processed packet,
    u(s-1), is applied at every slot after the anchor until a newer packet arrives.
``"noise"``
    unknown controls are zero-mean noise of covariance ``control_var * I`` (U[-3, 3] per
    axis: 3 (m/s^2)^2), ``Q_eff = Q + B Sigma_u B^T``: the best linear estimator when the
    controls are unknown.

Age and stale packets. The stamp is inferred as ``s = t - round(age[..., 0])`` from the age
key the filter is given; with ``"noisy_age"`` the measurement is thus placed at a wrong slot,
exactly as in practice. FCFS delivers in stamp order, so with the true age ``s > a``
always; a packet with ``s <= a`` (possible with a noisy age, or an out-of-order network)
is ignored (``stale="ignore"``) or moved to ``a + 1`` (``stale="clamp"``, using that FCFS
packets are newer than the last one).

Reset (``is_init``): the filter restarts from y~(0) (age 0), ``P = R``.

The filter ignores the environment's position/velocity walls (a nonlinearity); the paper's
TVKF does too. Everything is float64; the estimate and, with ``return_cov=True``, the
current covariance (``f"{out_key}_cov"``, [*B, 4, 4]) are float64.

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [n] (the estimate at ``t``),
``anchor`` [n + n*n + c] (the anchor packed as ``[m_a - c(a) (known) or m_a, P_a (row-major),
held control]``) and ``since_anchor`` [1] int64 (``t - a``, slots since the stamp of the newest
packet used). Module side (known mode): a ring of ``c(k)`` indexed by the module's own call
counter, so lookups go by lag (``t - s``) and need no per-env slot.

Whole sequences (:meth:`~laa_rl.estimators.base.EstimatorBase.filter_sequence`, what the
evaluation uses; ``stale="ignore"``): the same filter reordered
(:mod:`laa_rl.estimators.sequence`). The chain of posteriors runs once per event rank
(batched over envs; ~15 ops whatever the gaps, thanks to the tables) and every slot's
estimate ``F^L post + control term`` (``L`` the age of the anchor) is then one batched
gather-and-multiply over ``[N, T]``; the per-slot work left is the open-loop control
response of the ``known`` model (one ``addmm`` a slot).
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

State = dict[str, torch.Tensor]
CONTROL_MODELS = ("known", "held", "noise")
STALE_POLICIES = ("ignore", "clamp")
_F64 = torch.float64


def _default_matrices(dt: float, noise_var: float) -> tuple[torch.Tensor, ...]:
    from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices

    f, b = transition_matrices(dt, dtype=_F64)
    return f, b, process_noise_cov(noise_var, dtype=_F64)


class PowerTables:
    """``F^k``, ``sum_{j<k} F^j Q F^jT`` and ``sum_{j<k} F^j B`` for ``k = 0..size-1``.

    Grown by doubling: ``F^{m+j} = F^m F^j``, ``Qsum_{m+j} = Qsum_m + F^m Qsum_j F^mT``,
    ``Gsum_{m+j} = Gsum_m + F^m Gsum_j``.
    """

    def __init__(self, f: torch.Tensor, b: torch.Tensor, q: torch.Tensor) -> None:
        n = f.shape[0]
        eye = torch.eye(n, dtype=f.dtype, device=f.device)
        self.fpow = torch.stack([eye, f])
        self.qsum = torch.stack([torch.zeros_like(q), q])
        self.gsum = torch.stack([torch.zeros_like(b), b])

    @property
    def size(self) -> int:
        """Number of powers held (``k < size`` can be looked up)."""
        return self.fpow.shape[0]

    def ensure(self, k_max: int) -> None:
        """Grow the tables until ``k_max`` can be looked up."""
        while self.size <= k_max:
            last = self.fpow[-1]  # F^(m-1), with m = size
            fm = last @ self.fpow[1]  # F^m
            qm = self.qsum[-1] + last @ self.qsum[1] @ last.mT  # Qsum_m
            gm = self.gsum[-1] + last @ self.gsum[1]  # Gsum_m
            self.fpow = torch.cat([self.fpow, fm @ self.fpow])
            self.qsum = torch.cat([self.qsum, qm + fm @ self.qsum @ fm.mT])
            self.gsum = torch.cat([self.gsum, gm + fm @ self.gsum])
        self._packed = None

    @property
    def packed(self) -> torch.Tensor:
        """``[size, n*n + n*n + n*c]``: ``F^k``, ``Qsum_k``, ``Gsum_k`` flattened (one gather)."""
        if getattr(self, "_packed", None) is None or self._packed.shape[0] != self.size:
            k = self.size
            self._packed = torch.cat(
                [self.fpow.reshape(k, -1), self.qsum.reshape(k, -1), self.gsum.reshape(k, -1)], 1
            )
        return self._packed


class KalmanFilterEstimator(EstimatorBase):
    """Batched infinite-buffer TVKF for the linear vehicle (see the module docstring).

    Args:
        control_model: ``"known"``, ``"held"`` or ``"noise"``.
        dt: slot length in seconds (eq. 7; 0.1).
        noise_var: process-noise variance per state component (0.2).
        control_var: control variance per axis for ``"noise"`` ((m/s^2)^2; 3 = U[-3, 3]).
        meas_var: measurement-noise variance ``R = meas_var * I`` (> 0; default 1e-9).
        age_key: ``"age"`` or ``"noisy_age"``.
        out_key: key of the estimate; state under ``f"{out_key}_<name>"``.
        stale: ``"ignore"`` or ``"clamp"`` for packets not newer than the anchor.
        matrices: optional ``(F [n, n], B [n, c], Q [n, n])`` for another linear system
            (measurement ``[x, u]`` of size ``n + c``); default: eq. 7 from
            :mod:`laa_rl.systems.linear_vehicle`.
        return_cov: also write the covariance at slot t to ``f"{out_key}_cov"`` (a table
            gather and two batched matmuls per slot; off by default).
    """

    extra_outputs = ("cov",)
    fast_sequence = True
    #: slots the module-side control history holds at first (doubled when a gap needs more)
    initial_capacity = 16

    def __init__(
        self,
        control_model: str = "known",
        *,
        dt: float = 0.1,
        noise_var: float = 0.2,
        control_var: float = 3.0,
        meas_var: float = 1e-9,
        age_key: str = keys.AGE,
        out_key: str = keys.ESTIMATE,
        stale: str = "ignore",
        matrices: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        return_cov: bool = False,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, STALE_POLICIES)
        if not meas_var > 0:
            raise ValueError(f"meas_var={meas_var} must be > 0")
        if not control_var >= 0:
            raise ValueError(f"control_var={control_var} must be >= 0")
        f, b, q = matrices if matrices is not None else _default_matrices(dt, noise_var)
        f, b, q = (torch.as_tensor(m, dtype=_F64) for m in (f, b, q))
        n, c = b.shape
        if f.shape != (n, n) or q.shape != (n, n):
            raise ValueError(
                f"matrices: F {tuple(f.shape)}, B {tuple(b.shape)}, Q {tuple(q.shape)}"
            )
        self.state_specs = {
            "mean": ((n,), _F64),
            "anchor": ((n + n * n + c,), _F64),
            "since_anchor": ((1,), torch.int64),
        }
        super().__init__(n + c, n, age_key, out_key)
        self.control_model, self.stale = control_model, stale
        self.return_cov = bool(return_cov)
        if not self.return_cov:
            self.out_keys = [k for k in self.out_keys if k != self.key("cov")]
        self.n, self.c = n, c
        if control_model == "noise":
            q = q + control_var * b @ b.mT
        self.F, self.B, self.Q = f, b, q
        self.meas_var = float(meas_var)
        self.R = meas_var * torch.eye(n, dtype=_F64)
        self.tables = PowerTables(f, b, q)
        self._ft, self._bt = f.mT.contiguous(), b.mT.contiguous()
        self._eye = torch.eye(n, dtype=_F64)
        self._ring: torch.Tensor | None = None  # known mode: c(k) at [call k % C, env]
        self._calls = 0  # module call counter (the ring's clock)
        self._since_bound = 0  # python upper bound of max(since_anchor)

    # --- module-side control history (known mode) ---------------------------------------
    def _advance_ring(
        self, inp: StepInputs, ub: torch.Tensor, since: torch.Tensor, any_init: bool
    ) -> torch.Tensor:
        """c(t) = F c(t-1) + B u(t-1) (0 at ``is_init``), written at the ring's current slot."""
        if bool(inp.age[:, 1].any()):  # any non-zero control age
            raise ValueError(
                "control_model='known' needs control age 0 (the age layer's known_control "
                f"mode); got control ages up to {float(inp.age[:, 1].abs().max())}"
            )
        n_env = ub.shape[0]
        if self._ring is None or self._ring.shape[1] != n_env:
            if not bool(inp.is_init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            self._ring = torch.zeros(self.initial_capacity, n_env, self.n, dtype=_F64)
        if self._since_bound >= self._ring.shape[0]:  # the bound is advanced by _step
            self._since_bound = int(since.max())
            self._grow_ring(self._since_bound + 1)
        g = self._calls
        cap = self._ring.shape[0]
        c_t = torch.addmm(ub, self._ring[(g - 1) % cap], self._ft, out=self._ring[g % cap])
        if any_init:
            c_t.masked_fill_(inp.is_init[:, None], 0.0)
        return c_t

    def _grow_ring(self, need: int) -> None:
        """Make the ring hold ``need`` calls, keeping the last ``C`` ones."""
        old = self._ring
        cap = old.shape[0]
        if need <= cap:
            return
        new_cap = cap
        while new_cap < need:
            new_cap *= 2
        new = old.new_zeros(new_cap, *old.shape[1:])
        back = self._calls - 1 - torch.arange(cap)  # calls held: g-1, g-2, ..., g-C
        new[back % new_cap] = old[back % cap]
        self._ring = new

    def _ring_at_lag(self, lag: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """c(t - lag) of envs ``rows`` [K]."""
        return self._ring[(self._calls - lag) % self._ring.shape[0], rows]

    # --- filter algebra -----------------------------------------------------------------
    def _update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Kalman update with H = I (Joseph form, symmetrised); means as columns [K, n, 1]."""
        s = cov + self.R
        gain = torch.linalg.solve_ex(s, cov)[0].mT  # K = P S^-1 (P, S symmetric)
        m = torch.baddbmm(mean, gain, z - mean)
        i_kh = self._eye - gain
        jcj = torch.bmm(torch.bmm(i_kh, cov), i_kh.mT)  # bmm: matmul's reshapes cost more
        p = torch.baddbmm(jcj, gain, gain.mT, alpha=self.meas_var)
        return m, torch.add(p, p.mT).mul_(0.5)

    def _split(self, anchor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = self.n
        off = anchor[:, :n]
        cov = anchor[:, n : n + n * n].reshape(-1, n, n)
        return off, cov, anchor[:, n + n * n :]

    def _packets(
        self,
        inp: StepInputs,
        since: torch.Tensor,
        anchor: torch.Tensor,
        mean: torch.Tensor,
        c_t: torch.Tensor | None,
        cand: torch.Tensor,
    ) -> torch.Tensor:
        """Process the packets of envs ``cand``: ``since`` and ``mean`` (fresh tensors) are
        updated in place; returns the new ``anchor`` (the input is left untouched).

        Written for few, tiny ops (their fixed cost dominates): one gather per input, one
        table gather for the powers at the gap (stamp - anchor) and at the lag (t - stamp).
        """
        rows = cand.nonzero()[:, 0]
        k = rows.numel()
        if k == 0:
            return anchor
        n, c = self.n, self.c
        lag = inp.age.index_select(0, rows)[:, 0].round().clamp_min_(0).to(torch.int64)
        d = since.index_select(0, rows)
        if self.stale == "clamp":  # stamp >= anchor + 1 (but <= t)
            lag = torch.minimum(lag, (d - 1).clamp_min(0))
        ok = lag < d  # stamp newer than the anchor
        if not bool(ok.all()):
            rows, lag, d = rows[ok], lag[ok], d[ok]
            k = rows.numel()
            if k == 0:
                return anchor
        if self._since_bound >= self.tables.size:  # d <= since.max() <= the bound
            self._since_bound = int(since.max())
            self.tables.ensure(self._since_bound)
        tab = self.tables.packed.index_select(0, torch.cat([d - lag, lag]))  # [2K, 2n^2 + nc]
        f_gap, q_gap = tab[:k, : n * n].view(k, n, n), tab[:k, n * n : 2 * n * n].view(k, n, n)
        f_lag = tab[k:, : n * n].view(k, n, n)
        a_r, meas = anchor.index_select(0, rows), inp.measurement.index_select(0, rows)
        off, cov = a_r[:, :n, None], a_r[:, n : n + n * n].view(k, n, n)
        z, u_new = meas[:, :n, None], meas[:, n:]
        prior_m = torch.bmm(f_gap, off)  # [K, n, 1]
        if self.control_model == "known":
            c_s = self._ring_at_lag(lag, rows)[:, :, None]
            prior_m = prior_m + c_s
        elif self.control_model == "held":
            g_gap = tab[:k, 2 * n * n :].view(k, n, c)
            prior_m = torch.baddbmm(prior_m, g_gap, a_r[:, n + n * n :, None])
        prior_p = torch.baddbmm(q_gap, torch.bmm(f_gap, cov), f_gap.mT)
        post_m, post_p = self._update(prior_m, prior_p, z)
        if self.control_model == "known":
            post_m = post_m - c_s  # the anchor keeps m_a - c(a)
            est = torch.baddbmm(c_t.index_select(0, rows)[:, :, None], f_lag, post_m)
        elif self.control_model == "held":
            g_lag = tab[k:, 2 * n * n :].view(k, n, c)
            est = torch.baddbmm(torch.bmm(g_lag, u_new[:, :, None]), f_lag, post_m)
        else:
            est = torch.bmm(f_lag, post_m)
        mean.index_copy_(0, rows, est[:, :, 0])
        since.index_copy_(0, rows, lag)
        new_anchor = torch.cat([post_m[:, :, 0], post_p.flatten(1), u_new], 1)
        return anchor.index_copy(0, rows, new_anchor)

    def _restart(self, inp: StepInputs, st: State) -> State:
        """Envs at ``is_init`` restart from y~(0): age 0, covariance R."""
        init = inp.is_init
        z = inp.measurement[:, : self.n]
        start = torch.cat(
            [z, self.R.reshape(1, -1).expand(z.shape[0], -1), inp.measurement[:, self.n :]], 1
        )
        return {
            "mean": where_rows(init, z, st["mean"]),
            "anchor": where_rows(init, start, st["anchor"]),
            "since_anchor": st["since_anchor"].masked_fill(init[:, None], -1),
        }

    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        init = inp.is_init
        any_init = bool(init.any())
        if any_init:
            st = self._restart(inp, st)
        self._calls += 1
        since = st["since_anchor"][:, 0] + 1  # a fresh tensor: updated in place below
        self._since_bound += 1  # upper bound of since.max(): exact max only when needed
        anchor = st["anchor"]
        u_in = inp.measurement[:, self.n :]
        mean = st["mean"]
        c_t = None
        if self.control_model == "known":
            ub = torch.mm(u_in, self._bt)
            c_t = self._advance_ring(inp, ub, since, any_init)
            mean = torch.addmm(ub, mean, self._ft)
        elif self.control_model == "held":
            mean = torch.addmm(
                torch.mm(anchor[:, self.n + self.n * self.n :], self._bt), mean, self._ft
            )
        else:
            mean = torch.mm(mean, self._ft)
        if any_init:
            mean = where_rows(init, inp.measurement[:, : self.n], mean)
        cand = inp.received & ~init if any_init else inp.received
        anchor = self._packets(inp, since, anchor, mean, c_t, cand)
        extras = {}
        if self.return_cov:
            self.tables.ensure(int(since.max()))
            fk = self.tables.fpow[since]
            cov = self._split(anchor)[1]
            extras["cov"] = fk @ cov @ fk.mT + self.tables.qsum[since]
        state = {"mean": mean, "anchor": anchor, "since_anchor": since[:, None]}
        return mean, state, extras

    # --- a whole sequence -------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, n] of a sequence (see the module docstring)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        if self.control_model == "known" and bool(inputs.age[..., 1].any()):
            raise ValueError(
                "control_model='known' needs control age 0 (the age layer's known_control "
                f"mode); got control ages up to {float(inputs.age[..., 1].abs().max())}"
            )
        ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
        n = self.n
        at_event = inputs.measurement[ev.env, ev.slot]
        z, u_event = at_event[:, :n], at_event[:, n:]
        response = self._control_response(inputs) if self.control_model == "known" else None
        self.tables.ensure(int((ev.next_slot - 1 - ev.stamp).max()))
        offset, cov = self._posteriors(ev, z, u_event, response)
        return self._propagate_to_slots(ev, offset, cov, u_event, response)

    def _control_response(self, inputs: StepInputs) -> torch.Tensor:
        """Open-loop control response ``c(t) = F c(t-1) + B u(t-1)``, 0 at ``is_init``
        (the ``known`` model; [N, T, n]); ``u(t-1)`` is the control part of y~(t)."""
        n_env, t_len = inputs.is_init.shape
        ub = inputs.measurement[..., self.n :] @ self._bt  # [N, T, n]
        out = torch.empty_like(ub)
        out[:, 0] = 0.0
        inits = inputs.is_init[:, 1:].any(0).tolist()
        for t in range(1, t_len):
            torch.addmm(ub[:, t], out[:, t - 1], self._ft, out=out[:, t])
            if inits[t - 1]:
                out[:, t].masked_fill_(inputs.is_init[:, t, None], 0.0)
        return out

    def _posteriors(
        self,
        ev: PacketEvents,
        z: torch.Tensor,
        u_event: torch.Tensor,
        response: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The chain of posteriors at the events' stamps, one event rank at a time.

        Returns the anchors as the per-slot filter keeps them: ``m_a - c(a)`` (``known``)
        or ``m_a`` [M, n], and ``P_a`` [M, n, n].
        """
        n, c, m = self.n, self.c, ev.env.numel()
        c_stamp = response[ev.env, ev.stamp] if response is not None else None
        gap = ev.stamp - ev.stamp.roll(1)  # to the previous event (same env where used)
        offset = z.new_empty(m, n)
        cov = z.new_empty(m, n, n)
        start_cov = self.R.expand(m, n, n)
        for r, ids in enumerate(ev.by_rank()):
            if r == 0:  # every env's first slot: a restart, c = 0
                offset[ids], cov[ids] = z[ids], self.R
                continue
            k = ids.numel()
            prev = ids - 1
            tab = self.tables.packed.index_select(0, gap.index_select(0, ids))
            f_gap = tab[:, : n * n].view(k, n, n)
            q_gap = tab[:, n * n : 2 * n * n].view(k, n, n)
            prior_m = torch.bmm(f_gap, offset.index_select(0, prev)[:, :, None])
            if c_stamp is not None:
                c_s = c_stamp.index_select(0, ids)[:, :, None]
                prior_m = prior_m + c_s
            elif self.control_model == "held":
                g_gap = tab[:, 2 * n * n :].view(k, n, c)
                prior_m = torch.baddbmm(prior_m, g_gap, u_event.index_select(0, prev)[:, :, None])
            prior_p = torch.baddbmm(q_gap, torch.bmm(f_gap, cov.index_select(0, prev)), f_gap.mT)
            post_m, post_p = self._update(prior_m, prior_p, z.index_select(0, ids)[:, :, None])
            if c_stamp is not None:
                post_m = post_m - c_s
            restart = ev.is_init.index_select(0, ids)
            offset[ids] = where_rows(restart, z.index_select(0, ids), post_m[:, :, 0])
            cov[ids] = where_rows(restart, start_cov[:k], post_p)
        return offset, cov

    def _propagate_to_slots(
        self,
        ev: PacketEvents,
        offset: torch.Tensor,
        cov: torch.Tensor,
        u_event: torch.Tensor,
        response: torch.Tensor | None,
        chunk: int = 2048,
    ) -> torch.Tensor:
        """Every slot's estimate from its newest event: ``F^L offset + term``, [N, T, n]."""
        n = self.n
        n_env, t_len = ev.latest.shape
        out = offset.new_empty(n_env, t_len, n)
        fpow, gsum = self.tables.fpow, self.tables.gsum
        slots = torch.arange(t_len)
        for lo in range(0, t_len, chunk):
            hi = min(lo + chunk, t_len)
            k = ev.latest[:, lo:hi]
            lag = slots[lo:hi] - ev.stamp[k]  # [N, Tc]: slots since the anchor's stamp
            est = (fpow[lag] @ offset[k][..., None])[..., 0]
            if response is not None:
                est += response[:, lo:hi]
            elif self.control_model == "held":
                est += (gsum[lag] @ u_event[k][..., None])[..., 0]
            out[:, lo:hi] = est
        return out
