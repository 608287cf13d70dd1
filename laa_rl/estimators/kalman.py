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
gap needs more): propagating the anchor over any number of slots costs O(1) batched ops,
with no loop over slots or envs.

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

Tensordict state (``f"{out_key}_<name>"``): ``anchor_mean`` [4], ``anchor_cov`` [4, 4],
``anchor_stamp`` [1] int64, ``slot`` [1] int64 (the filter's own slot counter),
``held_control`` [2].
"""

from __future__ import annotations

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
        return_cov: also write the covariance at slot t to ``f"{out_key}_cov"`` (two more
            batched matmuls per slot; off by default).
    """

    extra_outputs = ("cov",)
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
            "anchor_mean": ((n,), _F64),
            "anchor_cov": ((n, n), _F64),
            "anchor_stamp": ((1,), torch.int64),
            "slot": ((1,), torch.int64),
            "held_control": ((c,), _F64),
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
        self.R = meas_var * torch.eye(n, dtype=_F64)
        self.tables = PowerTables(f, b, q)
        self._ring: torch.Tensor | None = None  # known mode: c(k) at [env, k % C]

    # --- module-side control history (known mode) ---------------------------------------
    def _offset(self, slots: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """c(k) for k = ``slots`` [K] of envs ``rows`` (all if None), in the ring's window."""
        ring = self._ring
        if rows is None:
            rows = torch.arange(ring.shape[0])
        return ring[rows, slots % ring.shape[1]]

    def _advance_ring(self, slot: torch.Tensor, anchor: torch.Tensor, inp: StepInputs) -> None:
        """Write c(t) = F c(t-1) + B u(t-1) (0 at ``is_init``) at slot t for every env."""
        if bool((inp.age[:, 1] != 0).any()):
            raise ValueError(
                "control_model='known' needs control age 0 (the age layer's known_control "
                f"mode); got control ages up to {float(inp.age[:, 1].abs().max())}"
            )
        n_env = slot.shape[0]
        if self._ring is None or self._ring.shape[0] != n_env:
            if not bool(inp.is_init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            self._ring = torch.zeros(n_env, self.initial_capacity, self.n, dtype=_F64)
        self._grow_ring(int((slot - anchor).max()) + 1, slot - 1)
        prev = self._offset((slot - 1).clamp_min(0))
        u = inp.measurement[:, self.n :]
        c_t = prev @ self.F.mT + u @ self.B.mT
        if bool(inp.is_init.any()):
            c_t = where_rows(inp.is_init, torch.zeros_like(c_t), c_t)
        self._ring[torch.arange(n_env), slot % self._ring.shape[1]] = c_t

    def _grow_ring(self, need: int, last: torch.Tensor) -> None:
        """Make the ring hold ``need`` slots, keeping slots ``last - C + 1 .. last``."""
        old = self._ring
        cap = old.shape[1]
        if need <= cap:
            return
        new_cap = cap
        while new_cap < need:
            new_cap *= 2
        new = torch.zeros(old.shape[0], new_cap, self.n, dtype=_F64)
        slots = last[:, None] - torch.arange(cap)[None, :]  # [N, C]
        rows = torch.arange(old.shape[0])[:, None].expand_as(slots)
        ok = slots >= 0
        new[rows[ok], slots[ok] % new_cap] = old[rows[ok], slots[ok] % cap]
        self._ring = new

    # --- filter algebra -----------------------------------------------------------------
    def _propagate_mean(
        self,
        mean: torch.Tensor,
        anchor: torch.Tensor,
        k: torch.Tensor,
        held: torch.Tensor,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Mean ``k`` [K] slots after the anchor (``mean`` at stamp ``anchor``), envs ``rows``."""
        tab = self.tables
        if self.control_model == "known":
            mean = mean - self._offset(anchor, rows)
        m = (tab.fpow[k] * mean[:, None, :]).sum(-1)
        if self.control_model == "known":
            m = m + self._offset(anchor + k, rows)
        elif self.control_model == "held":
            m = m + (tab.gsum[k] * held[:, None, :]).sum(-1)
        return m

    def _propagate_cov(self, cov: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``F^k P F^kT + Qsum_k``."""
        fk = self.tables.fpow[k]
        return fk @ cov @ fk.mT + self.tables.qsum[k]

    def _update(
        self, mean: torch.Tensor, cov: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Kalman update with H = I (Joseph form, symmetrised)."""
        s = cov + self.R
        gain = torch.linalg.solve(s, cov).mT  # K = P S^-1 (P, S symmetric)
        m = mean + (gain * (z - mean)[:, None, :]).sum(-1)
        i_kh = torch.eye(self.n, dtype=_F64) - gain
        p = i_kh @ cov @ i_kh.mT + gain @ self.R @ gain.mT
        return m, 0.5 * (p + p.mT)

    def _restart(self, inp: StepInputs, st: State) -> State:
        """Envs at ``is_init`` restart from y~(0): slot 0, anchor 0, covariance R."""
        init = inp.is_init
        z, u_in = inp.measurement[:, : self.n], inp.measurement[:, self.n :]
        zero = torch.zeros_like(st["slot"])
        return {
            "anchor_mean": where_rows(init, z, st["anchor_mean"]),
            "anchor_cov": where_rows(init, self.R.expand_as(st["anchor_cov"]), st["anchor_cov"]),
            "anchor_stamp": where_rows(init, zero, st["anchor_stamp"]),
            "slot": where_rows(init, zero - 1, st["slot"]),
            "held_control": where_rows(init, u_in, st["held_control"]),
        }

    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        init = inp.is_init
        if bool(init.any()):
            st = self._restart(inp, st)
        z, u_in = inp.measurement[:, : self.n], inp.measurement[:, self.n :]
        slot = st["slot"][:, 0] + 1
        anchor = st["anchor_stamp"][:, 0]
        mean, cov, held = st["anchor_mean"], st["anchor_cov"], st["held_control"]
        if self.control_model == "known":
            self._advance_ring(slot, anchor, inp)
        self.tables.ensure(int((slot - anchor).max()))

        stamp = inferred_stamp(slot, inp.age)
        if self.stale == "clamp":
            stamp = torch.maximum(stamp, torch.minimum(anchor + 1, slot))
        new = inp.received & ~init & (stamp > anchor)
        if bool(new.any()):
            rows = new.nonzero()[:, 0]
            a_r, s_r = anchor[rows], stamp[rows]
            prior_m = self._propagate_mean(mean[rows], a_r, s_r - a_r, held[rows], rows)
            prior_p = self._propagate_cov(cov[rows], s_r - a_r)
            post_m, post_p = self._update(prior_m, prior_p, z[rows])
            mean, cov = mean.index_put((rows,), post_m), cov.index_put((rows,), post_p)
            held = held.index_put((rows,), u_in[rows])
            anchor = anchor.index_put((rows,), s_r)

        estimate = self._propagate_mean(mean, anchor, slot - anchor, held)
        extras = {"cov": self._propagate_cov(cov, slot - anchor)} if self.return_cov else {}
        state = {
            "anchor_mean": mean,
            "anchor_cov": cov,
            "anchor_stamp": anchor[:, None],
            "slot": slot[:, None],
            "held_control": held,
        }
        return estimate, state, extras
