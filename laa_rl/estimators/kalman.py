"""Time-varying Kalman filter with an infinite buffer for aged, intermittent packets.

The paper's TVKF baseline for the linear vehicle (eq. 7; Schenato 2008): the filter keeps
the posterior at the stamp of the newest measurement it has used (the *anchor*, stamp ``a``)
and its estimate at slot ``t`` is that posterior predicted ``t - a`` slots with the model.
When a packet of stamp ``s > a`` arrives at ``t``, the filter predicts the anchor to ``s``,
updates it with the packet's state part and makes it the new anchor; the estimate at ``t``
is then predicted from ``s``. This is the infinite-buffer TVKF: re-processing from the
stamp with every control the filter knows, and predicting between packets.

Model (eq. 7): ``x(k+1) = F x(k) + B u(k) + w(k)``, ``w ~ N(0, Q)``, ``Q = process_noise_cov
(noise_var)``; measurement ``z = H x + v`` with ``H = I_4`` on the state part of y~ and
``v ~ N(0, R)``, ``R = meas_var * I`` with ``meas_var = 1e-9`` by default: the paper's
measurement is exact; a tiny ``R`` keeps ``S = H P H^T + R`` invertible when ``P`` is tiny (at
reset, or with the noise switched off) and changes the posterior by ~1e-9 (relative).

The equations are :func:`~laa_rl.estimators.filtering.kalman_equations.predict` and
:func:`~laa_rl.estimators.filtering.kalman_equations.update` (filterpy's, batched). A
prediction over ``k`` slots is one ``predict`` with the ``k``-step matrices ``F^k``,
``Qsum_k``, ``Gsum_k`` (:class:`~laa_rl.estimators.filtering.power_tables.PowerTables`,
grown by doubling), so a packet costs the same few batched ops on the rows that received
one, whatever its age -- no loop over slots or envs.

Control models (``control_model``), all in one place (the "control model" section below):

``"known"``
    every applied control is known: under the age layer's ``known_control`` mode the control
    part of y~(t) is u(t-1) with age 0 (a non-zero control age raises ``ValueError``). The
    known controls enter through the open-loop response ``c(t) = F c(t-1) + B u(t-1)``
    (:mod:`~laa_rl.estimators.filtering.control_response`): the filter runs on the *base*
    ``x - c``, which the controls do not move, measures it as ``z - c(s)`` and estimates
    ``x(t) = base(t) + c(t)``. The per-slot module keeps ``c`` in a module-side ring (one
    module instance serves one batch of envs, called once per slot in order).
``"held"``
    the paper's network-control baseline: the control part of the last processed packet,
    u(s-1), is applied at every slot after the anchor until a newer packet arrives
    (``B u`` summed over ``k`` slots: ``Gsum_k u``).
``"noise"``
    unknown controls are zero-mean noise of covariance ``control_var * I`` (by default the
    variance of ``U[-accel_max, accel_max]``: 3 (m/s^2)^2), ``Q_eff = Q + B Sigma_u B^T``:
    the best linear estimator when the controls are unknown.

Age and stale packets (:mod:`laa_rl.estimators.filtering.packets`): the stamp is inferred as
``s = t - round(age[..., 0])`` from the age key the filter is given (with ``"noisy_age"``
the measurement is thus placed at a wrong slot, exactly as in practice); a packet with ``s
<= a`` is ignored (``stale="ignore"``) or moved to ``a + 1`` (``stale="clamp"``). A negative
age raises ``ValueError``. Reset (``is_init``): the filter restarts from y~(0) (age 0),
``P = R``.

The filter ignores the environment's position/velocity walls (a nonlinearity); the paper's
TVKF does too. Everything is float64; the estimate and, with ``return_cov=True``, the
current covariance (``f"{out_key}_cov"``, [*B, 4, 4]) are float64.

Tensordict state (``f"{out_key}_<name>"``): ``mean`` [n] (the estimate at ``t``: predicted
one slot each call, re-estimated from the new anchor where a packet is used), ``anchor``
[n + n*n + c] (``[base (x(a) - c(a) known, else x(a)), P_a (row-major), held control]``) and
``since_anchor`` [1] int64 (``t - a``).

Whole sequences (:meth:`~laa_rl.estimators.base.EstimatorBase.filter_sequence`, what the
evaluation uses; ``stale="ignore"``): the same filter reordered
(:mod:`laa_rl.estimators.sequence`): the chain of posteriors once per event rank (batched
over envs), then every slot's estimate is its anchor predicted to it, one batched
gather-and-multiply over ``[N, T]``.
"""

from __future__ import annotations

import torch

from laa_rl import keys
from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.filtering.control_response import ControlResponse
from laa_rl.estimators.filtering.kalman_equations import (
    predict,
    predict_mean,
    predict_mean_rows,
    update,
)
from laa_rl.estimators.filtering.packets import STALE_POLICIES, check_ages, packet_lag, usable
from laa_rl.estimators.filtering.power_tables import PowerTables
from laa_rl.estimators.sequence import PacketEvents, packet_events
from laa_rl.ring_buffer import LagBound
from laa_rl.systems.params import LinearVehicleParams, with_overrides

State = dict[str, torch.Tensor]
Matrices = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
CONTROL_MODELS = ("known", "held", "noise")
_F64 = torch.float64


def vehicle_matrices(params: LinearVehicleParams) -> Matrices:
    """``(F, B, Q)`` of eq. 7 for ``params`` (float64)."""
    from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices

    f, b = transition_matrices(params.dt, dtype=_F64)
    return f, b, process_noise_cov(params.noise_var, dtype=_F64)


class KalmanFilterEstimator(EstimatorBase):
    """Batched infinite-buffer TVKF for the linear vehicle (see the module docstring).

    Args:
        control_model: ``"known"``, ``"held"`` or ``"noise"``.
        params: the vehicle (:class:`~laa_rl.systems.params.LinearVehicleParams`; default:
            the paper's); the filter uses ``dt``, ``noise_var`` and ``accel_max``.
        control_var: control variance per axis for ``"noise"``, (m/s^2)^2 (default
            ``params.control_var``, the variance of ``U[-accel_max, accel_max]``).
        meas_var: measurement-noise variance ``R = meas_var * I`` (> 0; default 1e-9).
        age_key: ``"age"`` or ``"noisy_age"``.
        out_key: key of the estimate; state under ``f"{out_key}_<name>"``.
        stale: ``"ignore"`` or ``"clamp"`` for packets not newer than the anchor.
        matrices: optional ``(F [n, n], B [n, c], Q [n, n])`` for another linear system
            (measurement ``[x, u]`` of size ``n + c``); default: eq. 7 for ``params``.
        return_cov: also write the covariance at slot t to ``f"{out_key}_cov"`` (one more
            table gather and two batched matmuls per slot; off by default).
        **overrides: fields of ``params`` to replace, e.g. ``dt=0.2`` (so a system config's
            ``env`` block can be passed as is).
    """

    extra_outputs = ("cov",)
    fast_sequence = True
    #: slots the module-side control response holds at first (doubled when a gap needs more)
    initial_capacity = 16

    def __init__(
        self,
        control_model: str = "known",
        *,
        params: LinearVehicleParams | None = None,
        control_var: float | None = None,
        meas_var: float = 1e-9,
        age_key: str = keys.AGE,
        out_key: str = keys.ESTIMATE,
        stale: str = "ignore",
        matrices: Matrices | None = None,
        return_cov: bool = False,
        **overrides: float | None,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, STALE_POLICIES)
        self.params = with_overrides(LinearVehicleParams, params, overrides)
        control_var = self.params.control_var if control_var is None else control_var
        check_positive("meas_var", meas_var)
        check_positive("control_var", control_var, allow_zero=True)
        f, b, q = vehicle_matrices(self.params) if matrices is None else matrices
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
        self._response = ControlResponse(f, b, self.initial_capacity)  # the known model's c
        self._lag_bound = LagBound()  # of max(since_anchor)

    # --- the control model (the one place that knows it) --------------------------------
    def _slot_control(self, inp: StepInputs, held: torch.Tensor) -> torch.Tensor | None:
        """The control moving every env from ``t - 1`` to ``t`` [N, c]: u(t-1) (known), the
        held control (held), none (noise: it is in ``Q``)."""
        if self.control_model == "known":
            return inp.measurement[:, self.n :]
        return held if self.control_model == "held" else None

    def _predict(
        self,
        base: torch.Tensor,
        cov: torch.Tensor | None,
        held: torch.Tensor,
        k: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Anchors (``base [K, n, 1]``, ``cov [K, n, n]``, held control ``[K, c, 1]``)
        predicted ``k`` slots (int64 [K]) with the ``k``-step matrices; ``cov=None``: the
        mean only. The held control drives the base through ``Gsum_k``; known controls are
        in the response (:meth:`_measured_base`, :meth:`_estimate_of`), unknown ones in
        ``Q``."""
        held_model = self.control_model == "held"
        if cov is None:
            if held_model:
                f_k, gsum_k = self.tables.mean_at(k)
                return predict_mean(base, f_k, held, gsum_k), None
            return predict_mean(base, self.tables.fpow.index_select(0, k)), None
        f_k, qsum_k, gsum_k = self.tables.at(k)
        if held_model:
            return predict(base, cov, f_k, qsum_k, held, gsum_k)
        return predict(base, cov, f_k, qsum_k)

    def _measured_base(
        self, z: torch.Tensor, response_at_stamp: torch.Tensor | None
    ) -> torch.Tensor:
        """The measurement of the base: ``z - c(s)`` (known), else ``z``."""
        return z if response_at_stamp is None else z - response_at_stamp

    def _estimate_of(self, base: torch.Tensor, response_now: torch.Tensor | None) -> torch.Tensor:
        """The state estimate from the base: ``base + c(t)`` (known), else ``base``."""
        return base if response_now is None else base + response_now

    # --- the filter: anchors predicted and updated --------------------------------------
    def _posterior(
        self,
        base: torch.Tensor,
        cov: torch.Tensor,
        held: torch.Tensor,
        gap: torch.Tensor,
        z_base: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The anchors predicted ``gap`` slots to the packets' stamps, then updated with
        the measured base ``z_base`` [K, n, 1]: the new anchors' ``(base, cov)``."""
        prior_base, prior_cov = self._predict(base, cov, held, gap)
        return update(prior_base, prior_cov, z_base, self.meas_var)

    def _unpack(self, anchor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Views of the packed anchors [K, n + n*n + c]: base, covariance, held control."""
        n = self.n
        base = anchor[:, :n, None]
        cov = anchor[:, n : n + n * n].view(-1, n, n)
        return base, cov, anchor[:, n + n * n :, None]

    def _pack(self, base: torch.Tensor, cov: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return torch.cat([base.flatten(1), cov.flatten(1), held.flatten(1)], 1)

    # --- one slot ---------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, self.control_model == "known")
        init = inp.is_init
        any_init = bool(init.any())
        anchor, since, mean = st["anchor"], st["since_anchor"][:, 0] + 1, st["mean"]
        held = anchor[:, self.n + self.n * self.n :]
        # the estimate predicted one slot: x = F x + B u
        mean = predict_mean_rows(mean, self.F, self._slot_control(inp, held), self.B)
        if any_init:  # restart from y~(0): base z (c = 0), covariance R, age 0
            z, u = inp.measurement[:, : self.n], inp.measurement[:, self.n :]
            restart = self._pack(z, self.R.expand(z.shape[0], -1, -1), u)
            anchor, since = where_rows(init, restart, anchor), since.masked_fill(init, 0)
            mean = where_rows(init, z, mean)
        self._lag_bound.advance()
        self._ensure_tables(since)
        response = None
        if self.control_model == "known":  # c(t), and the ring of c back to every anchor
            u_prev = inp.measurement[:, self.n :]
            response = self._response.next_call(u_prev, init, any_init, since, self._lag_bound)
        packets = inp.received & ~init if any_init else inp.received
        anchor, since, mean = self._use_packets(inp, packets, anchor, since, mean, response)
        extras = {}
        if self.return_cov:
            base, cov, held = self._unpack(anchor)
            extras["cov"] = self._predict(base, cov, held, since)[1]
        state = {"mean": mean, "anchor": anchor, "since_anchor": since[:, None]}
        return mean, state, extras

    def _use_packets(
        self,
        inp: StepInputs,
        packets: torch.Tensor,
        anchor: torch.Tensor,
        since: torch.Tensor,
        mean: torch.Tensor,
        response: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Re-anchor the envs whose packet is newer than their anchor and re-estimate them
        from it: ``(anchor, since, mean)`` with those rows replaced. ``since`` and ``mean``
        (fresh tensors of this slot) are updated in place; ``anchor`` (the input state) is
        not."""
        rows = packets.nonzero()[:, 0]
        if rows.numel() == 0:
            return anchor, since, mean
        lag = packet_lag(inp.age.index_select(0, rows)[:, 0])
        since_rows = since.index_select(0, rows)
        lag, ok = usable(lag, since_rows, self.stale)
        if not bool(ok.all()):
            rows, lag, since_rows = rows[ok], lag[ok], since_rows[ok]
            if rows.numel() == 0:
                return anchor, since, mean
        measured = inp.measurement.index_select(0, rows)
        z, packet_control = measured[:, : self.n, None], measured[:, self.n :, None]
        c_stamp = c_now = None
        if response is not None:
            c_stamp = self._response.at_lag(lag, rows)[:, :, None]
            c_now = response.index_select(0, rows)[:, :, None]
        base, cov, held = self._unpack(anchor.index_select(0, rows))
        gap = since_rows - lag  # slots from the anchor to the stamp
        post_base, post_cov = self._posterior(base, cov, held, gap, self._measured_base(z, c_stamp))
        base_now, _ = self._predict(post_base, None, packet_control, lag)
        estimate = self._estimate_of(base_now, c_now)[:, :, 0]
        new_anchor = self._pack(post_base, post_cov, packet_control)
        since.index_copy_(0, rows, lag)
        mean.index_copy_(0, rows, estimate)
        return anchor.index_copy(0, rows, new_anchor), since, mean

    def _ensure_tables(self, since: torch.Tensor) -> None:
        """Tables that cover ``max(since)`` (one sync only when they grow)."""
        if not self._lag_bound.below(self.tables.size, since):
            self.tables.ensure(self._lag_bound.value)

    # --- a whole sequence -------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, n] of a sequence (see the module docstring)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        check_ages(inputs.age, self.age_key, self.control_model == "known")
        ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
        at_event = inputs.measurement[ev.env, ev.slot]
        z, event_control = at_event[:, : self.n], at_event[:, self.n :]
        response = None
        if self.control_model == "known":
            response = self._response.of_sequence(inputs.measurement[..., self.n :], inputs.is_init)
        # the chain looks the tables up at each gap to the previous event of the env, the
        # estimates at each lag to the slots served; a packet whose stamp is its arrival slot
        # makes a gap one longer than every lag
        same_env = ev.env == ev.env.roll(1)
        gaps = torch.where(same_env, ev.stamp - ev.stamp.roll(1), 0)
        self.tables.ensure(max(int((ev.next_slot - 1 - ev.stamp).max()), int(gaps.max())))
        base, cov = self._posterior_chain(ev, z, event_control, response)
        return self._estimates(ev, base, event_control, response)

    def _posterior_chain(
        self,
        ev: PacketEvents,
        z: torch.Tensor,
        event_control: torch.Tensor,
        response: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The anchors of the events, one event rank at a time: ``base`` [M, n] and ``cov``
        [M, n, n] (each event's predecessor is the previous id)."""
        base, cov = torch.empty_like(z), z.new_empty(z.shape[0], self.n, self.n)
        at_stamp = None if response is None else response[ev.env, ev.stamp]
        for rank, ids in enumerate(ev.by_rank()):
            if rank == 0:  # every env's first slot: a restart (c = 0)
                base[ids], cov[ids] = z[ids], self.R
                continue
            prev = ids - 1
            gap = ev.stamp.index_select(0, ids) - ev.stamp.index_select(0, prev)
            z_ids = z.index_select(0, ids)
            c_ids = None if at_stamp is None else at_stamp.index_select(0, ids)[:, :, None]
            post_base, post_cov = self._posterior(
                base.index_select(0, prev)[:, :, None],
                cov.index_select(0, prev),
                event_control.index_select(0, prev)[:, :, None],
                gap,
                self._measured_base(z_ids[:, :, None], c_ids),
            )
            restart = ev.is_init.index_select(0, ids)  # a mid-sequence is_init
            base[ids] = where_rows(restart, z_ids, post_base[:, :, 0])
            cov[ids] = where_rows(restart, self.R.expand(ids.numel(), -1, -1), post_cov)
        return base, cov

    def _estimates(
        self,
        ev: PacketEvents,
        base: torch.Tensor,
        event_control: torch.Tensor,
        response: torch.Tensor | None,
        chunk: int = 2048,
    ) -> torch.Tensor:
        """Every slot's estimate, its anchor (the newest event) predicted to it: [N, T, n]."""
        n_env, t_len = ev.latest.shape
        out = base.new_empty(n_env, t_len, self.n)
        slots = torch.arange(t_len)
        for lo in range(0, t_len, chunk):
            hi = min(lo + chunk, t_len)
            ids = ev.latest[:, lo:hi].reshape(-1)  # [N * Tc] the anchor of each slot
            lag = slots[lo:hi].expand(n_env, -1).reshape(-1) - ev.stamp.index_select(0, ids)
            base_now, _ = self._predict(
                base.index_select(0, ids)[:, :, None],
                None,
                event_control.index_select(0, ids)[:, :, None],
                lag,
            )
            now = None if response is None else response[:, lo:hi]
            out[:, lo:hi] = self._estimate_of(base_now.view(n_env, hi - lo, self.n), now)
        return out
