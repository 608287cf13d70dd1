"""Drives an estimator slot by slot over recorded inputs, as ``env.rollout`` would."""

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
