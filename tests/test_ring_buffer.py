"""laa_rl.ring_buffer against a plain dict of counter -> entry (the independent truth)."""

from __future__ import annotations

import pytest
import torch

from laa_rl.ring_buffer import LagBound, grow_ring, grown_capacity


def test_grown_capacity_doubles():
    assert [grown_capacity(16, need) for need in (1, 16, 17, 33, 100)] == [16, 16, 32, 64, 128]
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        grown_capacity(0, 5)


def test_grow_ring_keeps_every_counter_shared_clock():
    cap, calls = 8, 21  # the ring holds calls 13 .. 20 (the last 8)
    held = {k: torch.full((3, 2), float(k)) for k in range(calls - cap, calls)}
    ring = torch.zeros(cap, 3, 2)
    for k, entry in held.items():
        ring[k % cap] = entry
    grown = grow_ring(ring, 32, first=calls - cap)
    assert grown.shape == (32, 3, 2)
    for k, entry in held.items():
        torch.testing.assert_close(grown[k % 32], entry)
    assert int((grown != 0).any(-1).any(-1).sum()) == cap  # nothing else written


def test_grow_ring_keeps_every_counter_per_env():
    """A FCFS queue's layout: per-env sequence numbers, env along dim 1."""
    cap, first = 4, torch.tensor([0, 5, 9])  # env e holds counters first[e] .. first[e] + 3
    ring = torch.zeros(cap, 3)
    for env, start in enumerate(first.tolist()):
        for k in range(start, start + cap):
            ring[k % cap, env] = 100 * env + k
    grown = grow_ring(ring, 16, first=first)
    for env, start in enumerate(first.tolist()):
        for k in range(start, start + cap):
            assert float(grown[k % 16, env]) == 100 * env + k
    with pytest.raises(ValueError, match="capacity=2 must be >= the current capacity 4"):
        grow_ring(ring, 2, first=0)


def test_lag_bound_syncs_only_at_the_limit():
    lag = torch.tensor([3, 7])
    bound = LagBound()
    for _ in range(5):
        bound.advance()
    assert bound.below(8, lag) and bound.value == 5  # 5 < 8: no refresh
    assert bound.below(5, lag) is False and bound.value == 7  # refreshed: max(lag) = 7
    assert bound.below(9, lag)
