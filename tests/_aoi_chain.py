"""The mean age of the FCFS Geo/Geo/1 queue by exact (truncated) Markov-chain sums, written
independently of ``laa_rl.network.average_age`` and its renewal argument.

Timing as in ``laa_rl.keys``: in each slot a packet arrives w.p. ``p`` (stamped with the
slot), then the head of the queue, if any, is delivered w.p. ``q``.

The age at the end of slot ``t`` exceeds ``k`` iff no packet stamped in ``t-k .. t`` has been
delivered by then. FCFS serves the ``L`` packets queued at the end of slot ``t-k-1`` first,
so that event only depends on ``L`` and on the ``k + 1`` slots of the window: a chain on
(old packets left, a new packet waiting?) started from ``(L, no)``, absorbed when a new
packet is delivered. Hence

    P(age > k) = sum_L pi(L) P_L(no new packet delivered in k + 1 slots),
    mean age   = sum_{k >= 0} P(age > k),

with ``pi`` the stationary queue length at the end of a slot (a birth-death chain solved
numerically). The truncations (queue length, window length) cost < 1e-10 relative.
"""

from __future__ import annotations

import numpy as np


def queue_length_distribution(p: float, q: float, max_len: int) -> np.ndarray:
    """Stationary law of the queue length at the end of a slot, on ``0 .. max_len``."""
    size = max_len + 1
    step = np.zeros((size, size))
    for length in range(size):
        for arrived, p_a in ((1, p), (0, 1 - p)):
            after = min(length + arrived, max_len)
            if after > 0:
                step[length, after - 1] += p_a * q
                step[length, after] += p_a * (1 - q)
            else:
                step[length, 0] += p_a
    # pi (P - I) = 0 with sum(pi) = 1: replace one equation by the normalisation
    system = (step - np.eye(size)).T
    system[-1] = 1.0
    rhs = np.zeros(size)
    rhs[-1] = 1.0
    return np.linalg.solve(system, rhs)


def exact_mean_age(p: float, q: float, tol: float = 1e-15) -> float:
    """Long-run mean age (slots) of the FCFS Geo/Geo/1 queue, by the sums above."""
    # queue-length tail: pi(L) ~ r^L with r = p (1 - q) / (q (1 - p)); keep r^max_len < 1e-17
    ratio = p * (1 - q) / (q * (1 - p))
    max_len = 10 + (int(np.log(1e-17) / np.log(ratio)) if 0 < ratio < 1 else 0)
    old = queue_length_distribution(p, q, max_len)  # mass at (m old left, none new)
    new = np.zeros_like(old)  # mass at (m old left, a new packet waiting)
    mean, survival = 0.0, 1.0
    while survival > tol:
        # arrival: a packet of the window joins behind the old ones
        old, new = (1 - p) * old, new + p * old
        # service: the head leaves w.p. q; an old one if any is left (m -> m - 1), else
        # the first new one, which ends the event (its mass leaves the chain)
        old = np.append(old[:1] + q * old[1:2], (1 - q) * old[1:] + q * np.append(old[2:], 0.0))
        new = (1 - q) * new + q * np.append(new[1:], 0.0)
        survival = old.sum() + new.sum()
        mean += survival
    return mean
