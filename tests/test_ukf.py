"""UKFEstimator against filterpy's UnscentedKalmanFilter, and invariants.

The cartpole is simulated here in numpy (gymnasium's explicit-Euler equations, the paper's
parameters, cart speed clamped to +-10 m/s) and the network with a small FCFS Geo/Geo/1
simulation following ``laa_rl/keys.py``; the filterpy oracle uses the same numpy model, so
the test also checks the estimator's wiring to ``cartpole_step`` (state order, units).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence, simulate_network
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from laa_rl.estimators.ukf import UKFEstimator, merwe_weights

DT, FORCE = 0.01, 10.0


def np_cartpole(s: np.ndarray, force: float) -> np.ndarray:
    """One explicit-Euler step on (theta, theta_dot, x_dot) [..., 3] (gymnasium's equations)."""
    th, thd, xd = s[..., 0], s[..., 1], s[..., 2]
    m, mp, l, g = 6.0, 1.0, 1.0, 9.8
    temp = (force + mp * l * thd**2 * np.sin(th)) / m
    thacc = (g * np.sin(th) - np.cos(th) * temp) / (l * (4 / 3 - mp * np.cos(th) ** 2 / m))
    xacc = temp - mp * l * thacc * np.cos(th) / m
    return np.stack([th + DT * thd, thd + DT * thacc, np.clip(xd + DT * xacc, -10, 10)], -1)


def simulate(rng, n_env, n_slots, p, q, known_control):
    """Trajectory x [T+1, N, 3], forces [T, N], and estimator inputs per slot."""
    x = np.zeros((n_slots + 1, n_env, 3))
    x[0] = rng.uniform(-0.05, 0.05, (n_env, 3))
    f = np.where(rng.random((n_slots, n_env)) < 0.5, -FORCE, FORCE)
    for t in range(n_slots):
        x[t + 1] = np_cartpole(x[t], f[t])
    received, stamp = simulate_network(rng, n_env, n_slots, p, q)
    t = np.arange(n_slots + 1)[:, None]
    env = np.arange(n_env)[None]
    f_prev = np.concatenate([np.zeros((1, n_env)), f])  # f_prev[k] = F(k-1), 0 at k = 0
    age_s = (t - stamp).astype(float)
    if known_control:
        ctrl, age = f_prev[np.broadcast_to(t, stamp.shape), env], np.stack([age_s, 0 * age_s], -1)
    else:
        ctrl, age = f_prev[stamp, env], np.stack([age_s, age_s], -1)
    meas = np.concatenate([x[stamp, env], ctrl[..., None]], -1)
    return x, f, meas, age, received


def run(est, meas, age, received, is_init=None):
    return drive(est, meas, age, received, is_init, cov=True)


def filterpy_reference(meas, age, received, f_true, est: UKFEstimator):
    """Infinite-buffer UKF for one env with filterpy (history, reset to prior at s, update,
    predict forward)."""
    points = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(
        3, 3, DT, hx=lambda s: s, fx=lambda s, dt, u: np_cartpole(s, u), points=points
    )
    ukf.Q, ukf.R = est.Q.numpy(), est.R.numpy()
    known = est.control_model == "known"
    x, p = meas[0, :3].copy(), ukf.R.copy()
    hist, held, anchor, out = {0: (x, p)}, meas[0, 3], 0, [x]
    for t in range(1, len(received)):
        ukf.x, ukf.P = x.copy(), p.copy()
        ukf.predict(u=f_true[t - 1] if known else held)
        hist[t] = (ukf.x.copy(), ukf.P.copy())
        s = t - int(round(age[t, 0]))
        if received[t] and s > anchor:
            ukf.x, ukf.P = (v.copy() for v in hist[s])
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
            ukf.update(meas[t, :3])
            held, anchor = meas[t, 3], s
            hist[s] = (ukf.x.copy(), ukf.P.copy())
            for k in range(s + 1, t + 1):
                ukf.predict(u=f_true[k - 1] if known else held)
                hist[k] = (ukf.x.copy(), ukf.P.copy())
        x, p = ukf.x.copy(), ukf.P.copy()
        out.append(x)
    return np.stack(out)


def test_weights_match_filterpy():
    for alpha, beta, kappa in [(1.0, 2.0, 0.0), (0.3, 2.0, 1.0)]:
        pts = MerweScaledSigmaPoints(3, alpha=alpha, beta=beta, kappa=kappa)
        wm, wc, _ = merwe_weights(3, alpha, beta, kappa)
        assert np.allclose(wm.numpy(), pts.Wm) and np.allclose(wc.numpy(), pts.Wc)


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("control_model", ["known", "held"])
def test_matches_filterpy(control_model, path):
    rng = np.random.default_rng(11)
    x, f, meas, age, received = simulate(rng, 1, 500, 0.15, 0.3, control_model == "known")
    assert received.sum() > 40 and age[:, 0, 0].max() > 10
    est = UKFEstimator(control_model, process_var=1e-6)
    if path == "stepped":
        got, _ = run(est, meas, age, received)
    else:
        got = drive_sequence(est, meas, age, received)
    ref = filterpy_reference(meas[:, 0], age[:, 0], received[:, 0], f[:, 0], est)
    assert np.abs(got[:, 0].numpy() - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


def test_known_controls_track_the_state():
    """Exact measurements + known forces + the true model: the error is ~the tiny Q."""
    rng = np.random.default_rng(12)
    x, f, meas, age, received = simulate(rng, 6, 800, 0.1, 0.3, known_control=True)
    got, cov = run(UKFEstimator("known"), meas, age, received)
    assert np.abs(got.numpy() - x).max() < 1e-5
    assert torch.isfinite(cov).all() and (torch.linalg.eigvalsh(cov) > 0).all()


def test_long_outage_stays_finite_and_psd():
    rng = np.random.default_rng(13)
    x, f, meas, age, received = simulate(rng, 3, 3000, 0.002, 0.3, known_control=False)
    assert age[:, :, 0].max() > 400
    got, cov = run(UKFEstimator("held"), meas, age, received)
    assert torch.isfinite(got).all() and torch.isfinite(cov).all()
    assert torch.allclose(cov, cov.mT, rtol=1e-12, atol=0)
    assert (torch.linalg.eigvalsh(cov[::50]) > 0).all()


def test_partial_reset_matches_fresh_filter():
    n_slots, t_reset = 300, 140
    a = simulate(np.random.default_rng(14), 2, n_slots, 0.1, 0.3, known_control=True)
    b = simulate(np.random.default_rng(15), 1, n_slots - t_reset, 0.1, 0.3, known_control=True)
    meas, age, received = a[2].copy(), a[3].copy(), a[4].copy()
    sl = slice(t_reset, None)
    meas[sl, :1], age[sl, :1], received[sl, :1] = b[2], b[3], b[4]
    init = np.zeros_like(received)
    init[0] = True
    init[t_reset, 0] = True
    base, _ = run(UKFEstimator("known"), *a[2:])
    mixed, _ = run(UKFEstimator("known"), meas, age, received, is_init=init)
    fresh, _ = run(UKFEstimator("known"), *b[2:])
    assert torch.equal(mixed[:, 1], base[:, 1])
    assert torch.allclose(mixed[sl, 0], fresh[:, 0], rtol=0, atol=1e-12)


def test_bad_inputs():
    with pytest.raises(ValueError, match="control_model"):
        UKFEstimator("noise")
    with pytest.raises(ValueError, match="integrator"):
        UKFEstimator(integrator="rk4")
    with pytest.raises(ValueError, match="meas_var"):
        UKFEstimator(meas_var=-1.0)
