"""The module-side history of the KF and the UKF, per stream, saved and restored.

The KF (:class:`~laa_rl.estimators.KalmanFilterEstimator`) and the UKF
(:class:`~laa_rl.estimators.UKFEstimator`) keep, besides their tensordict state, history in
the module itself ("one module instance serves one batch of envs, called once per slot in
order"): rings indexed by the module's call counter, and the bound that says when they
grow. Each filter exposes it as tensors (``history_state()`` / ``load_history_state()``,
its rings named by ``history_rings``). The online estimator gives each stream its own copy
of such a module (:class:`~laa_rl.online.cores.ModuleCore`), so a ring here is always of
one env: ``[C, 1, ...]``, and one that does not exist yet is saved as ``[0, 1, ...]`` (the
filters say ``[0, 0, ...]``, knowing no batch) so that every stream's entry has the same
trailing shape. The round trip is tested (``tests/test_online.py``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch


def _filter_of(module: torch.nn.Module) -> torch.nn.Module:
    if not hasattr(module, "history_state"):
        raise TypeError(f"{type(module).__name__} keeps no module-side history")
    return module


def ring_entries(module: torch.nn.Module) -> tuple[str, ...]:
    """The entries of :func:`history_state` whose leading dim (a ring's capacity) may
    differ between two modules of the same kind."""
    return tuple(getattr(module, "history_rings", ()))


def history_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The module-side history of one KF or UKF (one stream) as tensors (copies)."""
    state = _filter_of(module).history_state()
    for name in ring_entries(module):
        ring = state[name]
        if ring.shape[0] == 0:
            state[name] = ring.new_zeros(0, 1, *ring.shape[2:])
    return state


def load_history_state(module: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> None:
    """Write :func:`history_state`'s ``state`` (checked by the caller) into ``module``."""
    _filter_of(module).load_history_state(state)
