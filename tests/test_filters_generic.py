"""The generic filters on a model defined here (a constant-velocity cart), against filterpy
step by step; both filters on custom (nested) keys; their docstring examples.

The model, the network (``_driver.simulate_network``, FCFS Geo/Geo/1) and the reference
(filterpy's ``KalmanFilter`` / ``UnscentedKalmanFilter`` inside the infinite-buffer loop of
``_driver.infinite_buffer_reference``) are written here independently of ``laa_rl``.
"""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence, infinite_buffer_reference, simulate_network
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from tensordict import TensorDict

import laa_rl.estimators.kalman
import laa_rl.estimators.ukf
from laa_rl.estimators import KalmanFilterEstimator, UKFEstimator

DT, ACCEL_VAR = 0.5, 0.04
F = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[DT**2 / 2], [DT]])
Q = ACCEL_VAR * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])  # white acceleration


def move(x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """The same cart as a torch transition ``f(x, u, dt)`` (position, velocity; u: accel.),
    with a drag on the velocity so the UKF's model is not linear."""
    p, v = x[..., 0], x[..., 1]
    a = u[..., 0] - 0.1 * v * v.abs()
    return torch.stack([p + dt * v + dt**2 / 2 * a, v + dt * a], -1)


def np_move(x: np.ndarray, u: float, dt: float) -> np.ndarray:
    a = u - 0.1 * x[1] * abs(x[1])
    return np.array([x[0] + dt * x[1] + dt**2 / 2 * a, x[1] + dt * a])


def cart_inputs(rng, n_slots: int, p: float, q: float, known: bool, step=None):
    """One env: a trajectory under random accelerations, the packets and ages the network
    gives it, and the control applied from k - 1 to k (``u_step``)."""
    step = step or (lambda x, u: F @ x + B[:, 0] * u)
    u = rng.uniform(-1, 1, n_slots)
    x = [np.array([0.0, 0.5])]
    for k in range(n_slots):
        x.append(step(x[-1], u[k]) + rng.multivariate_normal(np.zeros(2), Q))
    x = np.stack(x)
    u_step = np.concatenate([[0.0], u])
    received, stamp = simulate_network(rng, 1, n_slots, p, q)
    stamp = stamp[:, 0]
    slots = np.arange(n_slots + 1)
    control = u_step[slots] if known else u_step[stamp]
    meas = np.concatenate([x[stamp], control[:, None]], -1)[:, None]
    age_s = (slots - stamp).astype(float)
    age = np.stack([age_s, 0 * age_s if known else age_s], -1)[:, None]
    return meas, age, received, u_step


def reference(filt, meas, age, received, u_step, control_model, **kw):
    """filterpy's ``KalmanFilter.predict`` takes ``u`` as an array ``[1]``, the UKF's ``fx``
    (here) a float."""
    wrap = np.atleast_1d if isinstance(filt, KalmanFilter) else float

    def control(k, held):
        if control_model == "known":
            return wrap(u_step[k])
        return wrap(float(held[0]) if control_model == "held" else 0.0)

    n = len(received)
    return infinite_buffer_reference(
        filt,
        meas[:, 0],
        age[:, 0],
        received[:, 0],
        np.arange(n) == 0,
        dim=2,
        meas_var=1e-9,
        control=control,
        **kw,
    )[0]


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("control_model", ["known", "held", "noise"])
def test_a_users_linear_model_equals_filterpy(control_model, path):
    rng = np.random.default_rng(3)
    meas, age, received, u_step = cart_inputs(rng, 300, 0.2, 0.35, control_model == "known")
    assert received.sum() > 30 and age[:, 0, 0].max() > 6
    est = KalmanFilterEstimator(control_model, F=F, B=B, Q=Q, control_var=1 / 3)
    driver = drive if path == "stepped" else drive_sequence
    got = driver(est, meas, age, received)[:, 0].numpy()
    kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=1)
    kf.F, kf.B, kf.H, kf.R = F, B, np.eye(2), 1e-9 * np.eye(2)
    kf.Q = Q + (1 / 3 * B @ B.T if control_model == "noise" else 0)
    want = reference(kf, meas, age, received, u_step, control_model)
    assert np.abs(got - want).max() < 1e-9


@pytest.mark.parametrize("path", ["stepped", "sequence"])
@pytest.mark.parametrize("control_model", ["known", "held"])
def test_a_users_nonlinear_model_equals_filterpy(control_model, path):
    rng = np.random.default_rng(4)
    known = control_model == "known"
    meas, age, received, u_step = cart_inputs(
        rng, 300, 0.2, 0.35, known, step=lambda x, u: np_move(x, u, DT)
    )
    est = UKFEstimator(
        control_model, transition=move, target_dim=2, dt=DT, process_var=Q, control_var=0.5
    )
    driver = drive if path == "stepped" else drive_sequence
    got = driver(est, meas, age, received)[:, 0].numpy()
    # held: Q + control_var b b^T, b the response to a unit acceleration at rest (by hand)
    b = B[:, 0]
    q_matrix = Q + (0 if known else 0.5 * np.outer(b, b))
    np.testing.assert_allclose(est.Q.numpy(), q_matrix, rtol=1e-12, atol=1e-15)
    points = MerweScaledSigmaPoints(2, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(
        2, 2, DT, hx=lambda s: s, fx=lambda s, dt, u: np_move(s, u, dt), points=points
    )
    ukf.Q, ukf.R = q_matrix, 1e-9 * np.eye(2)

    def draw_sigmas(filt):  # the update's sigma points come from the prior at the stamp
        filt.sigmas_f = points.sigma_points(filt.x, filt.P)

    want = reference(ukf, meas, age, received, u_step, control_model, before_update=draw_sigmas)
    assert np.abs(got - want).max() < 1e-8


NESTED = {
    "measurement_key": ("net", "y"),
    "age_key": ("net", "age"),
    "received_key": ("flags", "got"),
    "is_init_key": ("flags", "first"),
    "out_key": ("est", "x"),
}


def nested(td: TensorDict) -> TensorDict:
    """The default-keyed inputs of ``td`` under the nested keys of :data:`NESTED`."""
    out = TensorDict({}, td.batch_size)
    for name, key in (
        ("received_measurement", "measurement_key"),
        ("age", "age_key"),
        ("received", "received_key"),
        ("is_init", "is_init_key"),
    ):
        out.set(NESTED[key], td[name])
    return out


@pytest.mark.parametrize(
    "make",
    [
        lambda **kw: KalmanFilterEstimator("held", F=F, B=B, Q=Q, **kw),
        lambda **kw: UKFEstimator("held", transition=move, target_dim=2, dt=DT, **kw),
        lambda **kw: UKFEstimator("held", **kw),  # the cartpole
    ],
    ids=["kf", "ukf", "cartpole_ukf"],
)
def test_both_filters_read_and_write_custom_nested_keys(make):
    rng = np.random.default_rng(5)
    plain = make()
    m = plain.measurement_dim
    n_slots, n_env = 40, 3
    received, stamp = simulate_network(rng, n_env, n_slots - 1, 0.3, 0.5)
    meas = rng.normal(0, 0.1, (n_slots, n_env, m))
    age_s = (np.arange(n_slots)[:, None] - stamp).astype(float)
    td = TensorDict(
        {
            "received_measurement": torch.as_tensor(meas).transpose(0, 1),
            "age": torch.as_tensor(np.stack([age_s, age_s], -1)).transpose(0, 1),
            "received": torch.as_tensor(received).T[..., None],
            "is_init": torch.as_tensor(np.arange(n_slots) == 0).expand(n_env, -1)[..., None],
        },
        [n_env, n_slots],
    )
    want = plain.filter_sequence(td.clone())["estimate"]
    custom = make(**NESTED)
    assert set(custom.in_keys[:4]) == {NESTED[k] for k in NESTED if k != "out_key"}
    got = custom.filter_sequence(nested(td))[NESTED["out_key"]]
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # slot by slot, the state under the nested out key's prefix
    stepped, state = make(**NESTED), None
    for t in range(n_slots):
        slot = nested(td[:, t])
        if state is not None:
            slot.update(state)
        slot = stepped(slot)
        assert ("next", "est", "x_mean") in slot.keys(True)
        state = slot["next"]
        torch.testing.assert_close(slot[NESTED["out_key"]], want[:, t], rtol=0, atol=1e-9)


def test_a_systems_model_completes_a_filter_target():
    """A system's ``model:`` as one ``_target_`` object, or as a mapping of the filter's
    arguments (a ``transition`` instantiated), completes ``{_target_: UKFEstimator}``."""
    from laa_rl.baselines import make_baseline
    from laa_rl.estimators.filtering.cartpole_unscented import CartpoleModel

    entry = {"_target_": "laa_rl.estimators.UKFEstimator", "_partial_": True}
    target = "laa_rl.estimators.filtering.cartpole_unscented.CartpoleModel"
    system = {
        "_target_": "x.Y",
        "model": {
            "_target_": target,
            "params": {"_target_": "laa_rl.systems.CartpoleParams", "mass_pole": 2.0},
        },
    }
    est = make_baseline({**entry, "control_model": "held"}, system, (4, 3), "age", "e")
    assert isinstance(est.model, CartpoleModel) and est.model.params.mass_pole == 2.0
    system = {
        "_target_": "x.Y",
        "model": {
            "transition": {"_target_": f"{__name__}.move", "_partial_": True},
            "dt": DT,
            "process_var": 0.5,
        },
    }
    est = make_baseline({**entry, "control_model": "known"}, system, (3, 2), "noisy_age", "e")
    assert (est.target_dim, est.measurement_dim, est.age_key) == (2, 3, "noisy_age")
    torch.testing.assert_close(est.Q, 0.5 * torch.eye(2, dtype=torch.float64))
    step = est.model(torch.tensor([[1.0, 2.0]], dtype=torch.float64), torch.zeros(1, 1))
    torch.testing.assert_close(
        step, move(torch.tensor([[1.0, 2.0]]), torch.zeros(1, 1), DT).double()
    )


@pytest.mark.parametrize("module", [laa_rl.estimators.kalman, laa_rl.estimators.ukf])
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
