"""Estimator behaviour the mutation run (tools/mutation) found untested."""

from __future__ import annotations

import math

import pytest
import torch
from _driver import random_ukf_inputs
from filterpy.kalman import MerweScaledSigmaPoints as FilterpyPoints
from filterpy.kalman import unscented_transform as filterpy_transform

from laa_rl.estimators import KalmanFilterEstimator, UKFEstimator
from laa_rl.estimators.laa import AGE_GRID_SIZE, AGE_GRID_STEP, LAA, fit_hold_error


def test_fit_hold_error_puts_ages_past_the_grid_on_its_last_point():
    # |delta| = 1 at grid point 2, e^3 at 1e8 slots (past the last point, 31 at ~5.4e6):
    # point 31 gets e^3, and the points between are log-linear: exp(3 (k - 2) / 29)
    n = 400
    ages = torch.tensor([math.expm1(2 * AGE_GRID_STEP)] * n + [1e8] * n)
    sign = torch.tensor([1.0, -1.0]).repeat(n)  # |delta| constant: the RMS is exact
    delta = (torch.cat([torch.ones(n), torch.full((n,), math.exp(3.0))]) * sign).unsqueeze(-1)
    fitted = fit_hold_error(delta, ages)[:, 0]
    last = AGE_GRID_SIZE - 1
    torch.testing.assert_close(fitted[last], torch.tensor(math.exp(3.0)))
    for k in (10, 20, last - 1):
        torch.testing.assert_close(fitted[k], torch.tensor(math.exp(3.0 * (k - 2) / (last - 2))))


def test_a_checkpoint_from_before_the_hold_error_loads_a_flat_curve():
    # a state dict without "hold_error" (older checkpoints): the curve is delta_scale at
    # every age
    old = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0, 2.0, 3.0, 4.0])
    state = {k: v for k, v in old.state_dict().items() if k != "hold_error"}
    new = LAA(6, 4, feature_scale=[1.0] * 6, delta_scale=[1.0] * 4)
    new.load_state_dict(state)
    expected = torch.tensor([1.0, 2.0, 3.0, 4.0]).expand(AGE_GRID_SIZE, 4)
    assert torch.equal(new.hold_error, expected)


def test_kalman_noise_model_accepts_a_zero_control_variance_and_refuses_a_negative_one():
    # control_var = 0: the control adds no covariance, Q is the process noise alone
    zero = KalmanFilterEstimator("noise", control_var=0.0)
    torch.testing.assert_close(zero.Q, KalmanFilterEstimator("known").Q, rtol=0, atol=0)
    one = KalmanFilterEstimator("noise", control_var=1.0)
    torch.testing.assert_close(one.Q, zero.Q + one.B @ one.B.mT, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="control_var"):
        KalmanFilterEstimator("noise", control_var=-1.0)


def test_ukf_prediction_with_a_zero_centre_weight_matches_filterpy():
    # alpha = 1, beta = 0, kappa = 0: lambda = 0 and Wc[0] = 0 (the centre point leaves the
    # covariance); the fast prediction against filterpy's unscented transform, row by row
    est = UKFEstimator("held", alpha=1.0, beta=0.0, kappa=0.0)
    points = FilterpyPoints(3, alpha=1.0, beta=0.0, kappa=0.0)
    assert points.Wc[0] == 0.0
    k = 8
    mean, cov, force = random_ukf_inputs(k)
    got_m, got_p = est.predict(mean, cov, force)
    for i in range(k):
        sigmas = torch.as_tensor(points.sigma_points(mean[i].numpy(), cov[i].numpy()))
        moved = est.fx(sigmas[None], force[i].view(1, 1))[0].numpy()
        want_m, want_p = filterpy_transform(moved, points.Wm, points.Wc, est.Q.numpy())
        torch.testing.assert_close(got_m[i], torch.as_tensor(want_m), rtol=0, atol=1e-12)
        torch.testing.assert_close(got_p[i], torch.as_tensor(want_p), rtol=0, atol=1e-12)
