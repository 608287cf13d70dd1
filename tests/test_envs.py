"""make_env: the full stack (system -> network -> age -> InitTracker) from a config."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from laa_rl import keys
from laa_rl.envs import derive_seeds, make_env

FIXED = {"mode": "fixed", "p": 0.1, "q": 0.3}
STACK_KEYS = [
    keys.SLOT,
    keys.DELIVERED,
    keys.DELIVERED_MEASUREMENT,
    keys.DELIVERED_STAMP,
    keys.RECEIVED,
    keys.RECEIVED_MEASUREMENT,
    keys.RECEIVED_STAMP,
    keys.AGE,
    keys.NOISY_AGE,
    keys.NOISY_AGE_OFFSET,
    keys.IS_INIT,
]


def td_equal(a: TensorDictBase, b: TensorDictBase) -> bool:
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    return keys_a == keys_b and all(torch.equal(a[k], b[k]) for k in keys_a)


class ZeroPolicy:
    """Zero controls (deterministic, so trajectories depend only on the env's seeds)."""

    def __init__(self, env) -> None:
        self.action = env.full_action_spec.zero()

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return td.update(self.action.clone())


@pytest.mark.parametrize("name", ["linear_vehicle", "cartpole"])
@pytest.mark.parametrize("known_control", [False, True])
def test_make_env_specs_and_keys(name, known_control):
    env = make_env({"name": name}, FIXED, {"known_control": known_control}, num_envs=3, seed=0)
    assert isinstance(env, TransformedEnv) and env.batch_size == (3,)
    check_env_specs(env)
    td = env.reset()
    for key in STACK_KEYS:
        assert key in td, key
    rollout = env.rollout(50)
    nxt = rollout["next"]
    target_dim = env.base_env.target_dim
    stamp = nxt[keys.RECEIVED_STAMP]
    if known_control:  # control group: current control, age 0
        control = nxt[keys.MEASUREMENT][..., target_dim:]
        assert torch.equal(nxt[keys.RECEIVED_MEASUREMENT][..., target_dim:], control)
        assert (nxt[keys.AGE][..., 1] == 0).all()
    else:
        assert torch.equal(stamp[..., 0], stamp[..., 1])
    assert torch.equal(nxt[keys.AGE], (nxt[keys.SLOT] - stamp).float())


def test_make_env_num_envs_one_is_batched():
    env = make_env({"name": "linear_vehicle"}, FIXED, num_envs=1, seed=0)
    assert env.batch_size == (1,)
    assert env.reset()[keys.AGE].shape == (1, 2)


def test_same_seed_same_trajectories_different_seed_differs():
    def run(seed):
        env = make_env({"name": "linear_vehicle"}, FIXED, num_envs=4, seed=seed)
        td = env.reset()
        return env.rollout(40, ZeroPolicy(env), tensordict=td)

    first = run(3)
    assert td_equal(first, run(3))
    other = run(4)
    assert not torch.equal(first["next", keys.MEASUREMENT], other["next", keys.MEASUREMENT])
    assert not torch.equal(first["next", keys.DELIVERED], other["next", keys.DELIVERED])
    assert not torch.equal(first["next", keys.NOISY_AGE], other["next", keys.NOISY_AGE])


def test_set_seed_replays_make_env():
    env = make_env({"name": "cartpole"}, {"mode": "varying"}, num_envs=4, seed=5)
    policy = ZeroPolicy(env)
    first = env.rollout(30, policy)
    env.rollout(7, policy)  # move every generator on
    env.set_seed(5)
    assert td_equal(env.rollout(30, policy), first)


def test_derive_seeds_independent_and_validated():
    seeds = derive_seeds(0)
    assert len(set(seeds)) == 3 and seeds == derive_seeds(0) and seeds != derive_seeds(1)
    with pytest.raises(ValueError, match="seed must be"):
        derive_seeds(-1)


def test_max_steps_truncates_and_resets_only_finished_envs():
    env = make_env({"name": "linear_vehicle"}, FIXED, num_envs=2, seed=0, max_steps=5)
    rollout = env.rollout(12, break_when_any_done=False)
    slots = rollout["next", keys.SLOT][0, :, 0]
    assert slots.tolist() == [1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 1, 2]


@pytest.mark.parametrize(
    ("system", "network", "age", "match"),
    [
        ({"name": "rocket"}, FIXED, None, "system name must be one of"),
        ({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.1}, None, "needs p and q"),
        ({"name": "linear_vehicle"}, {**FIXED, "burst": 3}, None, "unknown network option"),
        ({"name": "linear_vehicle"}, FIXED, {"known": True}, "unknown age option"),
        ({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.4, "q": 0.3}, None, "unstable"),
        ({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.0, "q": 0.3}, None, "p must lie"),
    ],
)
def test_make_env_bad_config_raises(system, network, age, match):
    with pytest.raises(ValueError, match=match):
        make_env(system, network, age, num_envs=2, seed=0)


def test_per_env_p_q_lists():
    env = make_env(
        {"name": "linear_vehicle"},
        {"mode": "fixed", "p": [0.1, 0.2], "q": [0.3, 0.5], "diagnostics": True},
        num_envs=2,
        seed=0,
    )
    td = env.reset()
    assert torch.allclose(td[keys.NETWORK_P][:, 0], torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match="per-env p/q have 2 entries"):
        make_env(
            {"name": "linear_vehicle"},
            {"mode": "fixed", "p": [0.1, 0.2], "q": 0.3},
            num_envs=3,
            seed=0,
        ).reset()


# ---------------------------------------------------------------------- batched envs
def _factory(seed: int):
    return functools.partial(make_env, {"name": "linear_vehicle"}, FIXED, num_envs=2, seed=seed)


def test_serial_env_specs():
    env = SerialEnv(2, [_factory(0), _factory(1)])
    check_env_specs(env)
    env.close()


def test_parallel_env_specs_and_matches_single_envs():
    """Workers get the age state through the state spec: same results as unbatched envs."""
    expected = []
    for seed in (0, 1):
        single = _factory(seed)()
        expected.append(single.rollout(25, ZeroPolicy(single)))
    env = ParallelEnv(2, [_factory(0), _factory(1)], mp_start_method="fork")
    try:
        # plain step + step_mdp: only input (action + state spec) keys reach the workers
        td, policy, steps = env.reset(), ZeroPolicy(env), []
        for _ in range(25):
            td = env.step(policy(td))
            steps.append(td.clone())
            td = step_mdp(td)
        rollout = torch.stack(steps, dim=-1)  # [worker, env, time]
        check_env_specs(env)
    finally:
        env.close()
    for worker in (0, 1):
        got = rollout[worker]
        for key in (keys.AGE, keys.RECEIVED_MEASUREMENT, keys.RECEIVED_STAMP, keys.SLOT):
            assert torch.equal(got["next", key], expected[worker]["next", key]), key
    assert (rollout["next", keys.AGE] > 0).any()


# ----------------------------------------------------------------- reuse script
def test_pendulum_reuse_script_runs(capsys):
    path = Path(__file__).resolve().parents[1] / "examples" / "pendulum_reuse.py"
    spec = importlib.util.spec_from_file_location("pendulum_reuse", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rollout = module.main(["--steps", "15", "--p", "0.3", "--q", "0.5"])
    out = capsys.readouterr().out
    assert "mean age" in out and "Pendulum-v1" in out
    nxt = rollout["next"]
    assert nxt["slot"][:, 0].tolist() == list(range(1, 16))
    assert torch.equal(nxt["age"], (nxt["slot"] - nxt["received_stamp"]).float())
