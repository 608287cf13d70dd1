"""The generic UKFEstimator (a UKF for a model given as a torch callable) against filterpy's
UnscentedKalmanFilter step by step, on gymnasium's Pendulum-v1 and its model."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence, infinite_buffer_reference, simulate_network
from filterpy.kalman import MerweScaledSigmaPoints as FilterpyPoints
from filterpy.kalman import UnscentedKalmanFilter

from laa_rl.estimators import UKFEstimator
from laa_rl.systems.pendulum import pendulum_step

DT = 0.05


def test_the_pendulum_model_is_gymnasiums_step():
    env = gym.make("Pendulum-v1").unwrapped
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(200):
        u = rng.uniform(-3, 3, 1)  # beyond the torque bound too: the model clips as gym does
        want, *_ = env.step(u.astype(np.float32))
        got = pendulum_step(torch.tensor(obs, dtype=torch.float64), torch.tensor(u), DT)
        assert np.allclose(got.numpy(), want, atol=1e-5)
        obs = want


def pendulum_inputs(rng, n_slots: int, p: float, q: float, known_control: bool = False):
    """One env: gymnasium's trajectory under random torques, what the network delivers of it
    (held control: the packet carries y(s) = [obs(s), u(s - 1)]; known control: y~(t) =
    [obs(s), u(t - 1)], control age 0), the ages and the torque applied from k - 1 to k."""
    env = gym.make("Pendulum-v1").unwrapped
    obs, _ = env.reset(seed=int(rng.integers(1000)))
    states, torques = [obs.astype(np.float64)], rng.uniform(-2, 2, n_slots)
    for u in torques:
        obs, *_ = env.step(np.array([u], dtype=np.float32))
        states.append(obs.astype(np.float64))
    states = np.stack(states)  # [T + 1, 3]
    u_prev = np.concatenate([[0.0], torques])  # u(t - 1), 0 at t = 0
    received, stamp = simulate_network(rng, 1, n_slots, p, q)
    stamp = stamp[:, 0]
    slots = np.arange(n_slots + 1)
    control = u_prev[slots] if known_control else u_prev[stamp]
    meas = np.concatenate([states[stamp], control[:, None]], -1)[:, None]
    age_s = (slots - stamp).astype(float)
    age = np.stack([age_s, 0 * age_s if known_control else age_s], -1)[:, None]
    return meas, age, received, u_prev


def control_response() -> np.ndarray:
    """b of a unit torque at rest (theta = 0), by hand: theta_dot' = 3 dt u, theta' = dt
    theta_dot', so (cos, sin, theta_dot) moves by (0, sin(3 dt^2), 3 dt) per unit torque."""
    return np.array([0.0, np.sin(3 * DT**2), 3 * DT])


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize(
    ("p", "q", "control_model"), [(0.1, 0.3, "held"), (0.3, 0.5, "held"), (0.2, 0.4, "known")]
)
def test_matches_filterpy_step_by_step(p, q, control_model, path):
    rng = np.random.default_rng(5)
    known = control_model == "known"
    meas, age, received, u_step = pendulum_inputs(rng, 400, p, q, known)
    assert received.sum() > 30 and age[:, 0, 0].max() > 8
    process_var, control_var = 1e-6, 8.0 / 3.0
    est = UKFEstimator(
        control_model,
        transition=pendulum_step,
        target_dim=3,
        measurement_dim=4,
        dt=DT,
        process_var=process_var,
        control_var=control_var,
        linearize_at=[1.0, 0.0, 0.0],
    )
    if path == "stepped":
        got, _ = drive(est, meas, age, received, cov=True)
    else:
        got = drive_sequence(est, meas, age, received)
    b = control_response()
    q_matrix = process_var * np.eye(3) + (0 if known else control_var) * np.outer(b, b)
    assert np.allclose(est.Q.numpy(), q_matrix, atol=1e-15)

    def fx(s, dt, u):
        return pendulum_step(torch.tensor(s), torch.tensor([u], dtype=torch.float64), dt).numpy()

    points = FilterpyPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(3, 3, DT, hx=lambda s: s, fx=fx, points=points)
    ukf.Q, ukf.R = q_matrix, 1e-9 * np.eye(3)

    def draw_sigmas(filt):  # the update's sigma points come from the prior at the stamp
        filt.sigmas_f = points.sigma_points(filt.x, filt.P)

    ref, _, _ = infinite_buffer_reference(
        ukf,
        meas[:, 0],
        age[:, 0],
        received[:, 0],
        np.arange(len(received)) == 0,
        dim=3,
        meas_var=1e-9,
        control=lambda k, held: u_step[k] if known else float(held[0]),
        before_update=draw_sigmas,
    )
    assert np.abs(got[:, 0].numpy() - ref).max() < 1e-9


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="control_model='noise' is not one of"):
        UKFEstimator("noise", transition=pendulum_step, target_dim=3)
    with pytest.raises(ValueError, match="linearize_at"):
        UKFEstimator(
            "held", transition=pendulum_step, target_dim=3, control_var=1.0, linearize_at=[1.0]
        )
    with pytest.raises(ValueError, match="transition=3 must be a callable"):
        UKFEstimator(transition=3, target_dim=3)
    with pytest.raises(ValueError, match="transition needs target_dim"):
        UKFEstimator(transition=pendulum_step)
    with pytest.raises(ValueError, match="give one of transition, model or params"):
        UKFEstimator(transition=pendulum_step, target_dim=3, params={"dt": 0.02})
    with pytest.raises(ValueError, match=r"process_var as a matrix must be \[3, 3\]"):
        UKFEstimator(transition=pendulum_step, target_dim=3, process_var=[[1.0]])
    with pytest.raises(ValueError, match="target_dim=2 differs from the model's 3"):
        UKFEstimator(target_dim=2)  # the cartpole's state has 3 components


def test_the_pendulum_config_scores_against_its_held_torque_ukf():
    """conf/system/pendulum.yaml's ukf_held entry, completed by the framework."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from laa_rl.baselines import baseline_label, baseline_names, make_baseline

    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(str(conf), version_base="1.3"):
        cfg = compose("config", ["system=pendulum"])
    entries = baseline_names(cfg)
    assert [baseline_label(e) for e in entries] == ["hold", "ukf_held"]
    system = dict(cfg.system)
    est = make_baseline(entries[1], system, (4, 3), "age", "estimate_ukf_held_age")
    assert isinstance(est, UKFEstimator) and est.control_model == "held"
    assert (est.target_dim, est.measurement_dim, est.out_key) == (3, 4, "estimate_ukf_held_age")
    b = control_response()
    want = 1e-6 * np.eye(3) + 8.0 / 3.0 * np.outer(b, b)
    assert np.allclose(est.Q.numpy(), want, atol=1e-15)
    with initialize_config_dir(str(conf), version_base="1.3"):
        known = compose("config", ["system=pendulum", "age.known_control=true"])
    entries = baseline_names(known)
    assert [baseline_label(e) for e in entries] == ["hold", "ukf_known"]
    est = make_baseline(entries[1], dict(known.system), (4, 3), "age", "estimate_ukf_known")
    assert est.control_model == "known" and np.allclose(est.Q.numpy(), 1e-6 * np.eye(3))
