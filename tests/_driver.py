"""Test helpers shared by the filter tests: an independent FCFS Geo/Geo/1 simulation and a
slot-by-slot estimator driver (as ``env.rollout`` would call it)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict


def drive(est, meas, age, received, is_init=None, cov: bool = False):
    """Run ``est`` over ``[T, N, ...]`` arrays; returns estimates ``[T, N, d]``.

    With ``cov=True`` also returns the stacked covariance ``est.key("cov")``, read from the
    root (an output) or, failing that, from ``"next"`` (recurrent state).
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
                "age": torch.as_tensor(age[t]),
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
        if cov:
            root = td.get(est.key("cov"), None)
            covs.append(state[est.key("cov")] if root is None else root)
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
