"""Van der Merwe's scaled sigma points, batched (filterpy's ``MerweScaledSigmaPoints``).

For a state of size ``n`` with mean ``x`` and covariance ``P``, and ``lambda = alpha^2
(n + kappa) - n``, the ``2n + 1`` points are::

    X_0 = x,   X_{k+1} = x + [sqrt((n + lambda) P)]_k,   X_{n+k+1} = x - [sqrt((n + lambda) P)]_k

(``[.]_k`` the ``k``-th column of the lower Cholesky factor -- the ``k``-th row of
filterpy's upper one), with the weights::

    Wm_0 = lambda / (n + lambda),   Wc_0 = Wm_0 + 1 - alpha^2 + beta,
    Wm_i = Wc_i = 1 / (2 (n + lambda))   (i >= 1).

Van der Merwe, *Sigma-Point Kalman Filters for Probabilistic Inference in Dynamic
State-Space Models* (2004); the defaults of the UKF here, ``alpha = 1, beta = 2,
kappa = 0``, make every weight positive.
"""

from __future__ import annotations

import torch

from laa_rl.checks import check_positive

__all__ = ["MerweScaledSigmaPoints", "merwe_weights"]


def merwe_weights(
    n: int, alpha: float, beta: float, kappa: float, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(Wm [2n+1], Wc [2n+1], n + lambda)`` of the scaled sigma points (as filterpy)."""
    lambda_ = alpha**2 * (n + kappa) - n
    wm = torch.full((2 * n + 1,), 0.5 / (n + lambda_), dtype=dtype)
    wc = wm.clone()
    wm[0] = lambda_ / (n + lambda_)
    wc[0] = lambda_ / (n + lambda_) + (1 - alpha**2 + beta)
    return wm, wc, torch.tensor(n + lambda_, dtype=dtype)


class MerweScaledSigmaPoints:
    """The sigma points and weights above for a state of size ``n``.

    Attributes:
        n, alpha, beta, kappa: the parameters (``alpha > 0``).
        Wm, Wc: the weights of the mean and of the covariance, ``[2n + 1]``.
        spread: ``n + lambda``, the scale of ``P`` whose square root spreads the points.
    """

    def __init__(
        self,
        n: int,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 0.0,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        check_positive("alpha", alpha)
        self.n, self.alpha, self.beta, self.kappa = n, alpha, beta, kappa
        self.Wm, self.Wc, self.spread = merwe_weights(n, alpha, beta, kappa, dtype)

    def num_sigmas(self) -> int:
        """``2n + 1``."""
        return 2 * self.n + 1

    def sigma_points(self, x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """The points ``[K, 2n + 1, n]`` of means ``x [K, n]`` and covariances
        ``P [K, n, n]`` (positive definite: ``torch.linalg.cholesky`` raises otherwise)."""
        root = torch.linalg.cholesky(self.spread * P)  # lower: its columns spread the points
        cols = root.mT  # [K, n (column), n (component)]
        return torch.cat([x[:, None, :], x[:, None, :] + cols, x[:, None, :] - cols], dim=1)
