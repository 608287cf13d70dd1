"""Estimators: y^(t) from y~(t), its age and the estimator's own state.

All share the interface of :class:`laa_rl.estimators.base.EstimatorBase` (read
``received_measurement``, an age key, ``received``, ``is_init``; write ``out_key``; state
under ``f"{out_key}_<name>"`` with primers), so one evaluation loop runs them all.

* :class:`KalmanFilterEstimator` -- infinite-buffer TVKF of a linear model ``F``, ``B``,
  ``Q`` (the linear vehicle by default; known / held / noise controls).
* :class:`UKFEstimator` -- unscented KF with the same aged-packet handling, of a model given
  as torch callables (the cartpole by default; known / held controls).
* :class:`HoldEstimator`, :class:`DeadReckoningEstimator` -- model-free floors;
  :class:`ExtrapolationEstimator` -- dead reckoning of any system (finite differences).
* ``LAA`` -- the paper's LSTM estimator (``laa_rl.estimators.laa``).
"""

from __future__ import annotations

from laa_rl.estimators.extrapolation import ExtrapolationEstimator
from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.estimators.laa import LAA
from laa_rl.estimators.simple import DeadReckoningEstimator, HoldEstimator
from laa_rl.estimators.ukf import UKFEstimator

__all__ = [
    "LAA",
    "DeadReckoningEstimator",
    "ExtrapolationEstimator",
    "HoldEstimator",
    "KalmanFilterEstimator",
    "UKFEstimator",
]
