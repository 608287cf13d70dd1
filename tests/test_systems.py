"""Tests of the dynamic systems against independent truths: eq. 7 by hand (numpy),
gymnasium's own CartPoleEnv, energy conservation, TorchRL's spec checker."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv as GymCartPole
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy, check_env_specs

from laa_rl.systems import CartpoleEnv, CartpoleParams, LinearVehicleEnv, LinearVehicleParams
from laa_rl.systems.cartpole import (
    cartpole_accelerations,
    cartpole_energy,
    cartpole_integrate,
    cartpole_step,
)
from laa_rl.systems.linear_vehicle import (
    apply_limits,
    linear_vehicle_step,
    process_noise_cov,
    transition_matrices,
)

F64 = torch.float64
ENVS = [LinearVehicleEnv, CartpoleEnv]


def hand_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 7 of the paper, typed in by hand."""
    f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    b = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]], dtype=float)
    return f, b


def gym_cartpole(integrator: str) -> GymCartPole:
    """gymnasium's CartPoleEnv with the paper's parameters."""
    env = GymCartPole()
    env.length, env.masscart, env.masspole = 1.0, 5.0, 1.0
    env.tau, env.force_mag = 0.01, 10.0
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length
    env.kinematics_integrator = integrator
    env.reset(seed=0)
    return env


def gym_next(env: GymCartPole, state: np.ndarray, action: int) -> np.ndarray:
    env.state = np.array(state, dtype=np.float64)
    env.steps_beyond_terminated = None  # its termination is irrelevant here
    env.step(int(action))
    return np.array(env.state, dtype=np.float64)


def set_state(env, state: torch.Tensor) -> TensorDict:
    td = TensorDict({"state": state}, batch_size=env.batch_size)
    return env.reset(td, set_state=True)


# --- specs -----------------------------------------------------------------------------
@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize("batch_size", [(), (8,), (2, 3)])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_check_env_specs(cls, batch_size, dtype):
    env = cls(batch_size, dtype=dtype, seed=0)
    check_env_specs(env)
    td = env.rollout(4, RandomPolicy(env.action_spec))
    assert td.batch_size == (*batch_size, 4)
    assert td["next", "measurement"].shape == (*batch_size, 4, env.measurement_dim)
    assert td["next", "measurement"].dtype == dtype
    assert not td["next", "done"].any() and not td["next", "terminated"].any()
    assert (td["next", "reward"] == 0).all()


def test_attributes_and_action_specs():
    lin, cart = LinearVehicleEnv([3]), CartpoleEnv([3])
    assert (lin.measurement_dim, lin.target_dim, lin.control_dim, lin.dt) == (6, 4, 2, 0.1)
    assert (cart.measurement_dim, cart.target_dim, cart.control_dim, cart.dt) == (4, 3, 1, 0.01)
    assert lin.action_spec.shape == (3, 2)
    assert (lin.action_spec.space.low == -3).all() and (lin.action_spec.space.high == 3).all()
    assert cart.action_spec.shape == (3,) and cart.action_spec.space.n == 2
    assert cart.action_spec.dtype == torch.int64


def test_measurement_carries_previous_control():
    env = LinearVehicleEnv([4], dtype=F64, seed=1)
    td = env.reset()
    assert (td["measurement"][:, 4:] == 0).all()
    torch.testing.assert_close(td["measurement"][:, :4], td["state"])
    action = torch.tensor([[1.0, -2.0], [3.0, 0.0], [5.0, -7.0], [0.0, 0.0]], dtype=F64)
    out = env.step(td.set("action", action))["next"]
    torch.testing.assert_close(out["measurement"][:, 4:], action.clamp(-3, 3))
    torch.testing.assert_close(out["measurement"][:, :4], out["state"])

    env = CartpoleEnv([4], dtype=F64, seed=1)
    td = env.reset()
    assert (td["measurement"][:, 3] == 0).all()
    out = env.step(td.set("action", torch.tensor([0, 1, 1, 0])))["next"]
    torch.testing.assert_close(
        out["measurement"][:, 3], torch.tensor([-10.0, 10, 10, -10], dtype=F64)
    )
    torch.testing.assert_close(out["measurement"][:, :3], out["state"][:, [2, 3, 1]])


def test_initial_state_distributions():
    lin = LinearVehicleEnv([4096], dtype=F64, seed=0).reset()["state"]
    assert lin[:, :2].abs().max() <= 1000 and lin[:, 2:].abs().max() <= 10
    assert lin[:, :2].abs().max() > 990 and lin[:, 2:].abs().max() > 9.9  # whole box
    cart = CartpoleEnv([4096], dtype=F64, seed=0).reset()["state"]
    assert cart.abs().max() <= 0.05 and cart.abs().max() > 0.049
    torch.testing.assert_close(
        cart.std(0), torch.full((4,), 0.1 / 12**0.5, dtype=F64), rtol=0.05, atol=0
    )


# --- batching: partial resets, partial steps, seeding ------------------------------------
@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize("only_reset_key", [False, True])
def test_partial_reset_touches_only_reset_envs(cls, only_reset_key):
    kwargs = {"noise_var": 0.0} if cls is LinearVehicleEnv else {}
    env = cls([6], seed=3, dtype=F64, **kwargs)
    policy = RandomPolicy(env.action_spec)
    torch.manual_seed(0)  # the random pushes: unseeded, the cartpole could stay in +-0.05
    td = env.reset()
    for _ in range(5):
        td = env.step(policy(td))["next"]
    before = td.select("state", "measurement").clone()
    mask = torch.tensor([True, False, True, False, False, True])
    if only_reset_key:
        # as step_and_maybe_reset's _reset sees it: the env keeps the other envs' state
        # (TorchRL pads the *returned* entries of the other envs, so look at the next step)
        env.reset(TensorDict({"_reset": mask[:, None]}, batch_size=[6]))
    else:
        after = env.reset(before.clone().set("_reset", mask[:, None]))
        for key in ("state", "measurement"):
            assert (after[key][~mask] == before[key][~mask]).all()
            assert (after[key][mask] != before[key][mask]).all(-1).all()
        assert (after["measurement"][mask, env.target_dim :] == 0).all()
        if cls is CartpoleEnv:  # redrawn from gym's initial distribution
            assert after["state"][mask].abs().max() <= 0.05 < before["state"][mask].abs().max()
    action = env.action_spec.zero()
    nxt = env.step(TensorDict({"action": action}, batch_size=[6]))["next"]["state"]
    if cls is LinearVehicleEnv:
        expected = linear_vehicle_step(before["state"], action)
    else:
        expected = cartpole_step(before["state"], torch.full((6,), -10.0, dtype=F64))
    assert (nxt[~mask] == expected[~mask]).all()
    assert (nxt[mask] != expected[mask]).all(-1).all()


@pytest.mark.parametrize("cls", ENVS)
def test_partial_step(cls):
    env = cls([4], seed=0)
    td = env.reset()
    td = RandomPolicy(env.action_spec)(td)
    td["_step"] = torch.tensor([True, False, True, False])
    nxt = env.step(td)["next"]
    assert (nxt["state"][[1, 3]] == td["state"][[1, 3]]).all()
    assert (nxt["measurement"][[1, 3]] == td["measurement"][[1, 3]]).all()
    assert (nxt["state"][[0, 2]] != td["state"][[0, 2]]).any(-1).all()


@pytest.mark.parametrize("cls", ENVS)
def test_seeding(cls):
    def rollout(seed):
        env = cls([5], seed=seed)
        torch.manual_seed(123)  # the RandomPolicy draws from torch's global generator
        return env.rollout(30, RandomPolicy(env.action_spec))["next", "state"]

    assert torch.equal(rollout(7), rollout(7))
    assert not torch.allclose(rollout(7), rollout(8))
    env = cls([5], seed=7)
    first = env.reset()["state"]
    env.set_seed(7)
    assert torch.equal(env.reset()["state"], first)


# --- linear vehicle: eq. 7 ------------------------------------------------------------------
def test_model_functions_match_eq7():
    f_hand, b_hand = hand_matrices(0.1)
    f, b = transition_matrices(0.1, dtype=F64)
    np.testing.assert_array_equal(f.numpy(), f_hand)
    np.testing.assert_allclose(b.numpy(), b_hand, rtol=1e-15)
    np.testing.assert_array_equal(process_noise_cov(0.2, dtype=F64).numpy(), 0.2 * np.eye(4))
    f3, b3 = transition_matrices(torch.tensor([0.1, 0.2, 0.5], dtype=F64))
    assert f3.shape == (3, 4, 4) and b3.shape == (3, 4, 2) and f3.dtype == F64
    np.testing.assert_allclose(b3[2].numpy(), hand_matrices(0.5)[1], rtol=1e-15)
    assert process_noise_cov(torch.tensor([0.1, 0.2])).shape == (2, 4, 4)


def test_linear_dynamics_equal_eq7_without_noise():
    n = 64
    env = LinearVehicleEnv([n], dtype=F64, seed=0, noise_var=0.0)
    gen = torch.Generator().manual_seed(0)
    state = torch.cat(
        (
            torch.rand(n, 2, generator=gen, dtype=F64) * 1800 - 900,
            torch.rand(n, 2, generator=gen, dtype=F64) * 18 - 9,
        ),
        -1,
    )
    td = set_state(env, state)
    f_hand, b_hand = hand_matrices(0.1)
    x = state.numpy()
    for _ in range(3):
        u = torch.rand(n, 2, generator=gen, dtype=F64) * 2 - 1  # keeps |v| < 10 here
        td = env.step(td.set("action", u))["next"]
        x = x @ f_hand.T + u.numpy() @ b_hand.T
        np.testing.assert_allclose(td["state"].numpy(), x, rtol=1e-13, atol=1e-11)


def test_linear_noise_statistics():
    """w ~ N(0, 0.2 I): per-component variance, zero mean, no correlation."""
    n = 8192
    env = LinearVehicleEnv([n], dtype=F64, seed=5)
    state = torch.zeros(n, 4, dtype=F64)
    td = set_state(env, state)
    f_hand, b_hand = hand_matrices(0.1)
    u = torch.full((n, 2), 1.5, dtype=F64)
    residuals = []
    for _ in range(2):
        x = td["state"].numpy()
        td = env.step(td.set("action", u))["next"]
        residuals.append(td["state"].numpy() - (x @ f_hand.T + u.numpy() @ b_hand.T))
    w = np.concatenate(residuals)  # 16384 samples, well inside the box
    cov = np.cov(w.T)
    # std error of a variance estimate: 0.2 * sqrt(2 / 16384) = 0.0022 -> 0.011 is 5 sigma;
    # 0.04 (std taken for variance) or 0.2**0.5 (variance taken for std) fail
    np.testing.assert_allclose(np.diag(cov), 0.2, atol=0.011)
    np.testing.assert_allclose(cov[~np.eye(4, dtype=bool)], 0.0, atol=0.011)
    np.testing.assert_allclose(w.mean(0), 0.0, atol=0.02)  # 5 sigma = 0.017
    kurtosis = ((w - w.mean(0)) ** 4).mean(0) / np.diag(cov) ** 2
    np.testing.assert_allclose(kurtosis, 3.0, atol=0.3)  # Gaussian, not uniform (1.8)


def test_boundary_rule():
    state = torch.tensor(
        [
            [999.95, -999.95, 10.0, -10.0],  # both axes driving out of the box
            [1000.0, 0.0, -5.0, 9.95],  # at the wall driving back in; v_y saturates
            [1000.3, -1000.2, -0.2, 0.3],  # outside but already moving inward
        ],
        dtype=F64,
    )
    u = torch.tensor([[3.0, -3.0], [0.0, 3.0], [0.0, 0.0]], dtype=F64)
    nxt = linear_vehicle_step(state, u, dt=0.1)
    expected = torch.tensor(
        [
            [1000.0, -1000.0, 0.0, 0.0],
            [999.5, 0.0 + 0.995 + 0.015, -5.0, 10.0],
            [1000.0, -1000.0, -0.2, 0.3],
        ],
        dtype=F64,
    )
    torch.testing.assert_close(nxt, expected)
    torch.testing.assert_close(
        apply_limits(state),
        torch.tensor(
            [
                [999.95, -999.95, 10.0, -10.0],
                [1000.0, 0.0, -5.0, 9.95],
                [1000.0, -1000.0, -0.2, 0.3],
            ],
            dtype=F64,
        ),
    )
    # the env applies the same rule, noise included: a long noisy rollout from the walls
    env = LinearVehicleEnv([256], dtype=F64, seed=0, noise_var=4.0)
    td = set_state(env, torch.tensor([999.0, -999.0, 9.0, -9.0], dtype=F64).expand(256, 4))
    rollout = env.rollout(200, RandomPolicy(env.action_spec), tensordict=td, auto_reset=False)
    s = rollout["next", "state"]
    assert s[..., :2].abs().max() <= 1000 and s[..., 2:].abs().max() <= 10
    assert (s[..., 0] == 1000).any() and (s[..., 2].abs() == 10).any()
    assert env.observation_spec["state"].is_in(s[:, -1])
    at_wall = s[..., :2].abs() == 1000
    outward = s[..., 2:] * torch.sign(s[..., :2]) > 0
    assert not (at_wall & outward).any()


def test_linear_step_broadcasts_and_keeps_dtype():
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(3, 9, 4, generator=gen, dtype=F64)
    accel = torch.randn(3, 1, 2, generator=gen, dtype=F64)
    out = linear_vehicle_step(state, accel)
    assert out.shape == (3, 9, 4) and out.dtype == F64
    torch.testing.assert_close(out[1, 4], linear_vehicle_step(state[1, 4], accel[1, 0]))


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_component_step_equals_the_state_step(integrator):
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(7, 50, 4, generator=gen, dtype=torch.float64) * 4  # some clamp at 10
    force = torch.randn(7, 50, generator=gen, dtype=torch.float64) * 10
    params = CartpoleParams(integrator=integrator)
    want = cartpole_step(state, force, params)
    comps = state.permute(2, 0, 1)  # component-major, as the UKF's sequence path holds them
    accelerations = cartpole_accelerations(comps[2], comps[3], force, params)
    x_dot, theta, theta_dot = cartpole_integrate(
        comps[1], comps[2], comps[3], *accelerations, params
    )
    assert float(want[..., 1].abs().max()) == 10.0
    torch.testing.assert_close(torch.stack([x_dot, theta, theta_dot], -1), want[..., 1:])


# --- cartpole: gymnasium -----------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_cartpole_matches_gymnasium_one_step(integrator):
    n = 200
    rng = np.random.default_rng(0)
    states = np.column_stack(
        (
            rng.uniform(-50, 50, n),
            rng.uniform(-8, 8, n),  # away from the 10 m/s clamp: gym clips nothing
            rng.uniform(-20, 20, n),
            rng.uniform(-15, 15, n),
        )
    )
    actions = rng.integers(0, 2, n)
    gym = gym_cartpole(integrator)
    expected = np.stack([gym_next(gym, s, a) for s, a in zip(states, actions, strict=True)])
    assert np.abs(expected[:, 1]).max() < 10

    env = CartpoleEnv([n], dtype=F64, integrator=integrator, seed=0)
    td = set_state(env, torch.tensor(states))
    out = env.step(td.set("action", torch.tensor(actions)))["next"]
    np.testing.assert_allclose(out["state"].numpy(), expected, rtol=1e-12, atol=1e-12)
    forces = torch.where(torch.tensor(actions) == 1, 10.0, -10.0).to(F64)
    model = cartpole_step(torch.tensor(states), forces, CartpoleParams(integrator=integrator))
    np.testing.assert_allclose(model.numpy(), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_cartpole_matches_gymnasium_trajectory(integrator):
    n, steps = 8, 300
    rng = np.random.default_rng(1)
    actions = rng.integers(0, 2, (steps, n))
    env = CartpoleEnv([n], dtype=F64, integrator=integrator, seed=2)
    td = env.reset()
    start = td["state"].numpy().copy()
    gyms = [gym_cartpole(integrator) for _ in range(n)]
    gym_states = start.copy()
    for t in range(steps):
        td = env.step(td.set("action", torch.tensor(actions[t])))["next"]
        gym_states = np.stack(
            [gym_next(g, s, a) for g, s, a in zip(gyms, gym_states, actions[t], strict=True)]
        )
        np.testing.assert_allclose(td["state"].numpy(), gym_states, rtol=1e-9, atol=1e-9)
    assert np.abs(gym_states[:, 2]).max() > 0.5  # the pole has fallen: non-trivial dynamics


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_cartpole_velocity_clamp(integrator):
    state = np.array([[0.3, 9.995, 0.2, -0.4], [0.0, -9.999, -0.1, 0.3]])
    actions = np.array([1, 0])
    gym = gym_cartpole(integrator)
    unclamped = np.stack([gym_next(gym, s, a) for s, a in zip(state, actions, strict=True)])
    assert unclamped[0, 1] > 10 and unclamped[1, 1] < -10
    env = CartpoleEnv([2], dtype=F64, integrator=integrator, seed=0)
    td = set_state(env, torch.tensor(state))
    out = env.step(td.set("action", torch.tensor(actions)))["next"]["state"].numpy()
    np.testing.assert_array_equal(out[:, 1], [10.0, -10.0])
    np.testing.assert_allclose(out[:, 2:], unclamped[:, 2:], rtol=1e-14)
    if integrator == "euler":  # x moves with the old velocity
        np.testing.assert_allclose(out[:, 0], unclamped[:, 0], rtol=1e-14)
    else:  # x moves with the clamped velocity
        np.testing.assert_allclose(out[:, 0], state[:, 0] + 0.01 * out[:, 1], rtol=1e-14)


def test_cartpole_step_broadcasts_and_keeps_dtype():
    gen = torch.Generator().manual_seed(0)
    sigma = torch.randn(3, 9, 4, generator=gen, dtype=F64)  # UKF sigma points [B, 2n+1, 4]
    force = torch.tensor([[10.0], [-10.0], [0.0]], dtype=torch.float32)
    out = cartpole_step(sigma, force)
    assert out.shape == (3, 9, 4) and out.dtype == F64
    torch.testing.assert_close(out[1, 4], cartpole_step(sigma[1, 4], -10.0))
    assert cartpole_step(sigma.float(), 10.0).dtype == torch.float32
    assert cartpole_step(sigma[0, 0], torch.tensor([1.0, 2.0])).shape == (2, 4)


def test_euler_spins_up_semi_implicit_does_not():
    """With F = 0 eq. 8 conserves energy: Euler gains it steadily, semi-implicit barely drifts."""
    state = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.5, 2.5, -1.0], [0, 0, 0.3, 0]], dtype=F64)
    energy0 = cartpole_energy(state)
    drift = {}
    for integrator in ("euler", "semi-implicit"):
        s, params = state, CartpoleParams(integrator=integrator, vel_limit=None)
        for _ in range(2000):
            s = cartpole_step(s, 0.0, params)
        drift[integrator] = cartpole_energy(s) - energy0
    assert (drift["euler"] > 5.0).all()  # measured +6.9 .. +7.7 J
    assert (drift["semi-implicit"].abs() < 0.6).all()  # measured -0.4 .. -0.1 J


# --- bad input -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("cls", "kwargs", "match"),
    [
        (LinearVehicleEnv, {"dt": 0.0}, "dt"),
        (LinearVehicleEnv, {"dt": -0.1}, "dt"),
        (LinearVehicleEnv, {"noise_var": -1.0}, "noise_var"),
        (LinearVehicleEnv, {"accel_max": 0.0}, "accel_max"),
        (LinearVehicleEnv, {"pos_limit": -5.0}, "pos_limit"),
        (LinearVehicleEnv, {"vel_limit": float("nan")}, "vel_limit"),
        (LinearVehicleEnv, {"init_pos_limit": 2000.0}, "init_pos_limit"),
        (LinearVehicleEnv, {"dtype": torch.int64}, "dtype"),
        (LinearVehicleEnv, {"batch_size": (0,)}, "batch_size"),
        (CartpoleEnv, {"dt": 0.0}, "dt"),
        (CartpoleEnv, {"mass_cart": 0.0}, "mass_cart"),
        (CartpoleEnv, {"mass_pole": -1.0}, "mass_pole"),
        (CartpoleEnv, {"half_length": 0.0}, "half_length"),
        (CartpoleEnv, {"force_mag": -10.0}, "force_mag"),
        (CartpoleEnv, {"vel_limit": 0.0}, "vel_limit"),
        (CartpoleEnv, {"gravity": float("inf")}, "gravity"),
        (CartpoleEnv, {"integrator": "rk4"}, "integrator"),
    ],
)
def test_bad_constructor_arguments(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


def test_bad_model_arguments():
    with pytest.raises(ValueError, match="integrator"):
        CartpoleParams(integrator="rk4")
    with pytest.raises(ValueError, match="dt"):
        transition_matrices(0.0)
    with pytest.raises(ValueError, match="noise_var"):
        process_noise_cov(-0.2)


def test_model_functions_are_differentiable():
    """The model functions work under autograd and torch.func (e.g. for an EKF): the
    Jacobian is eq. 7's F, and a step on a tensor that requires grad equals the plain one."""
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(4, generator=gen, dtype=F64) * torch.tensor([100.0, 100, 3, 3])
    accel = torch.tensor([1.0, -2.0], dtype=F64)
    jac = torch.func.jacrev(lambda x: linear_vehicle_step(x, accel))(state)
    np.testing.assert_allclose(jac.numpy(), hand_matrices(0.1)[0], rtol=1e-15)
    for integrator in ("euler", "semi-implicit"):
        params = CartpoleParams(integrator=integrator)
        plain = cartpole_step(state, 10.0, params)
        tracked = cartpole_step(state.clone().requires_grad_(), 10.0, params)
        torch.testing.assert_close(tracked.detach(), plain, rtol=0, atol=0)
        tracked.sum().backward()


# --- parameters ------------------------------------------------------------------------------
def test_params_hold_the_papers_values():
    """The defaults are the paper's (cartpole: l = 1 m, m_c = 5 kg, m_p = 1 kg, dt = 0.01 s;
    vehicle: dt = 0.1 s, w ~ N(0, 0.2 I), U[-3, 3]^2), typed in here independently."""
    cart = CartpoleParams()
    assert (cart.dt, cart.force_mag, cart.half_length, cart.mass_cart, cart.mass_pole) == (
        0.01,
        10.0,
        1.0,
        5.0,
        1.0,
    )
    assert (cart.gravity, cart.vel_limit, cart.integrator) == (9.8, 10.0, "euler")
    lin = LinearVehicleParams()
    assert (lin.dt, lin.noise_var, lin.accel_max, lin.pos_limit, lin.vel_limit) == (
        0.1,
        0.2,
        3.0,
        1000.0,
        10.0,
    )
    assert (lin.init_pos_high, lin.init_vel_high, lin.control_var) == (1000.0, 10.0, 3.0)
    assert CartpoleEnv([2]).params == cart and LinearVehicleEnv([2]).params == lin


def test_params_reach_the_env_and_the_model():
    heavy = CartpoleParams(mass_pole=2.0, integrator="semi-implicit")
    env = CartpoleEnv([3], dtype=F64, seed=0, mass_pole=2, integrator="semi-implicit")
    assert env.params == heavy and isinstance(env.params.mass_pole, float)
    td = env.reset()
    state = td["state"].clone()
    out = env.step(td.set("action", torch.tensor([0, 1, 1])))["next"]["state"]
    forces = torch.tensor([-10.0, 10.0, 10.0], dtype=F64)
    torch.testing.assert_close(out, cartpole_step(state, forces, heavy), rtol=0, atol=0)
    assert not torch.allclose(out, cartpole_step(state, forces))  # the default differs
    assert CartpoleEnv(params=heavy, dt=0.02).params == CartpoleParams(
        mass_pole=2.0, integrator="semi-implicit", dt=0.02
    )


def test_params_overrides_and_bad_fields():
    with pytest.raises(ValueError, match=r"unknown CartpoleParams field\(s\) \['length'\]"):
        CartpoleEnv(length=1.0)
    with pytest.raises(ValueError, match="unknown LinearVehicleParams"):
        LinearVehicleEnv(masscart=1.0)
    with pytest.raises(ValueError, match="params must be a CartpoleParams"):
        CartpoleEnv(params=LinearVehicleParams())
    assert CartpoleParams(vel_limit=float("inf")).vel_limit is None  # no clamp
    # the initial box follows the box unless given (the default is "the box", not 1000 m)
    assert LinearVehicleEnv(pos_limit=500.0).params.init_pos_high == 500.0
    with pytest.raises(ValueError, match="init_pos_limit"):
        LinearVehicleParams(pos_limit=float("inf"))  # an unbounded initial box
