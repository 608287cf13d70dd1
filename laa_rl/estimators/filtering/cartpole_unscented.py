"""The cartpole as a UKF model, with its fast unscented predictions.

:class:`CartpoleModel` is the cartpole's
:class:`~laa_rl.estimators.filtering.transition_model.TransitionModel` (the transition
:func:`cartpole_transition`, control the force ``F(t-1)``), whose two predictions are the
classes below instead of the generic ones. Both compute
:func:`~laa_rl.estimators.filtering.unscented.unscented_predict` with the Merwe points
(:class:`~laa_rl.estimators.filtering.sigma_points.MerweScaledSigmaPoints`) and the cartpole
model (:func:`~laa_rl.systems.cartpole.cartpole_step`) on the filter state
``(theta, theta_dot, x_dot)`` -- the measured components, in the measurement's order; the
cart position does not enter their dynamics and is 0 when calling the model. They are
rearranged for the two shapes of work the UKF has, and tested equal to the reference:

* :class:`RowUnscentedPredict` -- few rows, means as rows ``[K, 3]`` (the per-slot module's
  catch-up and the sequence path's chain): a fixed number of torch ops around one model
  call on all ``[K, 7, 4]`` sigma points (Cholesky, sigma points and moments as matmuls with
  constant maps, ``P = Y Y^T + Q`` as one ``baddbmm``).
* :class:`ColumnUnscentedPredict` -- many rows, component-major ``[3, K]`` (the sequence
  path's propagation): elementwise ops over contiguous rows, the 3 x 3 Cholesky factor in
  closed form (:func:`cholesky_3x3`: batched LAPACK on 3 x 3 matrices costs several times
  more at these sizes; ``python benchmarks/bench.py filters --cholesky`` times both), and the
  accelerations on the 5 distinct ``(theta, theta_dot)`` of the 7 points.
"""

from __future__ import annotations

import torch

from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints
from laa_rl.estimators.filtering.transition_model import RowPredictor, TransitionModel
from laa_rl.systems.cartpole import (
    DEFAULT_CARTPOLE,
    cartpole_accelerations,
    cartpole_integrate,
    cartpole_step,
)
from laa_rl.systems.params import CartpoleParams

__all__ = [
    "N_STATE",
    "CartpoleModel",
    "ColumnUnscentedPredict",
    "RowUnscentedPredict",
    "cartpole_transition",
    "cholesky_3x3",
    "filter_to_gym",
    "gym_to_filter",
]

N_STATE = 3
N_SIGMA = 2 * N_STATE + 1
#: gym index (x, x_dot, theta, theta_dot) of each filter component (theta, theta_dot, x_dot)
GYM_INDEX = (2, 3, 1)
_F64 = torch.float64


def filter_to_gym(state: torch.Tensor) -> torch.Tensor:
    """``(theta, theta_dot, x_dot)`` [..., 3] -> gym order [..., 4] with ``x = 0``."""
    theta, theta_dot, x_dot = state.unbind(-1)
    return torch.stack([torch.zeros_like(theta), x_dot, theta, theta_dot], -1)


def gym_to_filter(gym: torch.Tensor) -> torch.Tensor:
    """Gym order [..., 4] -> ``(theta, theta_dot, x_dot)`` [..., 3]."""
    return gym[..., list(GYM_INDEX)]


def cartpole_transition(
    state: torch.Tensor,
    control: torch.Tensor,
    dt: float | None = None,
    params: CartpoleParams = DEFAULT_CARTPOLE,
) -> torch.Tensor:
    """One slot of the cartpole on filter states ``(theta, theta_dot, x_dot)`` [..., 3]
    under the force ``control[..., 0]`` (N): :func:`~laa_rl.systems.cartpole.cartpole_step`
    with ``x = 0``. The step is ``params.dt`` (``dt``, if given, must equal it)."""
    if dt is not None and dt != params.dt:
        raise ValueError(f"dt={dt} differs from the cartpole's params.dt={params.dt}")
    return gym_to_filter(cartpole_step(filter_to_gym(state), control[..., 0], params))


class CartpoleModel(TransitionModel):
    """The cartpole (``params``) as a UKF model: state ``(theta, theta_dot, x_dot)``, control
    the force, with the fast predictions of this module.

    A held-control filter assumes by default the force changes with variance
    ``2 force_mag^2`` (N^2), the variance of the difference of two independent forces
    ``+-force_mag``.
    """

    def __init__(self, params: CartpoleParams = DEFAULT_CARTPOLE) -> None:
        super().__init__(cartpole_transition, N_STATE, 1, params.dt)
        self.params = params
        self.default_control_var = 2 * params.force_mag**2

    def __call__(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        return cartpole_transition(state, control, None, self.params)

    def row_predictor(self, points: MerweScaledSigmaPoints, Q: torch.Tensor) -> RowPredictor:
        return RowUnscentedPredict(points, Q, self.params)

    def column_predictor(
        self, points: MerweScaledSigmaPoints, Q: torch.Tensor
    ) -> ColumnUnscentedPredict:
        return ColumnUnscentedPredict(points, Q, self.params)


class RowUnscentedPredict(RowPredictor):
    """One unscented prediction of ``K`` rows, in a fixed number of batched ops.

    Two constant maps do the linear work (gym order ``g``, filter order ``f``):

    * ``sigma_map`` ``[3 * 4, 4 * 7]``: ``[mean | L]`` (``[3, 4]``, ``L`` the lower
      Cholesky factor of ``P``) -> the 7 sigma points in gym order, component-major: ``x``,
      ``x + sqrt(n + lambda) L[:, k]``, ``x - sqrt(n + lambda) L[:, k]``;
    * ``stats_map`` ``[7 * 4, 3 + 3 * 7]``: the propagated points -> the mean ``sum Wm f(X)``
      and ``Y = (f(X) - m) sqrt|Wc|``, so ``P = Y diag(sign Wc) Y^T + Q``.

    Args:
        points: the sigma points (``n = 3``).
        Q: process-noise covariance ``[3, 3]``.
        params: the cartpole.
    """

    def __init__(
        self, points: MerweScaledSigmaPoints, Q: torch.Tensor, params: CartpoleParams
    ) -> None:
        self.points, self.Q, self.params = points, Q, params
        coef = torch.zeros(N_SIGMA, N_STATE + 1, dtype=_F64)  # point s = coef[s] @ [mean, L]
        coef[:, 0] = 1.0
        root = torch.sqrt(points.spread)
        for k in range(N_STATE):
            coef[1 + k, 1 + k], coef[1 + N_STATE + k, 1 + k] = root, -root
        sigma_map = torch.zeros(N_STATE, N_STATE + 1, 4, N_SIGMA, dtype=_F64)
        for i, gym_i in enumerate(GYM_INDEX):
            sigma_map[i, :, gym_i, :] = coef.mT
        center = torch.eye(N_SIGMA, dtype=_F64) - points.Wm[None, :]  # dev_s' = sum_s c f_s
        scaled = points.Wc.abs().sqrt()[:, None] * center
        stats_map = torch.zeros(N_SIGMA, 4, N_STATE + N_STATE * N_SIGMA, dtype=_F64)
        for i, gym_i in enumerate(GYM_INDEX):
            stats_map[:, gym_i, i] = points.Wm
            stats_map[:, gym_i, N_STATE + i * N_SIGMA : N_STATE + (i + 1) * N_SIGMA] = scaled.mT
        self.sigma_map = sigma_map.reshape(N_STATE * (N_STATE + 1), 4 * N_SIGMA)
        self.stats_map = stats_map.reshape(N_SIGMA * 4, -1)
        sign = torch.sign(points.Wc)
        self.weight_sign = None if bool((sign > 0).all()) else sign

    def __call__(
        self,
        mean_chol: torch.Tensor,
        cov: torch.Tensor,
        control: torch.Tensor,
        out_mean: torch.Tensor,
        out_cov: torch.Tensor,
        infos: list[torch.Tensor],
    ) -> None:
        """Predict ``K`` rows into ``out_mean`` [K, 3] and ``out_cov`` [K, 3, 3].

        ``mean_chol`` [K, 3, 4] holds the mean in column 0; the Cholesky factor of ``cov``
        is written into the other columns (a work space: no concatenation). ``control`` is
        the force ``[K, 1]``. The factorisation is unchecked; its ``info`` is appended to
        ``infos`` (see :func:`~laa_rl.estimators.filtering.transition_model.
        check_factorizations`).
        """
        k = mean_chol.shape[0]
        force = control[:, 0, None].expand(k, N_SIGMA)  # one per sigma point
        chol, info = torch.linalg.cholesky_ex(cov)
        infos.append(info)
        mean_chol[:, :, 1:].copy_(chol)
        sigmas = (mean_chol.view(k, -1) @ self.sigma_map).view(k, 4, -1)
        moved = cartpole_step(sigmas.mT, force, self.params)  # [K, 7, 4] gym order
        stats = moved.reshape(k, -1) @ self.stats_map
        out_mean.copy_(stats[:, :N_STATE])
        y = stats[:, N_STATE:].view(k, N_STATE, -1)
        y_left = y if self.weight_sign is None else y * self.weight_sign
        torch.baddbmm(self.Q, y_left, y.mT, out=out_cov)


def cholesky_3x3(cov: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The lower Cholesky factor of ``K`` symmetric 3 x 3 matrices stored component-major
    (``cov [3, 3, K]``), in closed form: ``(l00, l10, l20, l11, l21, l22)``, each ``[K]``.
    A matrix that is not positive definite gives NaN."""
    a00, _, _, a10, a11, _, a20, a21, a22 = cov.reshape(9, -1).unbind(0)
    l00 = a00.sqrt()
    l10, l20 = a10 / l00, a20 / l00
    l11 = (a11 - l10 * l10).sqrt()
    l21 = (a21 - l20 * l10) / l11
    l22 = (a22 - l20 * l20 - l21 * l21).sqrt()
    return l00, l10, l20, l11, l21, l22


class ColumnUnscentedPredict:
    """One unscented prediction of ``K`` rows stored component-major, for large ``K``.

    ``L`` is lower triangular in the order ``(theta, theta_dot, x_dot)``, so the points
    along its last two columns keep the centre's ``theta``, and those along the last one its
    ``theta_dot`` too: the 7 points have 5 distinct ``(theta, theta_dot)`` -- points 0, 1, 2,
    4, 5; points 3 and 6 share point 0's -- and the model's accelerations, which depend on
    nothing else, are evaluated on those 5
    (:func:`~laa_rl.systems.cartpole.cartpole_accelerations`, then
    :func:`~laa_rl.systems.cartpole.cartpole_integrate`). Their weights are the Merwe
    weights summed over the points each stands for.

    Args:
        points, Q, params: as :class:`RowUnscentedPredict`.
    """

    #: sigma point -> its distinct (theta, theta_dot) point of the 5
    distinct_of = torch.tensor([0, 1, 2, 0, 3, 4, 0])

    def __init__(
        self, points: MerweScaledSigmaPoints, Q: torch.Tensor, params: CartpoleParams
    ) -> None:
        self.params = params
        self.root = float(points.spread.sqrt())
        self.Wm, self.Wc = points.Wm, points.Wc
        merge = torch.zeros(5, N_SIGMA, dtype=_F64)
        merge[self.distinct_of, torch.arange(N_SIGMA)] = 1.0
        self.Wm_distinct, self.Wc_distinct = merge @ points.Wm, merge @ points.Wc
        self.Wc_merge = merge * points.Wc  # [5, 7]: sums Wc-weighted x_dot deviations
        self.q_column = Q.reshape(-1, 1)

    def __call__(
        self, mean: torch.Tensor, cov: torch.Tensor, control: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior ``(mean [3, K], cov [3, 3, K])`` of ``mean [3, K]``, ``cov [3, 3, K]``
        under the force ``control [K, 1]``. A covariance that is not positive definite gives
        NaN (the caller checks)."""
        force = control[:, 0]
        theta, theta_dot, x_dot = mean.unbind(0)
        l00, l10, l20, l11, l21, l22 = cholesky_3x3(cov)
        root = self.root
        d_theta, d_theta_dot0, d_theta_dot1 = l00 * root, l10 * root, l11 * root
        d_x_dot = (l20 * root, l21 * root, l22 * root)
        theta5 = torch.stack([theta, theta + d_theta, theta, theta - d_theta, theta])
        theta_dot5 = torch.stack(
            [
                theta_dot,
                theta_dot + d_theta_dot0,
                theta_dot + d_theta_dot1,
                theta_dot - d_theta_dot0,
                theta_dot - d_theta_dot1,
            ]
        )
        x_dot7 = torch.stack([x_dot, *(x_dot + d for d in d_x_dot), *(x_dot - d for d in d_x_dot)])
        x_acc5, theta_acc5 = cartpole_accelerations(theta5, theta_dot5, force[None], self.params)
        x_dot7, theta5, theta_dot5 = cartpole_integrate(
            x_dot7,
            theta5,
            theta_dot5,
            x_acc5.index_select(0, self.distinct_of),
            theta_acc5,
            self.params,
        )
        m_theta, m_theta_dot = self.Wm_distinct @ theta5, self.Wm_distinct @ theta_dot5
        m_x_dot = self.Wm @ x_dot7
        dev_theta, dev_theta_dot, dev_x_dot = (
            theta5 - m_theta,
            theta_dot5 - m_theta_dot,
            (x_dot7 - m_x_dot),
        )
        x_dot_weighted5 = self.Wc_merge @ dev_x_dot  # [5, K]
        wc5 = self.Wc_distinct
        c_tt = wc5 @ (dev_theta * dev_theta)
        c_td = wc5 @ (dev_theta * dev_theta_dot)
        c_dd = wc5 @ (dev_theta_dot * dev_theta_dot)
        c_tx = (dev_theta * x_dot_weighted5).sum(0)
        c_dx = (dev_theta_dot * x_dot_weighted5).sum(0)
        c_xx = self.Wc @ (dev_x_dot * dev_x_dot)
        new_cov = torch.stack([c_tt, c_td, c_tx, c_td, c_dd, c_dx, c_tx, c_dx, c_xx])
        new_cov += self.q_column
        return torch.stack([m_theta, m_theta_dot, m_x_dot]), new_cov.view(N_STATE, N_STATE, -1)
