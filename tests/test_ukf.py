"""UKFEstimator against filterpy's UnscentedKalmanFilter, and invariants.

The cartpole is simulated here in numpy (gymnasium's equations with the paper's parameters
typed in, cart speed clamped to +-10 m/s, explicit Euler or semi-implicit) and the network
with a small FCFS Geo/Geo/1 simulation following ``laa_rl/keys.py``; the filterpy oracle
uses the same numpy model inside the infinite-buffer loop of
``_driver.infinite_buffer_reference`` (true and noisy ages, stale packets under both
policies, restarts, covariances), and a process noise written here from its description,
so the test also checks the estimator's wiring to ``cartpole_step`` (state order, units)
and its held-force covariance.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from _driver import (
    chain_episodes,
    drive,
    drive_sequence,
    infinite_buffer_reference,
    noisy_ages,
    random_ukf_inputs,
    simulate_network,
)
from filterpy.kalman import MerweScaledSigmaPoints as FilterpyPoints
from filterpy.kalman import UnscentedKalmanFilter
from filterpy.kalman import unscented_transform as filterpy_transform

from laa_rl.estimators.filtering import (
    MerweScaledSigmaPoints,
    merwe_weights,
    unscented_predict,
    unscented_transform,
    unscented_update,
)
from laa_rl.estimators.filtering.cartpole_unscented import cartpole_transition
from laa_rl.estimators.filtering.transition_model import TransitionModel
from laa_rl.estimators.ukf import UKFEstimator
from laa_rl.systems import CartpoleParams

DT, FORCE = 0.01, 10.0


def np_cartpole(s: np.ndarray, force: float, integrator: str = "euler") -> np.ndarray:
    """One step on (theta, theta_dot, x_dot) [..., 3] (gymnasium's equations, m_c = 5 kg,
    m_p = 1 kg, l = 1 m, g = 9.8 m/s^2, dt = 0.01 s, cart speed clamped to 10 m/s)."""
    th, thd, xd = s[..., 0], s[..., 1], s[..., 2]
    m, mp, l, g = 6.0, 1.0, 1.0, 9.8
    temp = (force + mp * l * thd**2 * np.sin(th)) / m
    thacc = (g * np.sin(th) - np.cos(th) * temp) / (l * (4 / 3 - mp * np.cos(th) ** 2 / m))
    xacc = temp - mp * l * thacc * np.cos(th) / m
    new_thd = thd + DT * thacc
    new_th = th + DT * (thd if integrator == "euler" else new_thd)
    return np.stack([new_th, new_thd, np.clip(xd + DT * xacc, -10, 10)], -1)


def held_process_noise(process_var: float, integrator: str = "euler") -> np.ndarray:
    """The held-control Q from its description, by hand: ``process_var I + 2 F^2 b b^T``,
    ``b`` the one-slot response to a unit force at rest. There (theta = theta_dot = 0) eq. 8
    gives temp = F / 6, theta_acc = -temp / (4/3 - 1/6) = -F / 7, x_acc = temp + F / 42 =
    4 F / 21; so b = (0, -dt / 7, 4 dt / 21) (Euler), and theta moves by dt theta_dot' =
    -dt^2 / 7 under the semi-implicit rule."""
    theta = 0.0 if integrator == "euler" else -(DT**2) / 7
    b = np.array([theta, -DT / 7, 4 * DT / 21])
    return process_var * np.eye(3) + 2 * FORCE**2 * np.outer(b, b)


def simulate(rng, n_env, n_slots, p, q, known_control, integrator="euler"):
    """Trajectory x [T+1, N, 3], forces [T, N], and estimator inputs per slot."""
    x = np.zeros((n_slots + 1, n_env, 3))
    x[0] = rng.uniform(-0.05, 0.05, (n_env, 3))
    f = np.where(rng.random((n_slots, n_env)) < 0.5, -FORCE, FORCE)
    for t in range(n_slots):
        x[t + 1] = np_cartpole(x[t], f[t], integrator)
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


def cartpole_episodes(rng, lengths, p, q, known_control, noisy_sd):
    """One env over back-to-back episodes, noisy ages: inputs [T, 1, ...], forces u_step."""
    parts = []
    for n_slots in lengths:
        x, f, meas, age, received = simulate(rng, 1, n_slots - 1, p, q, known_control)
        age = noisy_ages(rng, age, received, noisy_sd, groups=(0,) if known_control else (0, 1))
        u_step = np.concatenate([np.zeros((1, 1)), f])  # applied from k - 1 to k
        parts.append({"meas": meas, "age": age, "received": received, "u_step": u_step})
    return chain_episodes(parts)


def run(est, meas, age, received, is_init=None):
    return drive(est, meas, age, received, is_init, cov=True)


def filterpy_reference(
    meas, age, received, u_step, control_model, q_matrix, is_init=None, stale="ignore", **kw
):
    """The infinite-buffer UKF for one env with filterpy: ``(estimates, covariances,
    stale packets)``; ``u_step[k]`` is the force applied from ``k - 1`` to ``k``."""
    integrator = kw.get("integrator", "euler")
    points = FilterpyPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(
        3, 3, DT, hx=lambda s: s, fx=lambda s, dt, u: np_cartpole(s, u, integrator), points=points
    )
    ukf.Q, ukf.R = q_matrix, 1e-9 * np.eye(3)
    if is_init is None:
        is_init = np.arange(len(received)) == 0

    def control(k, held):
        return u_step[k] if control_model == "known" else float(held[0])

    def draw_sigmas(filt):  # the update's sigma points come from the prior at the stamp
        filt.sigmas_f = points.sigma_points(filt.x, filt.P)

    return infinite_buffer_reference(
        ukf,
        meas,
        age,
        received,
        is_init,
        dim=3,
        meas_var=1e-9,
        control=control,
        stale=stale,
        before_update=draw_sigmas,
    )


def reference_q(control_model: str, process_var: float, integrator: str = "euler"):
    if control_model == "held":
        return held_process_noise(process_var, integrator)
    return process_var * np.eye(3)


# --- the pieces against filterpy and the readable reference ------------------------------
def test_weights_and_points_match_filterpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=3)
    a = rng.normal(size=(3, 3))
    p = a @ a.T + 0.1 * np.eye(3)
    for alpha, beta, kappa in [(1.0, 2.0, 0.0), (0.3, 2.0, 1.0)]:
        theirs = FilterpyPoints(3, alpha=alpha, beta=beta, kappa=kappa)
        wm, wc, _ = merwe_weights(3, alpha, beta, kappa)
        assert np.allclose(wm.numpy(), theirs.Wm) and np.allclose(wc.numpy(), theirs.Wc)
        ours = MerweScaledSigmaPoints(3, alpha, beta, kappa)
        sigmas = ours.sigma_points(torch.tensor(x)[None], torch.tensor(p)[None])[0]
        np.testing.assert_allclose(sigmas.numpy(), theirs.sigma_points(x, p), rtol=1e-12)
        moved = np.sin(sigmas.numpy())  # any nonlinear map
        want = filterpy_transform(moved, theirs.Wm, theirs.Wc, np.eye(3))
        got = unscented_transform(torch.tensor(moved)[None], ours.Wm, ours.Wc, torch.eye(3))
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g[0].numpy(), w, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
@pytest.mark.parametrize(("alpha", "kappa"), [(1.0, 0.0), (0.5, 1.0)])  # Wc[0] < 0 too
def test_fast_predictions_equal_the_reference(integrator, alpha, kappa):
    """The two fast unscented predictions (row: sigma-point maps, LAPACK Cholesky; column:
    closed-form Cholesky, 5 distinct points) against the readable one (sigma points, the
    model, the unscented transform)."""
    est = UKFEstimator("held", alpha=alpha, kappa=kappa, params={"integrator": integrator})
    k = 64
    mean, cov, force = random_ukf_inputs(k)
    want_m, want_p = unscented_predict(
        mean, cov, lambda s: est.model(s, force[:, None, None]), est.points, est.Q
    )
    control = force[:, None]
    row_m, row_p = est.predict(mean, cov, control)
    col_m, col_p = est.column_predict(mean.T.contiguous(), cov.permute(1, 2, 0), control)
    # the generic predictions of the same transition (what a model without its own uses)
    transition = functools.partial(cartpole_transition, params=est.params)
    generic = TransitionModel(transition, 3, 1, est.params.dt)
    gen_m, gen_p = generic.row_predictor(est.points, est.Q).predict(mean, cov, control)
    gcol_m, gcol_p = generic.column_predictor(est.points, est.Q)(
        mean.T.contiguous(), cov.permute(1, 2, 0), control
    )
    for got_m, got_p in (
        (row_m, row_p),
        (col_m.T, col_p.permute(2, 0, 1)),
        (gen_m, gen_p),
        (gcol_m.T, gcol_p.permute(2, 0, 1)),
    ):
        torch.testing.assert_close(got_m, want_m, rtol=0, atol=1e-12)
        torch.testing.assert_close(got_p, want_p, rtol=0, atol=1e-12)


def test_update_equals_the_unscented_update():
    """With H = I the unscented update from the prior's sigma points is the linear update
    the filter computes (K = P (P + R)^-1, P - K S K^T)."""
    est = UKFEstimator("known", meas_var=1e-3)
    gen = torch.Generator().manual_seed(1)
    mean = torch.randn(16, 3, generator=gen, dtype=torch.float64)
    a = torch.randn(16, 3, 3, generator=gen, dtype=torch.float64)
    cov = a @ a.mT + 0.1 * torch.eye(3, dtype=torch.float64)
    z = mean + torch.randn(16, 3, generator=gen, dtype=torch.float64)
    want = unscented_update(mean, cov, z, est.R, lambda s: s, est.points)
    for got, ref in zip(est.update(mean, cov, z), want, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_held_force_covariance_is_the_hand_written_one(integrator):
    est = UKFEstimator("held", process_var=1e-6, params={"integrator": integrator})
    np.testing.assert_allclose(
        est.Q.numpy(), held_process_noise(1e-6, integrator), rtol=1e-9, atol=1e-15
    )
    known = UKFEstimator("known", process_var=1e-6)
    np.testing.assert_array_equal(known.Q.numpy(), 1e-6 * np.eye(3))


# --- the filter against filterpy ------------------------------------------------------------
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
    u_step = np.concatenate([np.zeros(1), f[:, 0]])
    q_matrix = reference_q(control_model, 1e-6)
    ref, _, _ = filterpy_reference(
        meas[:, 0], age[:, 0], received[:, 0], u_step, control_model, q_matrix
    )
    assert np.abs(got[:, 0].numpy() - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("stale", ["ignore", "clamp"])
@pytest.mark.parametrize("control_model", ["known", "held"])
def test_matches_filterpy_with_noisy_ages_stale_packets_and_restarts(control_model, stale, path):
    rng = np.random.default_rng(22)
    data = cartpole_episodes(rng, [220, 80, 200], 0.2, 0.35, control_model == "known", 4.0)
    est = UKFEstimator(control_model, process_var=1e-6, stale=stale, age_key="noisy_age")
    args = (data["meas"], data["age"], data["received"], data["is_init"])
    got = run(est, *args)[0] if path == "stepped" else drive_sequence(est, *args)
    ref, _, n_stale = filterpy_reference(
        data["meas"][:, 0],
        data["age"][:, 0],
        data["received"][:, 0],
        data["u_step"][:, 0],
        control_model,
        reference_q(control_model, 1e-6),
        is_init=data["is_init"][:, 0],
        stale=stale,
    )
    assert n_stale >= 5 and data["is_init"].sum() == 3  # the cases under test do occur
    assert np.abs(got[:, 0].numpy() - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("path", ["stepped", "sequence"])
def test_semi_implicit_matches_filterpy(path):
    """The semi-implicit integrator reaches the filter's model (and its held-force Q)."""
    rng = np.random.default_rng(16)
    x, f, meas, age, received = simulate(rng, 1, 400, 0.15, 0.3, False, "semi-implicit")
    est = UKFEstimator("held", process_var=1e-6, params={"integrator": "semi-implicit"})
    got = run(est, meas, age, received)[0] if path == "stepped" else None
    if got is None:
        got = drive_sequence(est, meas, age, received)
    q_matrix = held_process_noise(1e-6, "semi-implicit")
    ref, _, _ = filterpy_reference(
        meas[:, 0], age[:, 0], received[:, 0], None, "held", q_matrix, integrator="semi-implicit"
    )
    assert np.abs(got[:, 0].numpy() - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())
    euler, _, _ = filterpy_reference(meas[:, 0], age[:, 0], received[:, 0], None, "held", q_matrix)
    assert np.abs(euler - ref).max() > 1e-4  # the integrator matters here


def test_long_outage_covariance_matches_filterpy():
    """Outages of hundreds of slots: the covariance (the held force's uncertainty grows) is
    filterpy's at every slot, and stays symmetric positive definite."""
    rng = np.random.default_rng(13)
    x, f, meas, age, received = simulate(rng, 3, 3000, 0.002, 0.3, known_control=False)
    assert age[:, :, 0].max() > 400
    got, cov = run(UKFEstimator("held"), meas, age, received)
    for env in range(3):
        ref_x, ref_p, _ = filterpy_reference(
            meas[:, env], age[:, env], received[:, env], None, "held", held_process_noise(1e-9)
        )
        # relative to P's size at t or t - 1: after an update P ~ R is the difference of two
        # numbers of the prior's size (P - K S K^T), so its rounding is the prior's
        size = np.abs(ref_p).max(axis=(1, 2))
        size = np.maximum(size, np.concatenate([size[:1], size[:-1]]))[:, None, None]
        assert (np.abs(cov[:, env].numpy() - ref_p) <= 5e-8 * size).all()
        assert np.abs(got[:, env].numpy() - ref_x).max() < 1e-8 * max(1.0, np.abs(ref_x).max())
    assert torch.allclose(cov, cov.mT, rtol=1e-12, atol=0)
    assert (torch.linalg.eigvalsh(cov[::50]) > 0).all()


# --- invariants --------------------------------------------------------------------------------
def test_known_controls_track_the_state():
    """Exact measurements + known forces + the true model: the error is ~the tiny Q."""
    rng = np.random.default_rng(12)
    x, f, meas, age, received = simulate(rng, 6, 800, 0.1, 0.3, known_control=True)
    got, cov = run(UKFEstimator("known"), meas, age, received)
    assert np.abs(got.numpy() - x).max() < 1e-5
    assert torch.isfinite(cov).all() and (torch.linalg.eigvalsh(cov) > 0).all()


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


def test_params_reach_the_filter():
    heavy = CartpoleParams(mass_pole=2.0)
    assert UKFEstimator(params=heavy).params == heavy
    assert UKFEstimator(params={"mass_pole": 2.0, "dt": 0.01}).params == heavy  # an env block
    state = torch.tensor([[0.3, -0.2, 1.0]], dtype=torch.float64)
    push = torch.tensor([[10.0]], dtype=torch.float64)
    moved = UKFEstimator(params=heavy).model(state, push)
    assert not torch.allclose(moved, UKFEstimator().model(state, push))


def test_bad_inputs():
    with pytest.raises(ValueError, match="control_model"):
        UKFEstimator("noise")
    with pytest.raises(ValueError, match="integrator"):
        UKFEstimator(params={"integrator": "rk4"})
    with pytest.raises(ValueError, match="meas_var"):
        UKFEstimator(meas_var=-1.0)
    with pytest.raises(ValueError, match="unknown CartpoleParams field"):
        UKFEstimator(params={"length": 1.0})
    rng = np.random.default_rng(0)
    x, f, meas, age, received = simulate(rng, 2, 20, 0.3, 0.5, known_control=False)
    age[7, 1, 0] = -2.0
    for driver in (run, drive_sequence):
        with pytest.raises(ValueError, match=r"age must be >= 0 slots; got -2\.0"):
            driver(UKFEstimator("held"), meas, age, received)


def test_a_system_configs_env_block_builds_the_filter():
    from pathlib import Path

    from omegaconf import OmegaConf

    conf = OmegaConf.load(Path(__file__).parents[1] / "conf/system/cartpole.yaml")
    est = UKFEstimator("held", params=OmegaConf.to_container(conf.env))
    assert est.params == CartpoleParams()


def test_ukf_prediction_with_a_zero_centre_weight_matches_filterpy():
    # alpha = 1, beta = 0, kappa = 0: lambda = 0 and Wc[0] = 0 (the centre point leaves the
    # covariance); the fast prediction against filterpy's unscented transform, row by row
    est = UKFEstimator("held", alpha=1.0, beta=0.0, kappa=0.0)
    points = FilterpyPoints(3, alpha=1.0, beta=0.0, kappa=0.0)
    assert points.Wc[0] == 0.0
    k = 8
    mean, cov, force = random_ukf_inputs(k)
    got_m, got_p = est.predict(mean, cov, force[:, None])
    for i in range(k):
        sigmas = torch.as_tensor(points.sigma_points(mean[i].numpy(), cov[i].numpy()))
        moved = est.model(sigmas[None], force[i].view(1, 1, 1))[0].numpy()
        want_m, want_p = filterpy_transform(moved, points.Wm, points.Wc, est.Q.numpy())
        torch.testing.assert_close(got_m[i], torch.as_tensor(want_m), rtol=0, atol=1e-12)
        torch.testing.assert_close(got_p[i], torch.as_tensor(want_p), rtol=0, atol=1e-12)
