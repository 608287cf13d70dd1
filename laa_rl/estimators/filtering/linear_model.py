"""A linear model as the Kalman filter uses it: its equations, its control model, and the
prediction of anchors over any number of slots.

Model: ``x(k+1) = F x(k) + B u(k) + w(k)``, ``w ~ N(0, Q)`` (``F [n, n]``, ``B [n, c]``;
filterpy's ``KalmanFilter`` names; the vehicle's eq. 7: ``Q = process_noise_cov(noise_var)``);
the measurement ``y = [x, u]`` holds the state first (``n`` components), then the control
(``c``): ``z = H x + v`` with ``H = I_n`` on the state part of y~ and ``v ~ N(0, R)``, ``R =
meas_var * I`` with ``meas_var = 1e-9`` by default (or a given ``[n, n]`` matrix): the paper's
measurement is exact; a tiny ``R`` keeps ``S = H P H^T + R`` invertible when ``P`` is tiny (at
reset, or with the noise switched off) and changes the posterior by ~1e-9 (relative).

The equations are :func:`~laa_rl.estimators.filtering.kalman_equations.predict` and
:func:`~laa_rl.estimators.filtering.kalman_equations.update` (filterpy's, batched). The
filter keeps the posterior at the stamp of the newest measurement it has used (the
*anchor*); a prediction over ``k`` slots is one ``predict`` with the ``k``-step matrices
``F^k``, ``Qsum_k``, ``Gsum_k`` (:class:`~laa_rl.estimators.filtering.power_tables.PowerTables`,
grown by doubling), so a packet costs the same few batched ops on the rows that received
one, whatever its age -- no loop over slots or envs.

Control models (``control_model``), all in :class:`LinearModel`:

``"known"``
    every applied control is known: under the age layer's ``known_control`` mode the control
    part of y~(t) is u(t-1) with age 0. The known controls enter through the open-loop
    response ``c(t) = F c(t-1) + B u(t-1)``
    (:mod:`~laa_rl.estimators.filtering.control_response`): the filter runs on the *base*
    ``x - c``, which the controls do not move, measures it as ``z - c(s)``
    (:meth:`LinearModel.measured_base`) and estimates ``x(t) = base(t) + c(t)``
    (:meth:`LinearModel.estimate_of`).
``"held"``
    the paper's network-control baseline: the control part of the last processed packet,
    u(s-1), is applied at every slot after the anchor until a newer packet arrives
    (``B u`` summed over ``k`` slots: ``Gsum_k u``).
``"noise"``
    unknown controls are zero-mean noise of covariance ``control_var * I`` (the vehicle's
    default: the variance of ``U[-accel_max, accel_max]``, 3 (m/s^2)^2), ``Q_eff = Q + B
    Sigma_u B^T``: the best linear estimator when the controls are unknown.
"""

from __future__ import annotations

import torch

from laa_rl.checks import check_choice, check_positive
from laa_rl.estimators.filtering.kalman_equations import (
    predict,
    predict_mean,
    predict_mean_rows,
    update,
)
from laa_rl.estimators.filtering.power_tables import PowerTables

__all__ = ["CONTROL_MODELS", "LinearModel"]

CONTROL_MODELS = ("known", "held", "noise")
Matrix = torch.Tensor | list
_F64 = torch.float64


class LinearModel:
    """``F``, ``B``, ``Q``, ``R`` and the control model of a Kalman filter (module docstring).

    Args:
        F, B, Q: the model, ``[n, n]``, ``[n, c]``, ``[n, n]`` (any dtype; kept in float64).
        control_model: ``"known"``, ``"held"`` or ``"noise"``.
        control_var: the controls' variance per axis (needed for ``"noise"``, >= 0).
        R: measurement-noise covariance ``[n, n]``; default ``meas_var * I``.
        meas_var: ``R = meas_var * I`` (> 0).

    Attributes:
        F, B: as given; Q: the effective process noise (``Q + control_var B B^T`` for
            ``"noise"``); R: ``[n, n]``; n, c: the state and control sizes; tables: the
            ``k``-step matrices of ``F``, ``B``, ``Q``.
    """

    def __init__(
        self,
        F: Matrix,
        B: Matrix,
        Q: Matrix,
        *,
        control_model: str = "known",
        control_var: float | None = None,
        R: Matrix | None = None,
        meas_var: float = 1e-9,
    ) -> None:
        check_choice("control_model", control_model, CONTROL_MODELS)
        check_positive("meas_var", meas_var)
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
        if control_model == "noise":
            q = q + control_var * b @ b.mT
        self.control_model = control_model
        self.n, self.c = n, c
        self.F, self.B, self.Q = f, b, q
        # one path for any R: the scalar form of update() (R = r I) measured no faster here
        # (benchmarks/README.md, the filters' shortcuts)
        R = meas_var * torch.eye(n, dtype=_F64) if R is None else torch.as_tensor(R, dtype=_F64)
        self.R = R
        if self.R.shape != (n, n):
            raise ValueError(f"R must be [{n}, {n}], got {list(self.R.shape)}")
        self.tables = PowerTables(f, b, q)

    def slot_control(self, u_prev: torch.Tensor, held: torch.Tensor) -> torch.Tensor | None:
        """The control moving every env from ``t - 1`` to ``t`` [N, c]: ``u_prev`` =
        u(t-1) (known), the ``held`` control (held), none (noise: it is in ``Q``)."""
        if self.control_model == "known":
            return u_prev
        return held if self.control_model == "held" else None

    def predict_slot(self, mean: torch.Tensor, control: torch.Tensor | None) -> torch.Tensor:
        """Estimates ``mean`` [N, n] (rows) predicted one slot: ``x = F x + B u``."""
        return predict_mean_rows(mean, self.F, control, self.B)

    def predict(
        self,
        base: torch.Tensor,
        cov: torch.Tensor | None,
        held: torch.Tensor,
        k: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Anchors (``base [K, n, 1]``, ``cov [K, n, n]``, held control ``[K, c, 1]``)
        predicted ``k`` slots (int64 [K], each below ``tables.size``) with the ``k``-step
        matrices; ``cov=None``: the mean only. The held control drives the base through
        ``Gsum_k``; known controls are in the response (:meth:`measured_base`,
        :meth:`estimate_of`), unknown ones in ``Q``."""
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

    def posterior(
        self,
        base: torch.Tensor,
        cov: torch.Tensor,
        held: torch.Tensor,
        gap: torch.Tensor,
        z_base: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The anchors predicted ``gap`` slots to the packets' stamps, then updated with
        the measured base ``z_base`` [K, n, 1]: the new anchors' ``(base, cov)``."""
        prior_base, prior_cov = self.predict(base, cov, held, gap)
        return update(prior_base, prior_cov, z_base, self.R)

    @staticmethod
    def measured_base(z: torch.Tensor, response_at_stamp: torch.Tensor | None) -> torch.Tensor:
        """The measurement of the base: ``z - c(s)`` (known), else ``z``."""
        return z if response_at_stamp is None else z - response_at_stamp

    @staticmethod
    def estimate_of(base: torch.Tensor, response_now: torch.Tensor | None) -> torch.Tensor:
        """The state estimate from the base: ``base + c(t)`` (known), else ``base``."""
        return base if response_now is None else base + response_now
