"""The Kalman filter's whole-sequence path at the edge of its power tables: a packet whose
stamp is its arrival slot (age 0, or a noisy age rounded to 0) makes the gap to the previous
event one longer than every lag; the sequence path must equal stepping slot by slot."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence

from laa_rl.estimators import KalmanFilterEstimator


@pytest.mark.parametrize("n_slots", [3, 5, 9, 17, 33, 65, 129])
def test_a_fresh_packet_after_a_long_outage_at_the_table_boundary(n_slots):
    # one env: y(0) at the reset, then nothing until the last slot, which delivers a packet
    # of age 0 (stamp = arrival = n_slots - 1): the gap is n_slots - 1, every lag <= n_slots - 2
    rng = np.random.default_rng(n_slots)
    meas = rng.normal(size=(n_slots, 1, 6))
    age = np.zeros((n_slots, 1, 2))
    age[:, 0, 0] = age[:, 0, 1] = np.arange(n_slots, dtype=float)
    age[-1, 0] = 0.0
    received = np.zeros((n_slots, 1), dtype=bool)
    received[-1] = True
    stepped = drive(KalmanFilterEstimator(control_model="noise"), meas, age, received)
    whole = drive_sequence(KalmanFilterEstimator(control_model="noise"), meas, age, received)
    torch.testing.assert_close(whole, stepped, rtol=1e-9, atol=1e-9)
    # the fresh packet is the estimate of its own slot (position and velocity measured)
    assert torch.allclose(whole[-1, 0], torch.as_tensor(meas[-1, 0, :4]), atol=0.05)
