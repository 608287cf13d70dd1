"""The Kalman filter over a whole recorded sequence: the per-slot filter reordered.

What ``KalmanFilterEstimator.filter_sequence`` runs
(:meth:`~laa_rl.estimators.base.EstimatorBase.filter_sequence`, the evaluation's path;
``stale="ignore"``). The same arithmetic as the per-slot
module (:mod:`laa_rl.estimators.kalman`), in the order of the packet events
(:mod:`laa_rl.estimators.packet_events`): :func:`posterior_chain` computes the chain of
posteriors once per event rank, batched over envs (each event's anchor predicted to its
stamp and updated), then :func:`sequence_estimates` gives every slot's estimate, its anchor
predicted to it, in one batched gather-and-multiply over ``[N, T]``.
"""

from __future__ import annotations

import torch

from laa_rl.estimators.base import StepInputs, where_rows
from laa_rl.estimators.filtering.control_response import ControlResponse
from laa_rl.estimators.filtering.linear_model import LinearModel
from laa_rl.estimators.packet_events import PacketEvents, packet_events

__all__ = ["kalman_sequence", "posterior_chain", "sequence_estimates"]


def kalman_sequence(model: LinearModel, inputs: StepInputs) -> torch.Tensor:
    """Estimates [N, T, n] of the sequence ``inputs`` (``[N, T, ...]``, ages checked)."""
    n = model.n
    ev = packet_events(inputs.received, inputs.is_init, inputs.age[..., 0])
    at_event = inputs.measurement[ev.env, ev.slot]
    z, event_control = at_event[:, :n], at_event[:, n:]
    response = None
    if model.control_model == "known":
        response = ControlResponse(model.F, model.B).of_sequence(
            inputs.measurement[..., n:], inputs.is_init
        )
    # the chain looks the tables up at each gap to the previous event of the env, the
    # estimates at each lag to the slots served; a packet whose stamp is its arrival slot
    # makes a gap one longer than every lag
    same_env = ev.env == ev.env.roll(1)
    gaps = torch.where(same_env, ev.stamp - ev.stamp.roll(1), 0)
    model.tables.ensure(max(int((ev.next_slot - 1 - ev.stamp).max()), int(gaps.max())))
    base, _ = posterior_chain(model, ev, z, event_control, response)
    return sequence_estimates(model, ev, base, event_control, response)


def posterior_chain(
    model: LinearModel,
    ev: PacketEvents,
    z: torch.Tensor,
    event_control: torch.Tensor,
    response: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The anchors of the events, one event rank at a time: ``base`` [M, n] and ``cov``
    [M, n, n] (each event's predecessor is the previous id). ``z`` [M, n] and
    ``event_control`` [M, c] are the events' packets, ``response`` [N, T, n] the known
    controls' response (``None`` for the other control models)."""
    n = model.n
    base, cov = torch.empty_like(z), z.new_empty(z.shape[0], n, n)
    at_stamp = None if response is None else response[ev.env, ev.stamp]
    for rank, ids in enumerate(ev.by_rank()):
        if rank == 0:  # every env's first slot: a restart (c = 0)
            base[ids], cov[ids] = z[ids], model.R
            continue
        prev = ids - 1
        gap = ev.stamp.index_select(0, ids) - ev.stamp.index_select(0, prev)
        z_ids = z.index_select(0, ids)
        c_ids = None if at_stamp is None else at_stamp.index_select(0, ids)[:, :, None]
        post_base, post_cov = model.posterior(
            base.index_select(0, prev)[:, :, None],
            cov.index_select(0, prev),
            event_control.index_select(0, prev)[:, :, None],
            gap,
            model.measured_base(z_ids[:, :, None], c_ids),
        )
        restart = ev.is_init.index_select(0, ids)  # a mid-sequence is_init
        base[ids] = where_rows(restart, z_ids, post_base[:, :, 0])
        cov[ids] = where_rows(restart, model.R.expand(ids.numel(), -1, -1), post_cov)
    return base, cov


def sequence_estimates(
    model: LinearModel,
    ev: PacketEvents,
    base: torch.Tensor,
    event_control: torch.Tensor,
    response: torch.Tensor | None,
    chunk: int = 2048,
) -> torch.Tensor:
    """Every slot's estimate, its anchor (the newest event) predicted to it: [N, T, n]
    (``chunk`` slots at a time, to bound the gathered matrices)."""
    n_env, t_len = ev.latest.shape
    out = base.new_empty(n_env, t_len, model.n)
    slots = torch.arange(t_len)
    for lo in range(0, t_len, chunk):
        hi = min(lo + chunk, t_len)
        ids = ev.latest[:, lo:hi].reshape(-1)  # [N * Tc] the anchor of each slot
        lag = slots[lo:hi].expand(n_env, -1).reshape(-1) - ev.stamp.index_select(0, ids)
        base_now, _ = model.predict(
            base.index_select(0, ids)[:, :, None],
            None,
            event_control.index_select(0, ids)[:, :, None],
            lag,
        )
        now = None if response is None else response[:, lo:hi]
        out[:, lo:hi] = model.estimate_of(base_now.view(n_env, hi - lo, model.n), now)
    return out
