"""The UKF over a whole sequence: the per-slot filter reordered (``stale="ignore"``).

With the packet events of :func:`~laa_rl.estimators.sequence.packet_events`:

1. :func:`posterior_chain` -- the filter run in stamp order: one unscented prediction a
   slot for every env (:class:`~laa_rl.estimators.filtering.cartpole_unscented.
   RowUnscentedPredict`), and an update where some env has an event with that stamp. This
   gives every event's posterior at its stamp.
2. :func:`propagate_to_slots` -- every event's posterior predicted over the slots it serves,
   ``[d_k, d_{k+1})``, all events at once in blocks sorted by length (the rows still going
   at step ``j`` are a prefix), with the large-batch prediction
   (:class:`~laa_rl.estimators.filtering.cartpole_unscented.ColumnUnscentedPredict`): the
   sequential depth is paid once per block instead of once per slot.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from laa_rl.estimators.base import where_rows
from laa_rl.estimators.filtering.cartpole_unscented import (
    N_SIGMA,
    N_STATE,
    check_factorizations,
    not_positive_definite,
)
from laa_rl.estimators.sequence import PacketEvents

if TYPE_CHECKING:
    from laa_rl.estimators.ukf import UKFEstimator

__all__ = ["posterior_chain", "propagate_to_slots"]


def posterior_chain(
    ukf: UKFEstimator,
    ev: PacketEvents,
    z: torch.Tensor,
    event_force: torch.Tensor,
    force: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The posteriors at the events' stamps, ``[M, 3]`` and ``[M, 3, 3]``.

    Args:
        ukf: the filter (its model, noise and control model).
        ev: the events of ``N`` envs over ``T`` slots.
        z: the state part of each event's measurement ``[M, 3]``.
        event_force: the control part of each event's measurement ``[M]`` (held after it).
        force: ``[N, T]``, the force applied from ``t - 1`` to ``t`` (``known``).
    """
    n_env, t_len = ev.latest.shape
    by_stamp = torch.argsort(ev.stamp, stable=True)
    groups = torch.split(by_stamp, torch.bincount(ev.stamp, minlength=t_len).tolist())
    first = groups[0]  # every env restarts at slot 0 (stamp 0)
    mean_chol = z.new_empty(n_env, N_STATE, N_STATE + 1)  # the mean, then a work space
    mean = mean_chol[:, :, 0]
    mean[ev.env[first]] = z[first]
    restart_cov = ukf.R.expand(n_env, N_STATE, N_STATE)
    cov = restart_cov.clone()
    held = torch.empty_like(force[:, 0])
    held[ev.env[first]] = event_force[first]
    post_mean, post_cov = (
        z.new_empty(z.shape[0], N_STATE),
        z.new_empty(z.shape[0], N_STATE, N_STATE),
    )
    post_mean[first], post_cov[first] = z[first], ukf.R
    infos: list[torch.Tensor] = []
    for stamp in range(1, t_len):
        applied = force[:, stamp] if ukf.control_model == "known" else held
        per_sigma = applied[:, None].expand(-1, N_SIGMA)
        ukf.row_predict(mean_chol, cov, per_sigma, mean, cov, infos)
        ids = groups[stamp]
        if ids.numel() == 0:
            continue
        rows = ev.env.index_select(0, ids)
        z_ids = z.index_select(0, ids)
        new_mean, new_cov = ukf.update(mean.index_select(0, rows), cov.index_select(0, rows), z_ids)
        restart = ev.is_init.index_select(0, ids)
        if bool(restart.any()):
            new_mean = where_rows(restart, z_ids, new_mean)
            new_cov = where_rows(restart, restart_cov[: ids.numel()], new_cov)
        mean[rows], cov[rows] = new_mean, new_cov
        held[rows] = event_force.index_select(0, ids)
        post_mean[ids], post_cov[ids] = new_mean, new_cov
    check_factorizations(infos)
    return post_mean, post_cov


def propagate_to_slots(
    ukf: UKFEstimator,
    ev: PacketEvents,
    post_mean: torch.Tensor,
    post_cov: torch.Tensor,
    event_force: torch.Tensor,
    force: torch.Tensor,
) -> torch.Tensor:
    """Every event's posterior predicted over the slots it serves, in blocks of
    ``ukf.block_rows`` events sorted by length; the estimates ``[N, T, 3]``."""
    n_env, t_len = ev.latest.shape
    out = post_mean.new_empty(n_env * t_len, N_STATE)
    steps = ev.next_slot - 1 - ev.stamp  # predictions of each event
    first_out = ev.slot - ev.stamp  # its first output step: the age at delivery
    base = ev.env * t_len + ev.stamp  # flat index of its stamp
    force_flat = force.reshape(-1)
    known = ukf.control_model == "known"
    for block in torch.split(torch.argsort(steps, descending=True), ukf.block_rows):
        block_steps, block_base, block_first = steps[block], base[block], first_out[block]
        depth = int(block_steps[0])
        # rows still going at step j (a prefix): those with steps >= j
        active = torch.bincount(block_steps, minlength=depth + 1).flip(0).cumsum(0).flip(0)
        active = active.tolist()
        mean = post_mean[block].T.contiguous()  # [3, B]
        cov = post_cov[block].permute(1, 2, 0).contiguous()  # [3, 3, B]
        now = block_first == 0
        out[block_base[now]] = mean[:, now].T
        held = event_force[block]
        for j in range(1, depth + 1):
            k = active[j]
            applied = force_flat[block_base[:k] + j] if known else held[:k]
            mean[:, :k], cov[:, :, :k] = ukf.column_predict(mean[:, :k], cov[:, :, :k], applied)
            serving = (block_first[:k] <= j).nonzero()[:, 0]
            out[block_base[serving] + j] = mean[:, serving].T
        if not bool(torch.isfinite(mean).all()):  # closed-form Cholesky of a non-PD cov
            raise not_positive_definite()
    return out.view(n_env, t_len, N_STATE)
