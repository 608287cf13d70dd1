"""The unscented transform and the readable reference steps of the UKF, batched.

:func:`unscented_transform` is filterpy's (``filterpy.kalman.unscented_transform``):
weighted mean and covariance of sigma points passed through a function. :func:`unscented_predict`
and :func:`unscented_update` are filterpy's ``UnscentedKalmanFilter.predict`` / ``update``
written plainly over a leading batch ``[K]``; the UKF's fast steps
(:mod:`laa_rl.estimators.filtering.cartpole_unscented`, and
:func:`~laa_rl.estimators.filtering.kalman_equations.update` for an identity measurement) are
tested against them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints

__all__ = ["unscented_predict", "unscented_transform", "unscented_update"]


def unscented_transform(
    sigmas: torch.Tensor,
    Wm: torch.Tensor,
    Wc: torch.Tensor,
    noise_cov: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``[K, n]`` and covariance ``[K, n, n]`` of transformed sigma points
    ``[K, 2m + 1, n]`` with weights ``Wm``, ``Wc`` ``[2m + 1]``, plus ``noise_cov``."""
    # x = sum_i Wm_i X_i
    x = torch.einsum("s,ksn->kn", Wm, sigmas)
    # P = sum_i Wc_i (X_i - x)(X_i - x)^T + noise_cov
    dev = sigmas - x[:, None, :]
    P = torch.einsum("s,ksi,ksj->kij", Wc, dev, dev)
    return x, P if noise_cov is None else P + noise_cov


def unscented_predict(
    x: torch.Tensor,
    P: torch.Tensor,
    fx: Callable[[torch.Tensor], torch.Tensor],
    points: MerweScaledSigmaPoints,
    Q: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Prior of ``x' = fx(x) + w``, ``w ~ N(0, Q)``: the sigma points of ``(x, P)`` through
    ``fx`` (``[K, 2n + 1, n]`` -> same), then :func:`unscented_transform`."""
    sigmas_f = fx(points.sigma_points(x, P))
    return unscented_transform(sigmas_f, points.Wm, points.Wc, Q)


def unscented_update(
    x: torch.Tensor,
    P: torch.Tensor,
    z: torch.Tensor,
    R: torch.Tensor,
    hx: Callable[[torch.Tensor], torch.Tensor],
    points: MerweScaledSigmaPoints,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior after ``z = hx(x) + v``, ``v ~ N(0, R)``, from the sigma points of the prior
    ``(x [K, n], P [K, n, n])``; ``z`` ``[K, m]``."""
    sigmas_f = points.sigma_points(x, P)
    sigmas_h = hx(sigmas_f)
    # zp, S = UT(sigmas_h) + R                the predicted measurement, its covariance
    zp, S = unscented_transform(sigmas_h, points.Wm, points.Wc, R)
    # Pxz = sum_i Wc_i (X_i - x)(Z_i - zp)^T  the cross covariance
    Pxz = torch.einsum("s,ksi,ksj->kij", points.Wc, sigmas_f - x[:, None], sigmas_h - zp[:, None])
    # K = Pxz S^-1
    K = torch.linalg.solve(S, Pxz.mT).mT
    # x = x + K (z - zp),  P = P - K S K^T
    x = x + (K @ (z - zp)[..., None])[..., 0]
    return x, P - K @ S @ K.mT
