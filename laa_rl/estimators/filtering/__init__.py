"""The filter math, each piece written once, in pure batched torch (no TensorDict).

Where the equations are:

* :mod:`~laa_rl.estimators.filtering.kalman_equations` -- ``predict`` / ``update`` of the
  Kalman filter (filterpy's names and equations), used by the KF and by the UKF's update;
* :mod:`~laa_rl.estimators.filtering.linear_model` -- a linear model as the KF uses it
  (``LinearModel``: ``F``, ``B``, ``Q``, ``R``, the control models, anchors predicted over
  any number of slots and updated);
* :mod:`~laa_rl.estimators.filtering.power_tables` -- ``F^k``, ``sum F^j Q F^jT``,
  ``sum F^j B``: a ``k``-slot prediction as one ``predict``;
* :mod:`~laa_rl.estimators.filtering.control_response` -- the open-loop response of known
  controls (the KF's ``known`` model);
* :mod:`~laa_rl.estimators.filtering.sigma_points` -- Van der Merwe's scaled sigma points;
* :mod:`~laa_rl.estimators.filtering.unscented` -- the unscented transform and the readable
  reference UKF steps;
* :mod:`~laa_rl.estimators.filtering.transition_model` -- a model ``f(x, u, dt)`` as the UKF
  uses it (``TransitionModel``: its predictions of few rows and of many);
* :mod:`~laa_rl.estimators.filtering.cartpole_unscented` -- the cartpole as such a model,
  with its fast predictions (tested against the reference);
* :mod:`~laa_rl.estimators.filtering.packets` -- a packet's lag, the stale policy, the age
  checks, shared by both filters.

The estimators built on them: :mod:`laa_rl.estimators.kalman` (with
:mod:`~laa_rl.estimators.kalman_sequence`), :mod:`laa_rl.estimators.ukf` (with
:mod:`~laa_rl.estimators.ukf_history`), both reading a sequence's packets through
:mod:`~laa_rl.estimators.packet_events`.
"""

from laa_rl.estimators.filtering.kalman_equations import (
    predict,
    predict_mean,
    predict_mean_rows,
    update,
)
from laa_rl.estimators.filtering.linear_model import LinearModel
from laa_rl.estimators.filtering.power_tables import PowerTables
from laa_rl.estimators.filtering.sigma_points import MerweScaledSigmaPoints, merwe_weights
from laa_rl.estimators.filtering.transition_model import TransitionModel
from laa_rl.estimators.filtering.unscented import (
    unscented_predict,
    unscented_transform,
    unscented_update,
)

__all__ = [
    "LinearModel",
    "MerweScaledSigmaPoints",
    "PowerTables",
    "TransitionModel",
    "merwe_weights",
    "predict",
    "predict_mean",
    "predict_mean_rows",
    "unscented_predict",
    "unscented_transform",
    "unscented_update",
    "update",
]
