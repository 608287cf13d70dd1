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

Where each part lives:

* the model, its equations and the control models (``"known"``, ``"held"``, ``"noise"``):
  :mod:`laa_rl.estimators.filtering.linear_model` (:class:`LinearModel`, over
  :mod:`~laa_rl.estimators.filtering.kalman_equations`' ``predict`` / ``update``);
* one slot, with the module-side history of the known controls' response (one module
  instance serves one batch of envs, called once per slot in order): this module;
* a whole sequence (what the evaluation uses; ``stale="ignore"``): the same filter
  reordered, :mod:`laa_rl.estimators.kalman_sequence`.

Age and stale packets (:mod:`laa_rl.estimators.filtering.packets`): the stamp is inferred as
``s = t - round(age[..., 0])`` from the age key the filter is given (with ``"noisy_age"``
the measurement is thus placed at a wrong slot, exactly as in practice); a packet with ``s
<= a`` is ignored (``stale="ignore"``) or moved to ``a + 1`` (``stale="clamp"``). A negative
age, or with ``"known"`` a non-zero control age, raises ``ValueError``. Reset (``is_init``):
the filter restarts from y~(0) (age 0), ``P = R``.

The filter ignores the environment's position/velocity walls (a nonlinearity); the paper's
TVKF does too. Everything is float64; the estimate and, with ``return_cov=True``, the
current covariance (``f"{out_key}_cov"``, [*B, n, n]) are float64.

Tensordict state (``f"{out_key}_<name>"``), named as the UKF's: ``mean`` [n] (the estimate at
``t``: predicted one slot each call, re-estimated from the new anchor where a packet is
used), ``anchor_mean`` [n] (the base at the anchor: ``x(a) - c(a)`` known, else ``x(a)``),
``anchor_cov`` [n, n] (``P_a``), ``since_anchor`` [1] int64 (``t - a``) and
``held_control`` [c] (the control of the anchor's packet).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.checks import check_choice
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.filtering.control_response import ControlResponse
from laa_rl.estimators.filtering.linear_model import LinearModel, Matrix
from laa_rl.estimators.filtering.packets import STALE_POLICIES, check_ages, packet_lag, usable
from laa_rl.estimators.kalman_sequence import kalman_sequence
from laa_rl.ring_buffer import LagBound
from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices
from laa_rl.systems.params import LinearVehicleParams, with_overrides

State = dict[str, torch.Tensor]
Matrices = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
#: an anchor's ``(base [K, n], cov [K, n, n], held control [K, c])``
Anchor = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
_F64 = torch.float64


def vehicle_matrices(params: LinearVehicleParams) -> Matrices:
    """``(F, B, Q)`` of eq. 7 for ``params`` (float64)."""
    f, b = transition_matrices(params.dt, dtype=_F64)
    return f, b, process_noise_cov(params.noise_var, dtype=_F64)


def vehicle_params(params: LinearVehicleParams | Mapping[str, Any] | None) -> LinearVehicleParams:
    """The vehicle's physics from ``params``, a mapping of its fields, or ``None`` (the
    paper's)."""
    if isinstance(params, Mapping):
        params = with_overrides(LinearVehicleParams, None, params)
    return with_overrides(LinearVehicleParams, params, {})


class KalmanFilterEstimator(EstimatorBase):
    """Batched infinite-buffer TVKF of a linear model (see the module docstring).

    Args:
        control_model: ``"known"``, ``"held"`` or ``"noise"``
            (:mod:`~laa_rl.estimators.filtering.linear_model`).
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

    Attributes:
        model: the :class:`~laa_rl.estimators.filtering.linear_model.LinearModel`; ``F``,
            ``B``, ``Q`` (the effective process noise), ``R``: its matrices.
        params: the vehicle's physics (``None`` for a model given as ``F, B, Q``).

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
        check_choice("stale", stale, STALE_POLICIES)
        given = [name for name, m in (("F", F), ("B", B), ("Q", Q)) if m is not None]
        if given and len(given) < 3:
            raise ValueError(f"give all of F, B, Q or none (the vehicle's), got only {given}")
        self.params = None
        if not given:  # the linear vehicle of params
            self.params = vehicle_params(params)
            F, B, Q = vehicle_matrices(self.params)
            control_var = self.params.control_var if control_var is None else control_var
        elif params is not None:
            raise ValueError("params (the vehicle's physics) is used only without F, B, Q")
        model = LinearModel(
            F, B, Q, control_model=control_model, control_var=control_var, R=R, meas_var=meas_var
        )
        n, c = model.n, model.c
        self.state_specs = {
            "mean": ((n,), _F64),
            "anchor_mean": ((n,), _F64),
            "anchor_cov": ((n, n), _F64),
            "since_anchor": ((1,), torch.int64),
            "held_control": ((c,), _F64),
        }
        super().__init__(n + c, n, age_key, out_key, **keys_and_mode)
        self.model, self.control_model, self.stale = model, control_model, stale
        self.return_cov = bool(return_cov)
        if not self.return_cov:
            self.out_keys = [k for k in self.out_keys if k != self.key("cov")]
        self.n, self.c, self.meas_var = n, c, float(meas_var)
        self.F, self.B, self.Q, self.R = model.F, model.B, model.Q, model.R  # filterpy's names
        self._response = ControlResponse(model.F, model.B, self.initial_capacity)  # known's c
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
        params = vehicle_params(params)
        F, B, Q = vehicle_matrices(params)
        kwargs.setdefault("control_var", params.control_var)
        est = cls(control_model, F=F, B=B, Q=Q, **kwargs)
        est.params = params
        return est

    # --- the module-side history ------------------------------------------------------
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

    # --- one slot ---------------------------------------------------------------------
    def _step(self, inp: StepInputs, st: State) -> tuple[torch.Tensor, State, State]:
        check_ages(inp.age, self.age_key, self.control_model == "known")
        init = inp.is_init
        any_init = bool(init.any())
        since, mean = st["since_anchor"][:, 0] + 1, st["mean"]
        anchor = (st["anchor_mean"], st["anchor_cov"], st["held_control"])
        u_prev = inp.measurement[:, self.n :]
        mean = self.model.predict_slot(mean, self.model.slot_control(u_prev, anchor[2]))
        if any_init:  # restart from y~(0): base z (c = 0), covariance R, age 0
            z = inp.measurement[:, : self.n]
            restart = (z, self.R.expand(z.shape[0], -1, -1), u_prev)
            anchor = tuple(where_rows(init, a, b) for a, b in zip(restart, anchor, strict=True))
            since, mean = since.masked_fill(init, 0), where_rows(init, z, mean)
        self._lag_bound.advance()
        self._ensure_tables(since)
        response = None
        if self.control_model == "known":  # c(t), and the ring of c back to every anchor
            response = self._response.next_call(u_prev, init, any_init, since, self._lag_bound)
        packets = inp.received & ~init if any_init else inp.received
        anchor, since, mean = self._use_packets(inp, packets, anchor, since, mean, response)
        extras = {}
        if self.return_cov:
            base, cov, held = anchor
            extras["cov"] = self.model.predict(base[:, :, None], cov, held[:, :, None], since)[1]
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
        model = self.model
        post_base, post_cov = model.posterior(
            base[:, :, None], cov, held[:, :, None], gap, model.measured_base(z, c_stamp)
        )
        base_now, _ = model.predict(post_base, None, packet_control, lag)
        estimate = model.estimate_of(base_now, c_now)[:, :, 0]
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
        tables = self.model.tables
        if not self._lag_bound.below(tables.size, since):
            tables.ensure(self._lag_bound.value)

    # --- a whole sequence -------------------------------------------------------------
    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """Estimates [N, T, n] of a sequence (:mod:`laa_rl.estimators.kalman_sequence`;
        ``stale="clamp"``: the per-slot module, slot by slot)."""
        if self.stale != "ignore":
            return super()._filter_sequence(inputs)
        check_ages(inputs.age, self.age_key, self.control_model == "known")
        return kalman_sequence(self.model, inputs)
