"""KalmanFilterEstimator against filterpy, closed forms and invariants.

The data come from the linear model (eq. 7) and a small FCFS Geo/Geo/1 simulation written
here to the timing contract of ``laa_rl/keys.py`` (arrival, then service, in each slot), so
the filter math is tested without the network/age transforms; an integration test runs
the real stack through ``make_env`` when it exists.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence, simulate_network
from filterpy.kalman import KalmanFilter
from tensordict import TensorDict

from laa_rl.estimators.kalman import KalmanFilterEstimator

DT = 0.1


def vehicle_matrices(noise_var: float = 0.2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 7 written out independently of laa_rl.systems."""
    f = torch.eye(4, dtype=torch.float64)
    f[0, 2] = f[1, 3] = DT
    b = torch.tensor([[DT**2 / 2, 0], [0, DT**2 / 2], [DT, 0], [0, DT]], dtype=torch.float64)
    return f, b, noise_var * torch.eye(4, dtype=torch.float64)


def simulate_vehicle(rng, n_env, n_slots, noise_var=0.2, matrices=None):
    """x [T+1, N, 4], u [T, N, 2] (u(t) moves x(t) to x(t+1)), from eq. 7."""
    f, b, _ = matrices or vehicle_matrices(noise_var)
    f, b = f.numpy(), b.numpy()
    x = np.zeros((n_slots + 1, n_env, 4))
    x[0] = rng.normal(0, 1, (n_env, 4))
    u = rng.uniform(-3, 3, (n_slots, n_env, 2))
    w = rng.normal(0, np.sqrt(noise_var), (n_slots, n_env, 4)) if noise_var > 0 else 0 * x[1:]
    for t in range(n_slots):
        x[t + 1] = x[t] @ f.T + u[t] @ b.T + w[t]
    return x, u


def age_inputs(x, u, received, stamp, known_control: bool):
    """Per-slot estimator inputs: y~ [T+1, N, m], age [T+1, N, 2]."""
    n_slots = u.shape[0]
    t = np.arange(n_slots + 1)[:, None]
    u_prev = np.concatenate([np.zeros_like(u[:1]), u])  # u_prev[k] = u(k-1), 0 at k = 0
    env = np.arange(x.shape[1])[None, :]
    state = x[stamp, env]
    age_s = (t - stamp).astype(np.float64)
    if known_control:
        meas = np.concatenate([state, u_prev[np.broadcast_to(t, stamp.shape), env]], -1)
        age = np.stack([age_s, np.zeros_like(age_s)], -1)
    else:
        meas = np.concatenate([state, u_prev[stamp, env]], -1)
        age = np.stack([age_s, age_s], -1)
    return meas, age


def run(est, meas, age, received, is_init=None, out=None):
    """Drive ``est`` slot by slot as env.rollout would; returns estimates [T+1, N, d]."""
    if out is None:
        return drive(est, meas, age, received, is_init)
    estimates, out["cov"] = drive(est, meas, age, received, is_init, cov=True)
    return estimates


def filterpy_reference(meas, age, received, control_model, matrices, meas_var, u_true):
    """Infinite-buffer TVKF for one env with filterpy: store history, on arrival reset to the
    stored prior at s, update, predict forward to t."""
    f, b, q = (m.numpy() for m in matrices)
    if control_model == "noise":
        q = q + 3.0 * b @ b.T
    kf = KalmanFilter(dim_x=4, dim_z=4, dim_u=2)
    kf.F, kf.B, kf.Q, kf.H, kf.R = f, b, q, np.eye(4), meas_var * np.eye(4)
    x, p = meas[0, :4].copy(), meas_var * np.eye(4)
    hist = {0: (x, p)}
    held, anchor, out = meas[0, 4:].copy(), 0, [x]

    def control(k):  # control used for the step k-1 -> k
        return {"known": u_true[k - 1], "held": held, "noise": np.zeros(2)}[control_model]

    for t in range(1, len(received)):
        kf.x, kf.P = x.copy(), p.copy()
        kf.predict(u=control(t))
        hist[t] = (kf.x.copy(), kf.P.copy())
        s = t - int(round(age[t, 0]))
        if received[t] and s > anchor:
            kf.x, kf.P = (v.copy() for v in hist[s])
            kf.update(meas[t, :4])
            held, anchor = meas[t, 4:].copy(), s
            hist[s] = (kf.x.copy(), kf.P.copy())
            for k in range(s + 1, t + 1):
                kf.predict(u=control(k))
                hist[k] = (kf.x.copy(), kf.P.copy())
        x, p = kf.x.copy(), kf.P.copy()
        out.append(x)
    return np.stack(out)


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("control_model", ["known", "held", "noise"])
def test_matches_filterpy(control_model, path):
    rng = np.random.default_rng(1)
    n_slots = 600
    received, stamp = simulate_network(rng, 1, n_slots, p=0.15, q=0.3)
    x, u = simulate_vehicle(rng, 1, n_slots)
    meas, age = age_inputs(x, u, received, stamp, known_control=control_model == "known")
    assert received.sum() > 50 and age[:, 0, 0].max() > 10  # intermittent and aged
    mats = vehicle_matrices()
    est = KalmanFilterEstimator(control_model, matrices=mats)
    driver = run if path == "stepped" else drive_sequence
    got = driver(est, meas, age, received)[:, 0].numpy()
    ref = filterpy_reference(
        meas[:, 0], age[:, 0], received[:, 0], control_model, mats, 1e-9, u[:, 0]
    )
    assert np.abs(got - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


def mse_closed_form(p: float, q_mat: torch.Tensor, f: torch.Tensor, k_max: int = 50) -> float:
    """q = 1: age k w.p. p (1-p)^k, error sum_{j<k} F^j w -> MSE = sum_k P(k) tr Qsum_k."""
    total, qsum, fj = 0.0, torch.zeros_like(q_mat), torch.eye(4, dtype=torch.float64)
    for k in range(1, k_max):
        qsum = qsum + fj @ q_mat @ fj.T
        fj = f @ fj
        total += p * (1 - p) ** k * float(torch.trace(qsum))
    return total


def test_fresh_packets_reach_noise_floor():
    """q = 1, p = 0.99, known controls: exact on fresh slots, the one-step floor on age-1 slots."""
    rng = np.random.default_rng(2)
    n_env, n_slots, p = 64, 2500, 0.99
    received, stamp = simulate_network(rng, n_env, n_slots, p=p, q=1.0)
    x, u = simulate_vehicle(rng, n_env, n_slots)
    meas, age = age_inputs(x, u, received, stamp, known_control=True)
    f, b, q = vehicle_matrices()
    est = KalmanFilterEstimator("known", matrices=(f, b, q))
    err2 = ((run(est, meas, age, received).numpy() - x) ** 2).sum(-1)[1:]
    age_s = age[1:, :, 0]
    assert err2[age_s == 0].max() < 1e-12  # a fresh exact measurement is the state
    floor = float(torch.trace(q))  # E|w|^2 over one slot
    rms_age1 = np.sqrt(err2[age_s == 1].mean())
    assert abs(rms_age1 / np.sqrt(floor) - 1) < 0.05
    rmse = np.sqrt(err2.mean())
    assert abs(rmse / np.sqrt(mse_closed_form(p, q, f)) - 1) < 0.05


def test_noise_free_known_controls_are_exact():
    rng = np.random.default_rng(3)
    mats = vehicle_matrices(0.0)
    received, stamp = simulate_network(rng, 8, 400, p=0.05, q=0.3)
    x, u = simulate_vehicle(rng, 8, 400, noise_var=0.0, matrices=mats)
    meas, age = age_inputs(x, u, received, stamp, known_control=True)
    got = run(KalmanFilterEstimator("known", matrices=mats), meas, age, received).numpy()
    assert np.abs(got - x).max() < 1e-9


@pytest.mark.slow
def test_long_outages_stay_psd_and_finite():
    rng = np.random.default_rng(4)
    n_env, n_slots = 3, 10000  # outages of up to ~4900 slots, 15 packets after them
    received, stamp = simulate_network(rng, n_env, n_slots, p=0.0005, q=0.3)
    x, u = simulate_vehicle(rng, n_env, n_slots)
    meas, age = age_inputs(x, u, received, stamp, known_control=False)
    assert age[:, :, 0].max() > 2000
    for model in ("held",):
        out = {}
        est_m = run(KalmanFilterEstimator(model, return_cov=True), meas, age, received, out=out)
        cov = out["cov"]
        assert torch.isfinite(est_m).all() and torch.isfinite(cov).all()
        assert torch.allclose(cov, cov.mT, rtol=1e-12, atol=0)
        eig = torch.linalg.eigvalsh(cov[::97])
        assert (eig > -1e-12 * eig.abs().amax(-1, keepdim=True)).all()


def test_partial_reset_matches_fresh_filter():
    """Resetting env 0 mid-run leaves env 1 alone and makes env 0 equal a fresh filter."""
    rng = np.random.default_rng(5)
    n_slots, t_reset = 300, 120
    received, stamp = simulate_network(rng, 2, n_slots, p=0.1, q=0.3)
    x, u = simulate_vehicle(rng, 2, n_slots)
    meas, age = age_inputs(x, u, received, stamp, known_control=True)
    mats = vehicle_matrices()
    base = run(KalmanFilterEstimator("known", matrices=mats), meas, age, received)
    # env 0 starts a new episode at t_reset (its network restarts; x(t_reset) is its x(0))
    sl = slice(t_reset, None)
    m2, a2, r2 = meas.copy(), age.copy(), received.copy()
    net_rng = np.random.default_rng(6)
    received_new, stamp_new = simulate_network(net_rng, 1, n_slots - t_reset, 0.1, 0.3)
    sub_m, sub_a = age_inputs(x[sl, :1], u[t_reset:, :1], received_new, stamp_new, True)
    m2[sl, :1], a2[sl, :1], r2[sl, :1] = sub_m, sub_a, received_new
    init = np.zeros_like(received)
    init[0] = True
    init[t_reset, 0] = True
    mixed = run(KalmanFilterEstimator("known", matrices=mats), m2, a2, r2, is_init=init)
    fresh = run(KalmanFilterEstimator("known", matrices=mats), sub_m, sub_a, received_new)
    assert torch.equal(mixed[:, 1], base[:, 1])
    assert torch.allclose(mixed[sl, 0], fresh[:, 0], rtol=0, atol=1e-9)


def test_older_packet_is_ignored():
    """A packet whose stamp is not newer than the filter's newest leaves the estimate as is."""
    est = KalmanFilterEstimator("held", matrices=vehicle_matrices())
    n = 2
    y0 = torch.tensor([[0.0, 0, 1, 0, 0, 0]] * n, dtype=torch.float64)
    seq = [  # (received, y~, age)
        (False, y0, 0.0),  # t = 0 (is_init)
        (False, y0, 1.0),
        (True, torch.tensor([[1.0, 1, 2, 2, 0, 0]] * n, dtype=torch.float64), 0.0),  # stamp 2
        (True, torch.tensor([[9.0, 9, 9, 9, 0, 0]] * n, dtype=torch.float64), 3.0),  # stamp 0
    ]
    state, outs = None, []
    for t, (rec, y, a) in enumerate(seq):
        rec_t = torch.tensor([[rec], [rec and t < 3]])  # env 1 never sees the stale packet
        td = TensorDict(
            {
                "received_measurement": y,
                "age": torch.full((n, 2), a, dtype=torch.float64),
                "received": rec_t,
                "is_init": torch.full((n, 1), t == 0),
            },
            [n],
        )
        if state is not None:
            td.update(state)
        td = est(td)
        state, outs = td["next"], [*outs, td["estimate"]]
    assert torch.allclose(outs[2][0], torch.tensor([1.0, 1, 2, 2], dtype=torch.float64))
    assert torch.equal(outs[3][0], outs[3][1])  # the stale packet changed nothing
    assert torch.allclose(outs[3][0], torch.tensor([1.2, 1.2, 2, 2], dtype=torch.float64))


def test_bad_inputs():
    with pytest.raises(ValueError, match="control_model"):
        KalmanFilterEstimator("magic")
    with pytest.raises(ValueError, match="age_key"):
        KalmanFilterEstimator(age_key="stale_age")
    with pytest.raises(ValueError, match="meas_var"):
        KalmanFilterEstimator(meas_var=0.0)
    est = KalmanFilterEstimator("noise", matrices=vehicle_matrices())
    td = TensorDict(
        {
            "received_measurement": torch.zeros(2, 5),
            "age": torch.zeros(2, 2),
            "received": torch.zeros(2, 1, dtype=torch.bool),
            "is_init": torch.ones(2, 1, dtype=torch.bool),
        },
        [2],
    )
    with pytest.raises(ValueError, match="measurement_dim=6"):
        est(td)
    td["received_measurement"] = torch.zeros(2, 6)
    td["age"] = torch.ones(2, 2)
    with pytest.raises(ValueError, match="known_control"):
        KalmanFilterEstimator("known", matrices=vehicle_matrices())(td)


def test_default_matrices_are_the_systems_model():
    pytest.importorskip("laa_rl.systems.linear_vehicle")
    est = KalmanFilterEstimator("known")
    f, b, q = vehicle_matrices()
    assert torch.allclose(est.F, f) and torch.allclose(est.B, b) and torch.allclose(est.Q, q)


@pytest.mark.skipif(importlib.util.find_spec("laa_rl.envs") is None, reason="make_env not yet")
def test_rollout_through_make_env():
    """The real stack: in env.rollout the known-control KF tracks the state far better than hold."""
    from torchrl.envs.utils import RandomPolicy

    from laa_rl.envs import make_env
    from laa_rl.estimators import HoldEstimator

    env = make_env(
        {"name": "linear_vehicle"},
        {"mode": "fixed", "p": 0.1, "q": 0.3},
        {"known_control": True},
        num_envs=4,
        seed=0,
        dtype=torch.float64,
    )
    kf = KalmanFilterEstimator("known", out_key="kf")
    hold = HoldEstimator(4, 6, out_key="hold")
    env.append_transform(kf.make_tensordict_primer())
    driver = RandomPolicy(env.action_spec)

    def policy(td):
        return driver(hold(kf(td)))

    roll = env.rollout(300, policy=policy)
    truth = roll["state"]
    err_kf = (roll["kf"] - truth).pow(2).sum(-1).mean().sqrt()
    err_hold = (roll["hold"] - truth).pow(2).sum(-1).mean().sqrt()
    assert torch.isfinite(err_kf) and err_kf < 0.7 * err_hold
