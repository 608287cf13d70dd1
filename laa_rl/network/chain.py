"""Exact mean age of the finite-buffer disciplines with erasures, by a Markov chain.

The network of :class:`~laa_rl.network.buffer.BufferedQueue` (``K`` places, a drop policy,
Bernoulli ``p`` arrivals, Bernoulli ``q`` service, i.i.d. or Gilbert-Elliott erasures) is,
at the end of a slot, in a configuration ``c = (n, g)``: ``n`` packets held and (with
Gilbert-Elliott) the channel state ``g``. The ages ``x = (Delta, a_1, ..., a_K)`` (the
receiver's age and the held packets' ages, head first; 0 for an empty place) move in each
slot by one of finitely many branches (arrival or not, channel move, service and erasure),
each an affine map ``x -> A x + b`` taken with a probability that depends on ``c`` only.
With ``pi`` the stationary law of ``c`` and ``v_c = E[x 1{C = c}]`` the stationary first
moments,

    ``v_{c'} = sum over branches c -> c' of  P(branch) (A v_c + b pi_c)``,

a linear system with ``(K + 1)`` unknowns per configuration; the mean age is
``sum_c v_c[0]``. No truncation: the answer is exact up to floating point. Timing as in
:mod:`laa_rl.keys` (ages +1, arrival with age 0, then service; a delivered packet sets
``Delta`` to its age unless erased). Pure torch, float64.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from laa_rl.network.buffer import DROP_POLICIES
from laa_rl.network.params import check_unit_interval

__all__ = ["chain_average_age"]

Affine = tuple[torch.Tensor, torch.Tensor]


def _select(rows: list[int | None], size: int) -> torch.Tensor:
    """The matrix whose row ``i`` copies entry ``rows[i]`` (``None``: 0)."""
    matrix = torch.zeros(size, size, dtype=torch.float64)
    for i, j in enumerate(rows):
        if j is not None:
            matrix[i, j] = 1.0
    return matrix


def _then(first: Affine, matrix: torch.Tensor) -> Affine:
    """The affine map ``first`` followed by the linear ``matrix``."""
    return matrix @ first[0], matrix @ first[1]


def _branches(n: int, size: int, p: float, q: float, drop: str):
    """``(probability, n after, affine map)`` of every arrival/service outcome from ``n``
    held packets, before the erasure (``served`` says whether the head left)."""
    buffer = size - 1
    # ages + 1 for the receiver and the held packets
    increment: Affine = (
        _select([0] + [j if j <= n else None for j in range(1, size)], size),
        torch.tensor([1.0] + [1.0 if j <= n else 0.0 for j in range(1, size)], dtype=torch.float64),
    )
    outcomes = []
    for arrived, p_arrive in ((True, p), (False, 1 - p)):
        held = n
        after = increment
        if arrived:
            if n < buffer:  # joins behind, age 0 (its place is already 0)
                held = n + 1
            elif drop == "oldest":  # head out, everything moves up, the new one last
                after = _then(after, _select([0] + list(range(2, size)) + [None], size))
            elif drop == "newest":  # the last place gets the new packet
                after = _then(after, _select(list(range(size - 1)) + [None], size))
        for served, p_serve in ((True, q), (False, 1 - q)):
            if served and held == 0:
                continue
            probability = p_arrive * (p_serve if held > 0 else 1.0)
            if served:
                delivered = _then(after, _select([1] + list(range(2, size)) + [None], size))
                kept = _then(after, _select([0] + list(range(2, size)) + [None], size))
                outcomes.append((probability, held - 1, delivered, kept))
            else:
                outcomes.append((probability, held, after, None))
    return outcomes


def chain_average_age(
    p: float,
    q: float,
    *,
    buffer: int,
    drop: str = "arrival",
    loss: float = 0.0,
    gilbert_elliott: Mapping[str, float] | None = None,
) -> float:
    """Long-run mean age (slots) of the finite-buffer discipline, by the exact chain.

    Args:
        p, q: arrival and service probabilities per slot, in ``(0, 1]``.
        buffer: ``K >= 1`` places (``laa_rl.network.buffer``); ``drop``: its policy.
        loss: i.i.d. erasure probability of a delivered packet in ``[0, 1)``.
        gilbert_elliott: ``{"good_to_bad", "bad_to_good", "loss_good", "loss_bad"}`` (the
            channel moves once a slot, before the erasure); replaces ``loss``.
    """
    for name, value in (("p", p), ("q", q)):
        if check_unit_interval(name, value) == 0:
            raise ValueError(f"{name} must be in (0, 1], got {value!r}")
    if drop not in DROP_POLICIES:
        raise ValueError(f"drop={drop!r} is not one of {DROP_POLICIES}")
    if gilbert_elliott is None:
        channel = [[1.0]]  # one state
        state_loss = [check_unit_interval("loss", loss)]
    else:
        go_bad = check_unit_interval("good_to_bad", gilbert_elliott["good_to_bad"])
        go_good = check_unit_interval("bad_to_good", gilbert_elliott["bad_to_good"])
        channel = [[1 - go_bad, go_bad], [go_good, 1 - go_good]]
        state_loss = [
            check_unit_interval("loss_good", gilbert_elliott["loss_good"]),
            check_unit_interval("loss_bad", gilbert_elliott["loss_bad"]),
        ]
    size, states = buffer + 1, len(channel)
    configs = [(n, g) for n in range(buffer + 1) for g in range(states)]
    index = {c: i for i, c in enumerate(configs)}
    moves = []  # (from, to, probability, A, b)
    for n, g in configs:
        for probability, held, first, kept in _branches(n, size, p, q, drop):
            for g_next in range(states):
                weight = probability * channel[g][g_next]
                if kept is None:
                    moves.append((index[n, g], index[held, g_next], weight, *first))
                    continue
                erased = state_loss[g_next]
                moves.append((index[n, g], index[held, g_next], weight * (1 - erased), *first))
                moves.append((index[n, g], index[held, g_next], weight * erased, *kept))
    count = len(configs)
    transition = torch.zeros(count, count, dtype=torch.float64)
    for source, target, weight, _, _ in moves:
        transition[source, target] += weight
    system = (transition - torch.eye(count, dtype=torch.float64)).T
    system[-1] = 1.0
    rhs = torch.zeros(count, dtype=torch.float64)
    rhs[-1] = 1.0
    pi = torch.linalg.solve(system, rhs)
    unknowns = count * size
    lhs = torch.eye(unknowns, dtype=torch.float64)
    constant = torch.zeros(unknowns, dtype=torch.float64)
    for source, target, weight, matrix, offset in moves:
        rows, cols = (
            slice(target * size, (target + 1) * size),
            slice(source * size, (source + 1) * size),
        )
        lhs[rows, cols] -= weight * matrix
        constant[rows] += weight * offset * pi[source]
    moments = torch.linalg.solve(lhs, constant).view(count, size)
    return float(moments[:, 0].sum())
