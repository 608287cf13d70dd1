"""The Kalman filter's two steps, batched: :func:`predict` and :func:`update`.

The equations and names are filterpy's (``filterpy.kalman.predict`` / ``update``, Labbe,
*Kalman and Bayesian Filters in Python*), in torch over a leading batch of ``K`` filters.
Vectors are columns, as in filterpy: ``x [K, n, 1]``, ``z [K, m, 1]``, ``u [K, c, 1]``;
matrices ``P, F, Q, B [K, ...]``; ``Q`` and ``R`` may also be one shared ``[n, n]`` /
``[m, m]`` matrix (broadcast). Both steps are a handful of batched BLAS calls (``bmm`` /
``baddbmm``: their fixed cost, not the arithmetic, dominates at these sizes), so the filters
call them on exactly the rows that need them.

A ``k``-step prediction of a time-invariant model is one :func:`predict` with the ``k``-step
matrices ``F^k``, ``sum_{j<k} F^j Q F^jT`` and ``sum_{j<k} F^j B``
(:class:`~laa_rl.estimators.filtering.power_tables.PowerTables`).
"""

from __future__ import annotations

import functools

import torch

__all__ = ["predict", "predict_mean", "predict_mean_rows", "update"]


def predict_mean(
    x: torch.Tensor,
    F: torch.Tensor,
    u: torch.Tensor | None = None,
    B: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mean half of :func:`predict`: ``x = F x + B u`` (``[K, n, 1]``).

    ``u`` ``None``: no control term. ``B`` ``None``: ``u`` is already in state units and is
    added as is (filterpy's default ``B = 1``).
    """
    Fx = torch.bmm(F, x)
    if u is None:
        return Fx
    return Fx + u if B is None else torch.baddbmm(Fx, B, u)


def predict_mean_rows(
    x: torch.Tensor,
    F: torch.Tensor,
    u: torch.Tensor | None = None,
    B: torch.Tensor | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`predict_mean` for ``N`` filters sharing one model, means as rows (the
    tensordict's layout): ``x [N, n]``, ``F [n, n]``, ``u [N, c]``, ``B [n, c]``; written
    into ``out`` [N, n] if given.

    ``x = F x + B u`` is ``x F^T + u B^T``: one ``addmm``, cheaper than a ``bmm`` over ``N``
    copies of ``F`` (the per-slot path of a filter pays it every slot).
    """
    if u is None:
        return torch.mm(x, F.mT, out=out)
    return torch.addmm(torch.mm(u, B.mT), x, F.mT, out=out)


def predict(
    x: torch.Tensor,
    P: torch.Tensor,
    F: torch.Tensor,
    Q: torch.Tensor,
    u: torch.Tensor | None = None,
    B: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Prior of ``x(k+1) = F x(k) + B u(k) + w(k)``, ``w ~ N(0, Q)``.

    Args:
        x: mean ``[K, n, 1]``.
        P: covariance ``[K, n, n]``.
        F: state transition ``[K, n, n]``.
        Q: process-noise covariance ``[K, n, n]`` or ``[n, n]``.
        u, B: control ``[K, c, 1]`` and control transition ``[K, n, c]`` (see
            :func:`predict_mean` for ``None``).

    Returns:
        the prior ``(x, P)``.
    """
    # x = F x + B u
    x = predict_mean(x, F, u, B)
    # P = F P F^T + Q
    P = torch.baddbmm(Q, torch.bmm(F, P), F.mT)
    return x, P


def update(
    x: torch.Tensor,
    P: torch.Tensor,
    z: torch.Tensor,
    R: torch.Tensor | float,
    H: torch.Tensor | None = None,
    joseph: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior after the measurement ``z = H x + v``, ``v ~ N(0, R)``.

    Args:
        x: prior mean ``[K, n, 1]``.
        P: prior covariance ``[K, n, n]`` (symmetric).
        z: measurement ``[K, m, 1]``.
        R: measurement-noise covariance ``[K, m, m]`` or ``[m, m]``, or a float ``r`` for
            ``R = r I`` (which saves a product).
        H: measurement function ``[K, m, n]``; ``None``: the identity (``m = n``, filterpy's
            default ``H = 1``), which saves its products.
        joseph: the covariance in Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` (filterpy's
            ``KalmanFilter.update``: stays symmetric positive definite under rounding), else
            ``P - K S K^T`` (filterpy's ``UnscentedKalmanFilter.update``).

    Returns:
        the posterior ``(x, P)``, ``P`` symmetrised (``(P + P^T) / 2``).
    """
    Hx = x if H is None else torch.bmm(H, x)
    HP = P if H is None else torch.bmm(H, P)
    scalar_R = not isinstance(R, torch.Tensor)
    eye_m = _identity(z.shape[-2], P.dtype, P.device)
    # y = z - H x                                   the residual
    y = z - Hx
    # S = H P H^T + R                               the system uncertainty
    HPHt = P if H is None else torch.bmm(HP, H.mT)
    S = torch.add(HPHt, eye_m, alpha=R) if scalar_R else HPHt + R
    # K = P H^T S^-1, as (S^-1 H P)^T (P and S symmetric)
    K = torch.linalg.solve_ex(S, HP)[0].mT
    # x = x + K y
    x = torch.baddbmm(x, K, y)
    if joseph:
        # P = (I - K H) P (I - K H)^T + K R K^T
        KH = K if H is None else torch.bmm(K, H)
        I_KH = _identity(P.shape[-1], P.dtype, P.device) - KH
        P = torch.bmm(torch.bmm(I_KH, P), I_KH.mT)
        if scalar_R:
            P = torch.baddbmm(P, K, K.mT, alpha=R)
        else:
            P = torch.baddbmm(P, torch.bmm(K, R.expand(K.shape[0], -1, -1)), K.mT)
    else:
        # P = P - K S K^T
        P = torch.baddbmm(P, torch.bmm(K, S), K.mT, alpha=-1.0)
    return x, torch.add(P, P.mT).mul_(0.5)


@functools.lru_cache(maxsize=16)
def _identity(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``I_n``, made once per (n, dtype, device): a per-call ``torch.eye`` costs more than
    the arithmetic it feeds (never written to)."""
    return torch.eye(n, dtype=dtype, device=device)
