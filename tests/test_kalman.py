"""KalmanFilterEstimator against filterpy, closed forms and invariants.

The data come from the linear model (eq. 7) and a small FCFS Geo/Geo/1 simulation written
here to the timing contract of ``laa_rl/keys.py`` (arrival, then service, in each slot), so
the filter math is tested without the network/age transforms; the reference is filterpy's
``KalmanFilter`` inside the infinite-buffer loop of ``_driver.infinite_buffer_reference``
(true and noisy ages, stale packets under both policies, restarts, covariances); an
integration test runs the real stack through ``make_env``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _driver import (
    chain_episodes,
    drive,
    drive_sequence,
    infinite_buffer_reference,
    noisy_ages,
    simulate_network,
)
from filterpy.kalman import KalmanFilter
from tensordict import TensorDict

from laa_rl.estimators.filtering import kalman_equations
from laa_rl.estimators.kalman import KalmanFilterEstimator
from laa_rl.systems import LinearVehicleParams

DT = 0.1


def vehicle_matrices(noise_var: float = 0.2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 7 written out independently of laa_rl.systems."""
    f = torch.eye(4, dtype=torch.float64)
    f[0, 2] = f[1, 3] = DT
    b = torch.tensor([[DT**2 / 2, 0], [0, DT**2 / 2], [DT, 0], [0, DT]], dtype=torch.float64)
    return f, b, noise_var * torch.eye(4, dtype=torch.float64)


def vehicle_kf(control_model: str, matrices=None, **kwargs) -> KalmanFilterEstimator:
    """The generic filter built from eq. 7's matrices typed in here (the noise model's
    control variance: 3, that of U[-3, 3])."""
    f, b, q = matrices or vehicle_matrices()
    return KalmanFilterEstimator(control_model, F=f, B=b, Q=q, control_var=3.0, **kwargs)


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


def filterpy_reference(
    meas, age, received, control_model, matrices, meas_var, u_step, is_init=None, stale="ignore"
):
    """The infinite-buffer TVKF for one env with filterpy: ``(estimates, covariances,
    stale packets)``. ``u_step[k]`` is the control applied from ``k - 1`` to ``k``."""
    f, b, q = (m.numpy() for m in matrices)
    if control_model == "noise":
        q = q + 3.0 * b @ b.T  # U[-3, 3] per axis: variance 3
    kf = KalmanFilter(dim_x=4, dim_z=4, dim_u=2)
    kf.F, kf.B, kf.Q, kf.H, kf.R = f, b, q, np.eye(4), meas_var * np.eye(4)
    if is_init is None:
        is_init = np.arange(len(received)) == 0

    def control(k, held):
        if control_model == "known":
            return u_step[k]
        return held if control_model == "held" else np.zeros(2)

    return infinite_buffer_reference(
        kf, meas, age, received, is_init, dim=4, meas_var=meas_var, control=control, stale=stale
    )


def vehicle_episodes(rng, lengths, p, q, known_control, noisy_sd=0.0):
    """One env over back-to-back episodes (restarts), optionally with noisy ages: the
    estimator's inputs ``[T, 1, ...]`` and ``u_step`` [T, 1, 2] (0 at each reset)."""
    parts = []
    for n_slots in lengths:
        received, stamp = simulate_network(rng, 1, n_slots - 1, p, q)
        x, u = simulate_vehicle(rng, 1, n_slots - 1)
        meas, age = age_inputs(x, u, received, stamp, known_control)
        if noisy_sd:
            age = noisy_ages(rng, age, received, noisy_sd, groups=(0,) if known_control else (0, 1))
        u_step = np.concatenate([np.zeros_like(u[:1]), u])
        parts.append({"meas": meas, "age": age, "received": received, "u_step": u_step, "x": x})
    return chain_episodes(parts)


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
    est = vehicle_kf(control_model, mats)
    driver = run if path == "stepped" else drive_sequence
    got = driver(est, meas, age, received)[:, 0].numpy()
    u_step = np.concatenate([np.zeros_like(u[:1]), u])
    ref, _, _ = filterpy_reference(
        meas[:, 0], age[:, 0], received[:, 0], control_model, mats, 1e-9, u_step[:, 0]
    )
    assert np.abs(got - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("stale", ["ignore", "clamp"])
@pytest.mark.parametrize("control_model", ["known", "held", "noise"])
def test_matches_filterpy_with_noisy_ages_stale_packets_and_restarts(control_model, stale, path):
    """Noisy ages (stamps placed at the wrong slot; stale packets), restarts mid-sequence,
    both stale policies: the filter still equals filterpy in the same loop."""
    rng = np.random.default_rng(21)
    data = vehicle_episodes(rng, [260, 90, 250], 0.2, 0.35, control_model == "known", 4.0)
    mats = vehicle_matrices()
    est = vehicle_kf(control_model, mats, stale=stale, age_key="noisy_age")
    driver = run if path == "stepped" else drive_sequence
    got = driver(est, data["meas"], data["age"], data["received"], data["is_init"])[:, 0]
    ref, _, n_stale = filterpy_reference(
        data["meas"][:, 0],
        data["age"][:, 0],
        data["received"][:, 0],
        control_model,
        mats,
        1e-9,
        data["u_step"][:, 0],
        is_init=data["is_init"][:, 0],
        stale=stale,
    )
    assert n_stale >= 5 and data["is_init"].sum() == 3  # the cases under test do occur
    assert np.abs(got.numpy() - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())
    if stale == "clamp":  # the policy matters: ignoring differs
        ignored, _, _ = filterpy_reference(
            data["meas"][:, 0],
            data["age"][:, 0],
            data["received"][:, 0],
            control_model,
            mats,
            1e-9,
            data["u_step"][:, 0],
            is_init=data["is_init"][:, 0],
        )
        assert np.abs(ignored - ref).max() > 1e-3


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
    est = vehicle_kf("known", (f, b, q))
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
    got = run(vehicle_kf("known", mats), meas, age, received).numpy()
    assert np.abs(got - x).max() < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("control_model", ["held", "noise"])
def test_long_outage_covariance_matches_filterpy(control_model):
    """Outages of thousands of slots: the covariance the filter reports at every slot
    (``return_cov``, from the k-step tables) is filterpy's, and stays symmetric PSD."""
    rng = np.random.default_rng(4)
    n_env, n_slots = 3, 10000  # outages of up to ~4900 slots, 15 packets after them
    received, stamp = simulate_network(rng, n_env, n_slots, p=0.0005, q=0.3)
    x, u = simulate_vehicle(rng, n_env, n_slots)
    meas, age = age_inputs(x, u, received, stamp, known_control=False)
    assert age[:, :, 0].max() > 2000
    mats = vehicle_matrices()
    out = {}
    est = vehicle_kf(control_model, mats, return_cov=True)
    got = run(est, meas, age, received, out=out).numpy()
    cov = out["cov"]
    for env in range(n_env):
        ref_x, ref_p, _ = filterpy_reference(
            meas[:, env], age[:, env], received[:, env], control_model, mats, 1e-9, None
        )
        scale = np.abs(ref_p).max(axis=(1, 2), keepdims=True)  # P grows ~k^3: relative
        assert (np.abs(cov[:, env].numpy() - ref_p) <= 1e-9 * scale).all()
        assert np.abs(got[:, env] - ref_x).max() < 1e-9 * np.abs(ref_x).max()
    assert float(cov[-1].abs().max()) > 1e6  # a long outage: P is large at the end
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
    base = run(vehicle_kf("known", mats), meas, age, received)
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
    mixed = run(vehicle_kf("known", mats), m2, a2, r2, is_init=init)
    fresh = run(vehicle_kf("known", mats), sub_m, sub_a, received_new)
    assert torch.equal(mixed[:, 1], base[:, 1])
    assert torch.allclose(mixed[sl, 0], fresh[:, 0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("stale", ["ignore", "clamp"])
def test_stale_packet_by_hand(stale):
    """A packet whose stamp is not newer than the filter's newest: ignored, the estimate goes
    on from the anchor; clamped, it is used as if stamped just after the anchor (here: now)."""
    est = vehicle_kf("held", vehicle_matrices(), stale=stale)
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
    # env 1 (no stale packet): the anchor at stamp 2 predicted one slot, p += dt v
    on_from_anchor = torch.tensor([1.2, 1.2, 2, 2], dtype=torch.float64)
    assert torch.allclose(outs[3][1], on_from_anchor)
    if stale == "ignore":
        assert torch.equal(outs[3][0], outs[3][1])  # the stale packet changed nothing
    else:  # stamp 0 -> 3 = anchor + 1 = t: the exact measurement is the estimate
        torch.testing.assert_close(outs[3][0], y[0, :4], rtol=0, atol=1e-6)


def test_bad_inputs():
    with pytest.raises(ValueError, match="control_model"):
        KalmanFilterEstimator("magic")
    with pytest.raises(ValueError, match="age_key"):
        KalmanFilterEstimator(age_key="")  # any (nested) key is accepted; an empty one is not
    with pytest.raises(ValueError, match="meas_var"):
        KalmanFilterEstimator(meas_var=0.0)
    est = vehicle_kf("noise", vehicle_matrices())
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
        vehicle_kf("known", vehicle_matrices())(td)
    td["age"] = torch.tensor([[0.0, 0.0], [-1.5, 0.0]])
    with pytest.raises(ValueError, match=r"age must be >= 0 slots; got -1\.5"):
        est(td)
    seq = TensorDict({k: v[:, None] for k, v in td.items()}, [2, 1])
    with pytest.raises(ValueError, match=r"age must be >= 0 slots; got -1\.5"):
        est.filter_sequence(seq)
    with pytest.raises(ValueError, match="unknown LinearVehicleParams field"):
        KalmanFilterEstimator(params={"tau": 0.1})
    f, b, q = vehicle_matrices()
    with pytest.raises(ValueError, match=r"give all of F, B, Q or none .*got only \['F', 'B'\]"):
        KalmanFilterEstimator(F=f, B=b)
    with pytest.raises(ValueError, match="control_model='noise' needs control_var"):
        KalmanFilterEstimator("noise", F=f, B=b, Q=q)
    with pytest.raises(ValueError, match=r"F \[n, n\], B \[n, c\], Q \[n, n\] expected"):
        KalmanFilterEstimator(F=f, B=b, Q=q[:2, :2])
    with pytest.raises(ValueError, match="params .* only without F, B, Q"):
        KalmanFilterEstimator(F=f, B=b, Q=q, params={"dt": 0.2})


def test_default_matrices_are_the_systems_model():
    est = KalmanFilterEstimator("known")
    f, b, q = vehicle_matrices()
    assert torch.allclose(est.F, f) and torch.allclose(est.B, b) and torch.allclose(est.Q, q)


def test_params_build_the_model():
    """The system's params (or a config's ``env`` block as a mapping) set F, B, Q and the
    control variance; the matrices are eq. 7 typed in for dt = 0.2 (independent)."""
    dt, var = 0.2, 0.5
    f = torch.eye(4, dtype=torch.float64)
    f[0, 2] = f[1, 3] = dt
    b = torch.tensor([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]], dtype=torch.float64)
    params = LinearVehicleParams(dt=dt, noise_var=var, accel_max=6.0)
    for est in (
        KalmanFilterEstimator("noise", params=params),
        KalmanFilterEstimator("noise", params={"dt": dt, "noise_var": var, "accel_max": 6.0}),
        KalmanFilterEstimator.linear_vehicle("noise", params),
    ):
        torch.testing.assert_close(est.F, f)
        torch.testing.assert_close(est.B, b)
        # noise controls: Q + Sigma_u B B^T, Sigma_u = 6^2 / 3 (U[-6, 6] per axis)
        torch.testing.assert_close(est.Q, var * torch.eye(4, dtype=torch.float64) + 12.0 * b @ b.T)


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


def _spd(rng, k, n):
    a = rng.normal(size=(k, n, n))
    return a @ a.transpose(0, 2, 1) + n * np.eye(n)


def test_equations_match_filterpy_functions():
    """kalman_equations.predict / update against filterpy's functional predict / update,
    with a general H, R, B (the filters use H = I, R = r I: checked as the same call)."""
    from filterpy.kalman import predict as fp_predict
    from filterpy.kalman import update as fp_update

    rng = np.random.default_rng(7)
    k, n, m, c = 5, 4, 3, 2
    x, u = rng.normal(size=(k, n, 1)), rng.normal(size=(k, c, 1))
    P, Q, R = _spd(rng, k, n), _spd(rng, k, n), _spd(rng, k, m)
    F, B, H = rng.normal(size=(k, n, n)), rng.normal(size=(k, n, c)), rng.normal(size=(k, m, n))
    z = rng.normal(size=(k, m, 1))
    t = {
        name: torch.tensor(v)
        for name, v in dict(x=x, u=u, P=P, Q=Q, R=R, F=F, B=B, H=H, z=z).items()
    }
    prior = kalman_equations.predict(t["x"], t["P"], t["F"], t["Q"], t["u"], t["B"])
    post = kalman_equations.update(t["x"], t["P"], t["z"], t["R"], t["H"])
    simple = kalman_equations.update(t["x"], t["P"], t["z"], t["R"], t["H"], joseph=False)
    for i in range(k):
        want_prior = fp_predict(x[i], P[i], F[i], Q[i], u[i], B[i])
        want_post = fp_update(x[i], P[i], z[i], R[i], H[i])
        for got, want in zip((*prior, *post), (*want_prior, *want_post), strict=True):
            np.testing.assert_allclose(got[i].numpy(), want, rtol=1e-10, atol=1e-12)
        for got, want in zip(simple, want_post, strict=True):  # P - K S K^T: the same P
            np.testing.assert_allclose(got[i].numpy(), want, rtol=1e-9, atol=1e-10)
    # H = None is the identity; a float R is R = r I
    eye_post = kalman_equations.update(t["x"], t["P"], t["x"] + 1.0, 0.3)
    want = fp_update(x[0], P[0], x[0] + 1.0, 0.3 * np.eye(n), np.eye(n))
    for got, want_i in zip(eye_post, want, strict=True):
        np.testing.assert_allclose(got[0].numpy(), want_i, rtol=1e-10, atol=1e-12)


def test_power_tables_equal_repeated_prediction():
    """One predict with the k-step tables = k predicts with (F, Q, B u), for each k."""
    from laa_rl.estimators.filtering import PowerTables

    f, b, q = vehicle_matrices()
    tables = PowerTables(f, b, q)
    steps = torch.tensor([0, 1, 5, 37, 130])
    tables.ensure(int(steps.max()))
    assert tables.size == 256  # doubling
    x0 = torch.tensor([[1.0], [-2.0], [0.5], [3.0]], dtype=torch.float64)
    p0 = 0.1 * torch.eye(4, dtype=torch.float64)
    u = torch.tensor([[0.7], [-1.2]], dtype=torch.float64)
    f_k, q_k, g_k = tables.at(steps)
    k_rows = len(steps)
    got_x, got_p = kalman_equations.predict(
        x0.expand(k_rows, 4, 1), p0.expand(k_rows, 4, 4), f_k, q_k, u.expand(k_rows, 2, 1), g_k
    )
    for row, k in enumerate(steps.tolist()):
        x, p = x0.numpy(), p0.numpy()
        for _ in range(k):
            x, p = f.numpy() @ x + b.numpy() @ u.numpy(), f.numpy() @ p @ f.numpy().T + q.numpy()
        np.testing.assert_allclose(got_x[row].numpy(), x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_p[row].numpy(), p, rtol=1e-11, atol=1e-12)


def test_a_system_configs_env_block_builds_the_filter():
    """``conf/system/linear_vehicle.yaml``'s ``env`` block passed as is (what the evaluation
    does): the paper's model, and the noise model's control variance from accel_max."""
    from pathlib import Path

    from omegaconf import OmegaConf

    conf = OmegaConf.load(Path(__file__).parents[1] / "conf/system/linear_vehicle.yaml")
    est = KalmanFilterEstimator("noise", params=OmegaConf.to_container(conf.env))
    f, b, q = vehicle_matrices()
    assert est.params == LinearVehicleParams()
    torch.testing.assert_close(est.Q, q + 3.0 * b @ b.T)
    torch.testing.assert_close(est.F, f)


def test_kalman_noise_model_accepts_a_zero_control_variance_and_refuses_a_negative_one():
    # control_var = 0: the control adds no covariance, Q is the process noise alone
    zero = KalmanFilterEstimator("noise", control_var=0.0)
    torch.testing.assert_close(zero.Q, KalmanFilterEstimator("known").Q, rtol=0, atol=0)
    one = KalmanFilterEstimator("noise", control_var=1.0)
    torch.testing.assert_close(one.Q, zero.Q + one.B @ one.B.mT, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="control_var"):
        KalmanFilterEstimator("noise", control_var=-1.0)
