"""Test helpers shared by the filter tests: an independent FCFS Geo/Geo/1 simulation and a
slot-by-slot estimator driver (as ``env.rollout`` would call it)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict


def drive(est, meas, age, received, is_init=None, cov: bool = False):
    """Run ``est`` over ``[T, N, ...]`` arrays; returns estimates ``[T, N, d]``.

    With ``cov=True`` also returns the stacked covariance at each slot ``est.key("cov")``,
    read from ``"next"`` (recurrent state: the root holds the previous slot's) or, failing
    that, from the root (an output).
    """
    n_t, n_env = received.shape
    if is_init is None:
        is_init = np.zeros_like(received)
        is_init[0] = True
    state, outs, covs = None, [], []
    for t in range(n_t):
        td = TensorDict(
            {
                "received_measurement": torch.as_tensor(meas[t]),
                est.age_key: torch.as_tensor(age[t]),
                "received": torch.as_tensor(received[t])[:, None],
                "is_init": torch.as_tensor(is_init[t])[:, None],
            },
            [n_env],
        )
        if state is not None:
            td.update(state)
        td = est(td)
        state = td["next"]
        outs.append(td[est.out_key])
        if cov:  # the state at t (in "next"; the root holds t - 1's), else the output
            now = state.get(est.key("cov"), None)
            covs.append(td[est.key("cov")] if now is None else now)
    if cov:
        return torch.stack(outs), torch.stack(covs)
    return torch.stack(outs)


def drive_sequence(est, meas, age, received, is_init=None):
    """``est.filter_sequence`` over the same ``[T, N, ...]`` arrays as :func:`drive`;
    returns estimates ``[T, N, d]``."""
    n_t, n_env = received.shape
    if is_init is None:
        is_init = np.zeros_like(received)
        is_init[0] = True
    td = TensorDict(
        {
            "received_measurement": torch.as_tensor(meas).transpose(0, 1),
            est.age_key: torch.as_tensor(age).transpose(0, 1),
            "received": torch.as_tensor(received).T[..., None],
            "is_init": torch.as_tensor(is_init).T[..., None],
        },
        [n_env, n_t],
    )
    return est.filter_sequence(td)[est.out_key].transpose(0, 1)


def simulate_network(rng: np.random.Generator, n_env: int, n_slots: int, p: float, q: float):
    """FCFS Geo/Geo/1 (arrival, then service, per slot), infinite buffer, written in numpy
    independently of ``laa_rl.network``: returns received ``[T+1, N]`` bool, stamp ``[T+1, N]``."""
    arrivals = np.zeros((n_env, n_slots + 1), dtype=np.int64)
    head = np.zeros(n_env, dtype=np.int64)
    tail = np.zeros(n_env, dtype=np.int64)
    rows = np.arange(n_env)
    received = np.zeros((n_slots + 1, n_env), dtype=bool)
    stamp = np.zeros((n_slots + 1, n_env), dtype=np.int64)
    for t in range(1, n_slots + 1):
        arrive = rng.random(n_env) < p
        arrivals[rows[arrive], tail[arrive]] = t
        tail += arrive
        serve = (tail > head) & (rng.random(n_env) < q)
        stamp[t] = stamp[t - 1]
        stamp[t, serve] = arrivals[rows[serve], head[serve]]
        head += serve
        received[t] = serve
    return received, stamp


def noisy_ages(rng: np.random.Generator, age, received, sd: float, groups=(0,)):
    """The per-packet noisy age (the age layer's default model, written here independently):
    each delivered packet draws an error ``N(0, sd^2)`` slots, kept until the next delivery
    (so the noisy age grows by one a slot with the true age), clamped at ``>= 0``; 0 before
    the first delivery. ``age`` ``[T, N, 2]``, ``received`` ``[T, N]``; only ``groups`` are
    perturbed (the control group of a known-control run stays 0)."""
    error = np.zeros(received.shape)
    current = np.zeros(received.shape[1])
    for t in range(received.shape[0]):
        draw = rng.normal(0.0, sd, received.shape[1])
        current = np.where(received[t], draw, current)
        error[t] = current
    out = age.copy()
    for g in groups:
        out[..., g] = np.maximum(age[..., g] + error, 0.0)
    return out


def chain_episodes(parts: list[dict]) -> dict:
    """Back-to-back episodes of one batch of envs: each part's arrays ``[T_i, ...]``
    concatenated in time, with ``is_init`` at every part's first slot."""
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    is_init = np.zeros(out["received"].shape, dtype=bool)
    start = 0
    for p in parts:
        is_init[start] = True
        start += len(p["received"])
    out["is_init"] = is_init
    return out


def infinite_buffer_reference(
    filt,
    meas,
    age,
    received,
    is_init,
    *,
    dim: int,
    meas_var: float,
    control,
    stale: str = "ignore",
    before_update=None,
):
    """The infinite-buffer filter of the paper for one env, around a filterpy filter ``filt``
    (``KalmanFilter`` or ``UnscentedKalmanFilter``), written plainly from its description:
    keep the filter's ``(x, P)`` at every slot since the newest stamp used (the anchor); at a
    delivery with stamp ``s = t - round(age)`` newer than the anchor, reset to the stored prior
    at ``s``, update, and predict forward to ``t``, storing each slot. A packet with
    ``s <= anchor`` is dropped (``stale="ignore"``) or moved to ``anchor + 1``
    (``"clamp"``). ``is_init`` restarts from ``y~(t)`` with ``P = meas_var I``.

    Args:
        meas, age, received, is_init: ``[T, m]``, ``[T, 2]``, ``[T]``, ``[T]``.
        dim: the state part's size (``meas[:, :dim]``).
        control: ``control(k, held)`` -> the ``u`` of filterpy's ``predict`` for the step
            ``k - 1 -> k`` (``held``: the control part of the newest packet used).
        before_update: called with ``filt`` before each ``update`` (the UKF draws its sigma
            points from the prior there).

    Returns:
        ``(estimates [T, dim], covariances [T, dim, dim], stale packets seen)``.
    """
    xs, ps, n_stale = [], [], 0
    for t in range(len(received)):
        if is_init[t]:
            x, p = meas[t, :dim].copy(), meas_var * np.eye(dim)
            hist, held, anchor = {t: (x, p)}, meas[t, dim:].copy(), t
            xs.append(x)
            ps.append(p)
            continue
        filt.x, filt.P = x.copy(), p.copy()
        filt.predict(u=control(t, held))
        hist[t] = (filt.x.copy(), filt.P.copy())
        s = t - max(0, int(round(age[t, 0])))
        if received[t] and s <= anchor:
            n_stale += 1
            s = anchor + 1 if stale == "clamp" else None
        if received[t] and s is not None:
            filt.x, filt.P = (v.copy() for v in hist[s])
            if before_update is not None:
                before_update(filt)
            filt.update(meas[t, :dim])
            held, anchor = meas[t, dim:].copy(), s
            hist[s] = (filt.x.copy(), filt.P.copy())
            for k in range(s + 1, t + 1):
                filt.predict(u=control(k, held))
                hist[k] = (filt.x.copy(), filt.P.copy())
        x, p = filt.x.copy(), filt.P.copy()
        xs.append(x)
        ps.append(p)
    return np.stack(xs), np.stack(ps), n_stale


def random_ukf_inputs(k: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``k`` random cartpole beliefs for a UKF prediction, float64: means ``[k, 3]``,
    covariances ``[k, 3, 3]`` (``A A^T + 1e-3 I``, A ~ 0.1 N(0, 1)) and forces ``[k]``
    (~ 10 N(0, 1) N)."""
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(k, 3, generator=gen, dtype=torch.float64)
    a = torch.randn(k, 3, 3, generator=gen, dtype=torch.float64) * 0.1
    cov = a @ a.mT + 1e-3 * torch.eye(3, dtype=torch.float64)
    force = torch.randn(k, generator=gen, dtype=torch.float64) * 10
    return mean, cov, force
