"""The module-side history of the KF and the UKF as plain tensors, saved and restored.

The KF (:class:`~laa_rl.estimators.KalmanFilterEstimator`) and the UKF
(:class:`~laa_rl.estimators.UKFEstimator`) keep, besides their tensordict state, history in
the module itself ("one module instance serves one batch of envs, called once per slot in
order"): rings indexed by the module's call counter, and the bound that says when they
grow. The online estimator gives each stream its own copy of such a module
(:class:`~laa_rl.online.cores.ModuleCore`); :func:`history_state` reads one copy's history
as tensors and :func:`load_history_state` writes it back, so that a restored module
continues exactly as the one that never stopped.

What is saved (every ring may be absent before the first call: then ``[0, ...]``):

* KF: the known-control response ring ``response_ring [C, 1, n]`` and its call counter
  ``response_calls``; the lag bound ``lag_bound`` (when the power tables grow; their
  entries do not depend on when they grow, so the tables themselves are a cache, rebuilt);
* UKF: the rings ``mean [C, 1, 3]``, ``cov [C, 1, 3, 3]``, ``force [C, 1]``, the call counter
  ``calls`` and the lag bound ``lag_bound`` (the catch-up's work space is rebuilt).

The filters do not expose this state publicly; this module reads the attributes the
filters keep it in (``KalmanFilterEstimator._response``, ``._lag_bound``;
``UKFEstimator.history``), in one place, and its round trip is tested
(``tests/test_online.py``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.estimators.ukf import UKFEstimator

_F64 = torch.float64


def _scalar(value: int) -> torch.Tensor:
    return torch.tensor(int(value), dtype=torch.int64)


def _ring(ring: torch.Tensor | None, trailing: tuple[int, ...], dtype=_F64) -> torch.Tensor:
    """``ring`` cloned, or an empty ``[0, *trailing]`` when it does not exist yet."""
    return torch.zeros(0, *trailing, dtype=dtype) if ring is None else ring.clone()


def ring_entries(module: torch.nn.Module) -> tuple[str, ...]:
    """The entries of :func:`history_state` whose leading dim (a ring's capacity) may
    differ between two modules of the same kind."""
    if isinstance(module, KalmanFilterEstimator):
        return ("response_ring",)
    if isinstance(module, UKFEstimator):
        return ("mean", "cov", "force")
    return ()


def history_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The module-side history of one KF or UKF (one stream) as tensors (copies)."""
    if isinstance(module, KalmanFilterEstimator):
        response = module._response
        return {
            "response_ring": _ring(response.ring, (1, module.n)),
            "response_calls": _scalar(response.calls),
            "lag_bound": _scalar(module._lag_bound.value),
        }
    if isinstance(module, UKFEstimator):
        history = module.history
        return {
            "mean": _ring(history.mean, (1, 3)),
            "cov": _ring(history.cov, (1, 3, 3)),
            "force": _ring(history.force, (1,)),
            "calls": _scalar(history.calls),
            "lag_bound": _scalar(history.lag_bound.value),
        }
    raise TypeError(f"{type(module).__name__} keeps no module-side history")


def load_history_state(module: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Write :func:`history_state`'s ``state`` (checked by the caller) into ``module``."""

    def ring(name: str) -> torch.Tensor | None:
        value = state[name]
        return None if value.shape[0] == 0 else value.clone()

    if isinstance(module, KalmanFilterEstimator):
        module._response.ring = ring("response_ring")
        module._response.calls = int(state["response_calls"])
        module._lag_bound.value = int(state["lag_bound"])
        return
    if isinstance(module, UKFEstimator):
        history = module.history
        history.mean, history.cov, history.force = ring("mean"), ring("cov"), ring("force")
        history.calls = int(state["calls"])
        history.lag_bound.value = int(state["lag_bound"])
        if history.mean is not None:
            history._new_work_space()  # the catch-up's scratch arrays, sized to the rings
        return
    raise TypeError(f"{type(module).__name__} keeps no module-side history")
