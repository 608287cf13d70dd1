"""Time-varying Kalman filter with an infinite buffer for aged, intermittent packets.

The paper's TVKF baseline (eq. 7; Schenato 2008) for any linear model ``F``, ``B``, ``Q``
(filterpy's ``KalmanFilter`` names), the linear vehicle by default
(:meth:`KalmanFilterEstimator.linear_vehicle`). The filter keeps
the posterior at the stamp of the newest measurement it has used (the *anchor*, stamp ``a``)
and its estimate at slot ``t`` is that posterior predicted ``t - a`` slots with the model.
When a packet of stamp ``s > a`` arrives at ``t``, the filter predicts the anchor to ``s``,
updates it with the packet's state part and makes it the new anchor; the estimate at ``t``
is then predicted from ``s``. This is the infinite-buffer TVKF: re-processing from the
stamp with every control the filter knows, and predicting between packets.

Model: ``x(k+1) = F x(k) + B u(k) + w(k)``, ``w ~ N(0, Q)`` (``F [n, n]``, ``B [n, c]``; the
vehicle's eq. 7: ``Q = process_noise_cov(noise_var)``); the measurement ``y = [x, u]`` holds
the state first (``n`` components), then the control (``c``): ``z = H x + v`` with ``H = I_n``
on the state part of y~ and ``v ~ N(0, R)``, ``R = meas_var * I`` with ``meas_var = 1e-9`` by
default (or a given ``[n, n]`` matrix): the paper's measurement is exact; a tiny ``R`` keeps
``S = H P H^T + R`` invertible when ``P`` is tiny (at reset, or with the noise switched off)
and changes the posterior by ~1e-9 (relative).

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
    unknown controls are zero-mean noise of covariance ``control_var * I`` (the vehicle's
    default: the variance of ``U[-accel_max, accel_max]``, 3 (m/s^2)^2), ``Q_eff = Q + B
    Sigma_u B^T``:
    the best linear estimator when the controls are unknown.

Age and stale packets (:mod:`laa_rl.estimators.filtering.packets`): the stamp is inferred as
``s = t - round(age[..., 0])`` from the age key the filter is given (with ``"noisy_age"``
the measurement is thus placed at a wrong slot, exactly as in practice); a packet with ``s
<= a`` is ignored (``stale="ignore"``) or moved to ``a + 1`` (``stale="clamp"``). A negative
age raises ``ValueError``. Reset (``is_init``): the filter restarts from y~(0) (age 0),
``P = R``.

The filter ignores the environment's position/velocity walls (a nonlinearity); the paper's
TVKF does too. Everything is float64; the estimate and, with ``return_cov=True``, the
current covariance (``f"{out_key}_cov"``, [*B, n, n]) are float64.

Tensordict state (``f"{out_key}_<name>"``), named as the UKF's: ``mean`` [n] (the estimate at
``t``: predicted one slot each call, re-estimated from the new anchor where a packet is
used), ``anchor_mean`` [n] (the base at the anchor: ``x(a) - c(a)`` known, else ``x(a)``),
``anchor_cov`` [n, n] (``P_a``), ``since_anchor`` [1] int64 (``t - a``) and
``held_control`` [c] (the control of the anchor's packet).

Whole sequences (:meth:`~laa_rl.estimators.base.EstimatorBase.filter_sequence`, what the
evaluation uses; ``stale="ignore"``): the same filter reordered
(:mod:`laa_rl.estimators.packet_events`): :meth:`KalmanFilterEstimator._posterior_chain`, the
chain of posteriors once per event rank (batched over envs), then
:meth:`KalmanFilterEstimator._estimates`, every slot's estimate its anchor predicted to it,
one batched gather-and-multiply over ``[N, T]``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict.utils import NestedKey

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
from laa_rl.estimators.packet_events import PacketEvents, packet_events
from laa_rl.ring_buffer import LagBound
from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices
from laa_rl.systems.params import LinearVehicleParams, with_overrides

State = dict[str, torch.Tensor]
Matrices = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
Matrix = torch.Tensor | list
#: an anchor's ``(base [K, n], cov [K, n, n], held control [K, c])``
Anchor = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
CONTROL_MODELS = ("known", "held", "noise")
_F64 = torch.float64


def vehicle_matrices(params: LinearVehicleParams) -> Matrices:
    """``(F, B, Q)`` of eq. 7 for ``params`` (float64)."""
    f, b = transition_matrices(params.dt, dtype=_F64)
    return f, b, process_noise_cov(params.noise_var, dtype=_F64)


class KalmanFilterEstimator(EstimatorBase):
    """Batched infinite-buffer TVKF of a linear model (see the module docstring).

    Args:
        control_model: ``"known"``, ``"held"`` or ``"noise"``.
        F, B, Q: the model, ``[n, n]``, ``[n, c]``, ``[n, n]`` (filterpy's ``KalmanFilter``
            attributes); the measurement is ``[x, u]`` of size ``n + c``. All three or none:
            none gives the linear vehicle of ``params`` (:meth:`linear_vehicle`).
        R: measurement-noise covariance ``[n, n]``; default ``meas_var * I``.
        params: the vehicle's physics when ``F, B, Q`` are not given
            (:class:`~laa_rl.systems.params.LinearVehicleParams` or a mapping of its fields,
            e.g. a system config's ``env`` block; default: the paper's).
        control_var: control variance per axis for ``"noise"`` (the vehicle's default:
            ``params.control_var``, the variance of ``U[-accel_max, accel_max]``; needed
            with ``F, B, Q``).
        meas_var: ``R = meas_var * I`` (> 0; default 1e-9).
        age_key: ``"age"`` or ``"noisy_age"`` (any key holding an age ``[*B, 2]``).
        out_key: key of the estimate; state under ``f"{out_key}_<name>"``.
        stale: ``"ignore"`` or ``"clamp"`` for packets not newer than the anchor.
        return_cov: also write the covariance at slot t to ``f"{out_key}_cov"`` (one more
            table gather and two batched matmuls per slot; off by default).
        measurement_key, received_key, is_init_key, default_recurrent_mode: as every
            estimator (:class:`~laa_rl.estimators.base.EstimatorBase`).

    Examples:
        A constant-velocity model (position, velocity; an acceleration as control), as
        filterpy's ``KalmanFilter`` takes it, on hand-made inputs of two slots (a restart,
        then a packet of age 1):

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from laa_rl.estimators import KalmanFilterEstimator
        >>> dt = 0.1
        >>> F = torch.tensor([[1.0, dt], [0.0, 1.0]])
        >>> B = torch.tensor([[dt**2 / 2], [dt]])
        >>> kf = KalmanFilterEstimator("known", F=F, B=B, Q=1e-4 * torch.eye(2))
        >>> inputs = TensorDict(
        ...     {
        ...         "received_measurement": torch.tensor([[[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]]),
        ...         "age": torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]),
        ...         "received": torch.tensor([[[False], [True]]]),
        ...         "is_init": torch.tensor([[[True], [False]]]),
        ...     },
        ...     [1, 2],
        ... )
        >>> kf.filter_sequence(inputs)["estimate"][0, 1]  # the slot-0 state, one slot on
        tensor([0.1000, 1.0000], dtype=torch.float64)

        The paper's vehicle (eq. 7) with unknown controls as noise, on nested keys:

        >>> vehicle = KalmanFilterEstimator.linear_vehicle(
        ...     "noise", params={"dt": 0.2}, measurement_key=("net", "y"), out_key=("kf", "x")
        ... )
        >>> vehicle.F[0, 2].item(), vehicle.in_keys[0], vehicle.key("mean")
        (0.2, ('net', 'y'), ('kf', 'x_mean'))
    """

    extra_outputs = ("cov",)
    fast_sequence = True
    #: slots the module-side control response holds at first (doubled when a gap needs more)
    initial_capacity = 16

    def __init__(
        self,
        control_model: str = "known",
        *,
        F: Matrix | None = None,
        B: Matrix | None = None,
        Q: Matrix | None = None,
        R: Matrix | None = None,
        params: LinearVehicleParams | Mapping[str, Any] | None = None,
        control_var: float | None = None,
        meas_var: float = 1e-9,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        stale: str = "ignore",
        return_cov: bool = False,
        **keys_and_mode: Any,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_choice("stale", stale, STALE_POLICIES)
        check_positive("meas_var", meas_var)
        given = [name for name, m in (("F", F), ("B", B), ("Q", Q)) if m is not None]
        if given and len(given) < 3:
            raise ValueError(f"give all of F, B, Q or none (the vehicle's), got only {given}")
        self.params = None
        if not given:  # the linear vehicle of params
            if isinstance(params, Mapping):
                params = with_overrides(LinearVehicleParams, None, params)
            self.params = with_overrides(LinearVehicleParams, params, {})
            F, B, Q = vehicle_matrices(self.params)
            control_var = self.params.control_var if control_var is None else control_var
        elif params is not None:
            raise ValueError("params (the vehicle's physics) is used only without F, B, Q")
        f, b, q = (torch.as_tensor(m, dtype=_F64) for m in (F, B, Q))
        n, c = b.shape if b.ndim == 2 else (f.shape[0], -1)
        if f.shape != (n, n) or q.shape != (n, n) or c < 1:
            raise ValueError(
                f"F [n, n], B [n, c], Q [n, n] expected, got F {list(f.shape)}, "
                f"B {list(b.shape)}, Q {list(q.shape)}"
            )
        if control_model == "noise" and control_var is None:
            raise ValueError("control_model='noise' needs control_var (the controls' variance)")
        if control_var is not None:
            check_positive("control_var", control_var, allow_zero=True)
        self.state_specs = {
            "mean": ((n,), _F64),
            "anchor_mean": ((n,), _F64),
            "anchor_cov": ((n, n), _F64),
            "since_anchor": ((1,), torch.int64),
            "held_control": ((c,), _F64),
        }
        super().__init__(n + c, n, age_key, out_key, **keys_and_mode)
        self.control_model, self.stale = control_model, stale
        self.return_cov = bool(return_cov)
        if not self.return_cov:
            self.out_keys = [k for k in self.out_keys if k != self.key("cov")]
        self.n, self.c = n, c
        if control_model == "noise":
            q = q + control_var * b @ b.mT
        self.F, self.B, self.Q = f, b, q
        self.meas_var = float(meas_var)
        # one path for any R: the scalar form of update() (R = r I) measured no faster here
        # (benchmarks/README.md, the filters' shortcuts)
        self.R = (
            meas_var * torch.eye(n, dtype=_F64) if R is None else torch.as_tensor(R, dtype=_F64)
        )
        if self.R.shape != (n, n):
            raise ValueError(f"R must be [{n}, {n}], got {list(self.R.shape)}")
        self.tables = PowerTables(f, b, q)
        self._response = ControlResponse(f, b, self.initial_capacity)  # the known model's c
        self._lag_bound = LagBound()  # of max(since_anchor)

    @classmethod
    def linear_vehicle(
        cls,
        control_model: str = "known",
        params: LinearVehicleParams | Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> KalmanFilterEstimator:
        """The paper's TVKF of the linear vehicle (eq. 7): ``F``, ``B``, ``Q`` built from
        ``params`` (:class:`~laa_rl.systems.params.LinearVehicleParams`, or a mapping of its
        fields; default: the paper's) by :func:`vehicle_matrices`, and ``control_var`` (for
        ``"noise"``) its ``control_var``; ``kwargs`` as the constructor's."""
        if isinstance(params, Mapping):
            params = with_overrides(LinearVehicleParams, None, params)
        params = with_overrides(LinearVehicleParams, params, {})
        F, B, Q = vehicle_matrices(params)
        kwargs.setdefault("control_var", params.control_var)
        est = cls(control_model, F=F, B=B, Q=Q, **kwargs)
        est.params = params
        return est

    # --- the control model (the one place that knows it) --------------------------------
    #: the entries of :meth:`history_state` whose leading dim is a ring's capacity
    history_rings = ("response_ring",)

    def history_state(self) -> dict[str, torch.Tensor]:
        """The module-side history (what the tensordict state does not hold) as tensors:
        the known-control response ring ``response_ring`` ``[C, N, n]`` (``[0, 0, n]``
        before the first slot), its call counter and the lag bound. A module given it by
        :meth:`load_history_state` continues exactly as this one (the power tables are a
        cache, rebuilt)."""
        response = self._response.state()
        return {
            "response_ring": response["ring"],
            "response_calls": response["calls"],
            "lag_bound": torch.tensor(self._lag_bound.value, dtype=torch.int64),
        }

    def load_history_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`history_state`."""
        self._response.load_state(
            {"ring": state["response_ring"], "calls": state["response_calls"]}
        )
        self._lag_bound.value = int(state["lag_bound"])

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
        return update(prior_base, prior_cov, z_base, self.R)

    # --- one slot ---------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, self.control_model == "known")
        init = inp.is_init
        any_init = bool(init.any())
        since, mean = st["since_anchor"][:, 0] + 1, st["mean"]
        anchor = (st["anchor_mean"], st["anchor_cov"], st["held_control"])
        # the estimate predicted one slot: x = F x + B u
        mean = predict_mean_rows(mean, self.F, self._slot_control(inp, anchor[2]), self.B)
        if any_init:  # restart from y~(0): base z (c = 0), covariance R, age 0
            z, u = inp.measurement[:, : self.n], inp.measurement[:, self.n :]
            restart = (z, self.R.expand(z.shape[0], -1, -1), u)
            anchor = tuple(where_rows(init, a, b) for a, b in zip(restart, anchor, strict=True))
            since, mean = since.masked_fill(init, 0), where_rows(init, z, mean)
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
            base, cov, held = anchor
            extras["cov"] = self._predict(base[:, :, None], cov, held[:, :, None], since)[1]
        state = {
            "mean": mean,
            "anchor_mean": anchor[0],
            "anchor_cov": anchor[1],
            "since_anchor": since[:, None],
            "held_control": anchor[2],
        }
        return mean, state, extras

    def _use_packets(
        self,
        inp: StepInputs,
        packets: torch.Tensor,
        anchor: Anchor,
        since: torch.Tensor,
        mean: torch.Tensor,
        response: torch.Tensor | None,
    ) -> tuple[Anchor, torch.Tensor, torch.Tensor]:
        """Re-anchor the envs whose packet is newer than their anchor and re-estimate them
        from it: ``(anchor, since, mean)`` with those rows replaced. ``since`` and ``mean``
        (fresh tensors of this slot) are updated in place; ``anchor`` (``(base [N, n], cov
        [N, n, n], held control [N, c])``, the input state) is not."""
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
        base, cov, held = (a.index_select(0, rows) for a in anchor)
        gap = since_rows - lag  # slots from the anchor to the stamp
        post_base, post_cov = self._posterior(
            base[:, :, None], cov, held[:, :, None], gap, self._measured_base(z, c_stamp)
        )
        base_now, _ = self._predict(post_base, None, packet_control, lag)
        estimate = self._estimate_of(base_now, c_now)[:, :, 0]
        new_anchor = (post_base[:, :, 0], post_cov, packet_control[:, :, 0])
        since.index_copy_(0, rows, lag)
        mean.index_copy_(0, rows, estimate)
        return (
            tuple(a.index_copy(0, rows, b) for a, b in zip(anchor, new_anchor, strict=True)),
            since,
            mean,
        )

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
