"""A system's model as the UKF uses it: a transition ``f(x, u, dt)`` and its predictions.

:class:`TransitionModel` wraps a torch callable ``f(x [..., n], u [..., m], dt) -> x'``
(filterpy's ``fx``, batched over leading dims) and gives the UKF
(:class:`~laa_rl.estimators.UKFEstimator`) the two unscented predictions it needs:

* :meth:`TransitionModel.row_predictor` -- few rows, means as rows ``[K, n]`` (the per-slot
  catch-up and the whole-sequence chain);
* :meth:`TransitionModel.column_predictor` -- many rows, component-major ``[n, K]`` (the
  whole-sequence propagation).

Here both are :func:`~laa_rl.estimators.filtering.unscented.unscented_predict` (filterpy's
``UnscentedKalmanFilter.predict``); a model with a faster form of them subclasses this
class (the cartpole:
:class:`~laa_rl.estimators.filtering.cartpole_unscented.CartpoleModel`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from laa_rl.checks import check_positive
from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints
from laa_rl.estimators.filtering.unscented import unscented_transform

__all__ = [
    "ColumnPredictor",
    "RowPredictor",
    "Transition",
    "TransitionModel",
    "check_factorizations",
    "not_positive_definite",
]

#: ``f(x [..., n], u [..., m], dt) -> x' [..., n]``
Transition = Callable[[torch.Tensor, torch.Tensor, float], torch.Tensor]
_F64 = torch.float64


def not_positive_definite() -> torch.linalg.LinAlgError:
    """The error of a covariance that lost positive definiteness."""
    return torch.linalg.LinAlgError(
        "UKF covariance lost positive definiteness (Cholesky failed); "
        "increase process_var or meas_var"
    )


def check_factorizations(infos: list[torch.Tensor]) -> None:
    """Raise :func:`not_positive_definite` if a Cholesky factorisation failed (one sync)."""
    if infos and bool(torch.cat(infos).any()):
        raise not_positive_definite()


class RowPredictor:
    """One unscented prediction of ``K`` rows (means as rows), into given tensors.

    Args:
        model: the transition.
        points: the sigma points (``n`` = the model's state size).
        Q: process-noise covariance ``[n, n]``.
    """

    def __init__(
        self, model: TransitionModel, points: MerweScaledSigmaPoints, Q: torch.Tensor
    ) -> None:
        self.model, self.points, self.Q = model, points, Q

    def __call__(
        self,
        mean_chol: torch.Tensor,
        cov: torch.Tensor,
        control: torch.Tensor,
        out_mean: torch.Tensor,
        out_cov: torch.Tensor,
        infos: list[torch.Tensor],
    ) -> None:
        """Predict ``K`` rows into ``out_mean`` [K, n] and ``out_cov`` [K, n, n].

        ``mean_chol`` [K, n, n + 1] holds the mean in column 0 (the other columns are a work
        space for the Cholesky factor of ``cov``); ``control`` is ``[K, m]``. The
        factorisation is unchecked; its ``info`` is appended to ``infos``
        (:func:`check_factorizations`).
        """
        chol, info = torch.linalg.cholesky_ex(self.points.spread * cov)  # filterpy's sqrt
        infos.append(info)
        mean = mean_chol[:, :, 0]
        cols = chol.mT  # [K, n (column), n (component)]
        sigmas = torch.cat([mean[:, None], mean[:, None] + cols, mean[:, None] - cols], 1)
        per_sigma = control[:, None, :].expand(-1, sigmas.shape[1], -1)
        moved = self.model(sigmas, per_sigma)
        new_mean, new_cov = unscented_transform(moved, self.points.Wm, self.points.Wc, self.Q)
        out_mean.copy_(new_mean)
        out_cov.copy_(new_cov)

    def predict(
        self, mean: torch.Tensor, cov: torch.Tensor, control: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior of means ``[K, n]``, covariances ``[K, n, n]`` under controls ``[K, m]``,
        in new tensors; raises ``LinAlgError`` if a covariance is not positive definite."""
        out_mean, out_cov, infos = torch.empty_like(mean), torch.empty_like(cov), []
        n = mean.shape[1]
        mean_chol = mean.new_empty(mean.shape[0], n, n + 1)
        mean_chol[:, :, 0] = mean
        self(mean_chol, cov, control.to(mean.dtype), out_mean, out_cov, infos)
        check_factorizations(infos)
        return out_mean, out_cov


class ColumnPredictor:
    """One unscented prediction of ``K`` rows stored component-major (``[n, K]``); here the
    row prediction on the transposed rows. A covariance that is not positive definite gives
    NaN (the caller checks).

    Args:
        model, points, Q: as :class:`RowPredictor`.
    """

    def __init__(
        self, model: TransitionModel, points: MerweScaledSigmaPoints, Q: torch.Tensor
    ) -> None:
        self.rows = RowPredictor(model, points, Q)

    def __call__(
        self, mean: torch.Tensor, cov: torch.Tensor, control: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior ``(mean [n, K], cov [n, n, K])`` under ``control`` [K, m]."""
        n, k = mean.shape
        mean_chol = mean.new_empty(k, n, n + 1)
        mean_chol[:, :, 0] = mean.T
        rows_cov = cov.permute(2, 0, 1)
        out_mean, out_cov, infos = mean.new_empty(k, n), mean.new_empty(k, n, n), []
        self.rows(mean_chol, rows_cov, control, out_mean, out_cov, infos)
        out_mean.masked_fill_((infos[0] != 0)[:, None], float("nan"))  # no sync here
        return out_mean.T, out_cov.permute(1, 2, 0)


class TransitionModel:
    """The model ``x(t+1) = f(x(t), u(t), dt)`` of the filter state (the first
    ``state_dim`` components of y) under the control ``u`` (the other ``control_dim``).

    Args:
        transition: ``f(x [..., n], u [..., m], dt) -> x' [..., n]`` in torch (float64),
            batched over leading dims (sigma points ``[K, 2n + 1, n]``).
        state_dim: ``n``.
        control_dim: ``m`` (0: no control).
        dt: slot length, s, passed to ``transition``.

    Attributes:
        default_control_var: the variance of the unknown change of control a held-control
            filter assumes when given none (0 here; the cartpole's ``2 force_mag^2``).
    """

    default_control_var: float = 0.0

    def __init__(
        self, transition: Transition, state_dim: int, control_dim: int, dt: float = 1.0
    ) -> None:
        if not callable(transition):
            raise ValueError(f"transition={transition!r} must be a callable f(x, u, dt)")
        if int(state_dim) < 1 or int(control_dim) < 0:
            raise ValueError(
                f"need state_dim >= 1 and control_dim >= 0, got {state_dim}, {control_dim}"
            )
        self.transition = transition
        self.state_dim, self.control_dim = int(state_dim), int(control_dim)
        self.dt = check_positive("dt", dt)

    def __call__(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """One slot of the model, ``transition(state, control, dt)``."""
        return self.transition(state, control, self.dt)

    def control_response(self, at: Sequence[float] | None = None) -> torch.Tensor:
        """``b [n, m]``: the one-slot response to a unit control at the state ``at``
        (default zeros), by central difference around zero control."""
        n, m = self.state_dim, self.control_dim
        state = torch.zeros(n, dtype=_F64) if at is None else torch.tensor(at, dtype=_F64)
        if state.shape != (n,):
            raise ValueError(f"linearize_at={list(at)} must have {n} entries (the state)")
        unit = torch.eye(m, dtype=_F64)
        plus = self(state.expand(m, n), unit)
        minus = self(state.expand(m, n), -unit)
        return ((plus - minus) / 2.0).mT

    def row_predictor(self, points: MerweScaledSigmaPoints, Q: torch.Tensor) -> RowPredictor:
        """The unscented prediction of few rows (see the module docstring)."""
        return RowPredictor(self, points, Q)

    def column_predictor(self, points: MerweScaledSigmaPoints, Q: torch.Tensor) -> ColumnPredictor:
        """The unscented prediction of many rows, component-major."""
        return ColumnPredictor(self, points, Q)
