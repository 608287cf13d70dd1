"""A system is a config with a ``_target_`` (docs/systems.md): any TorchRL env, batched or
batched by laa-rl, measured as ``y(t) = [observation(t), u(t-1)]``; bad systems refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import RandomPolicy

from laa_rl.envs import make_env
from laa_rl.factories import system_dims
from laa_rl.systems.config import make_system

ROOT = Path(__file__).resolve().parents[1]
FIXED = {"mode": "fixed", "p": 0.5, "q": 0.8}
PENDULUM = {"_target_": "laa_rl.systems.gym.gym_system", "env_name": "Pendulum-v1"}
USER = "_systems_user"  # tests/_systems_user.py, imported as a top-level module


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))


def test_gym_pendulum_measurement_is_gymnasiums_observation_and_the_previous_torque():
    env = make_env(PENDULUM, FIXED, {}, num_envs=2, seed=3)
    assert system_dims(env) == (4, 3)
    torch.manual_seed(0)
    rollout = env.rollout(6, RandomPolicy(env.action_spec), break_when_any_done=False)
    y, u = rollout["measurement"], rollout["action"]
    # the control part: u(t-1), zero at the reset
    assert torch.equal(y[:, 0, 3], torch.zeros(2))
    assert torch.equal(y[:, 1:, 3:], u[:, :-1])
    # the state part: what gymnasium's own Pendulum-v1 returns from the same start under the
    # same torques (its state set to the env's first observation)
    for i in range(2):
        ref = gym.make("Pendulum-v1").unwrapped
        ref.reset(seed=0)
        cos0, sin0, thdot0 = y[i, 0, :3].double().tolist()
        ref.state = np.array([np.arctan2(sin0, cos0), thdot0])
        for t in range(5):
            obs, *_ = ref.step(u[i, t].numpy())
            assert np.allclose(obs, y[i, t + 1, :3].numpy(), atol=1e-5)


def test_the_paper_systems_by_name_and_by_target_are_the_same_env():
    by_name = make_env({"name": "cartpole"}, FIXED, {}, num_envs=3, seed=1)
    by_target = make_env(
        {"_target_": "laa_rl.systems.CartpoleEnv", "name": "cartpole"},
        FIXED,
        {},
        num_envs=3,
        seed=1,
    )
    runs = []
    for env in (by_name, by_target):
        torch.manual_seed(5)
        runs.append(env.rollout(20, RandomPolicy(env.action_spec), break_when_any_done=False))
    for key in ("measurement", "received_measurement", "age"):
        assert torch.equal(runs[0][key], runs[1][key])


def test_an_unbatched_env_is_batched_and_its_copies_seeded_apart():
    system = {"_target_": f"{USER}.UnbatchedDrift", "step_size": 0.5}
    env = make_system(system, num_envs=3, seed=7)
    assert tuple(env.batch_size) == (3,)
    first = env.reset()["observation"]
    assert len({tuple(row.tolist()) for row in first}) == 3  # each copy its own draw
    again = make_system(system, num_envs=3, seed=7).reset()["observation"]
    assert torch.equal(first, again)
    td = env.reset()
    td["action"] = torch.full((3, 2), 1.0)
    step = env.step(td)["next"]
    # x(1) = x(0) + 0.5 u + noise (|noise| < 0.05), y(1) = [x(1), u(0)]
    assert torch.allclose(step["measurement"][:, :2], td["observation"] + 0.5, atol=0.05)
    assert torch.equal(step["measurement"][:, 2:], torch.ones(3, 2))


def test_parallel_batching_and_float64_give_the_serial_trajectory():
    """``batching: parallel`` runs the copies in worker processes (TorchRL's ParallelEnv):
    the same seeds, so the same trajectory as ``serial``; ``float64: true`` casts the stack."""
    actions = torch.linspace(-1.0, 1.0, 2 * 5 * 2).reshape(5, 2, 2)

    def trajectory(**keys) -> torch.Tensor:
        system = {"_target_": f"{USER}.UnbatchedDrift", "step_size": 0.5, **keys}
        env = make_system(system, num_envs=2, seed=3)
        try:
            td, out = env.reset(), []
            for action in actions:
                td["action"] = action.to(td["measurement"].dtype)
                td = env.step(td)["next"].clone()
                out.append(td["measurement"])
            return torch.stack(out)
        finally:
            env.close()

    serial = trajectory()
    assert torch.equal(trajectory(batching="parallel"), serial)
    wide = trajectory(float64=True)
    assert wide.dtype == torch.float64 and serial.dtype == torch.float32
    assert torch.allclose(wide, serial.double(), atol=1e-5)
    with pytest.raises(ValueError, match="system.batching"):
        trajectory(batching="threads")


def test_measurement_key_names_the_observation():
    system = {"_target_": f"{USER}.UnbatchedDrift", "obs_key": "pos", "measurement_key": "pos"}
    env = make_system(system, num_envs=2, seed=0)
    td = env.reset()
    assert torch.equal(td["measurement"][:, :2], td["pos"])


def test_a_discrete_action_is_the_control_part_one_hot():
    cartpole = {"_target_": "laa_rl.systems.gym.gym_system", "env_name": "CartPole-v1"}
    env = make_env(cartpole, FIXED, {}, num_envs=2, seed=0)
    assert system_dims(env) == (6, 4)
    rollout = env.rollout(4, RandomPolicy(env.action_spec), break_when_any_done=False)
    assert torch.equal(rollout["measurement"][:, 1:, 4:], rollout["action"][:, :-1].float())


@pytest.mark.parametrize(
    ("system", "expected"),
    [
        ({"_target_": "no_such_module.Env"}, "system._target_='no_such_module.Env' cannot be"),
        ({"_target_": f"{USER}.not_an_env"}, "returned dict, expected a TorchRL EnvBase"),
        ({"_target_": f"{USER}.wrongly_batched"}, "batch_size [3]; expected [2] (num_envs)"),
        (
            {"_target_": f"{USER}.UnbatchedDrift", "measurement_key": "obs"},
            "system.measurement_key='obs': the env of system._target_",
        ),
        ({"_target_": f"{USER}.ImageEnv"}, "is not a vector [*batch_size, d]"),
        ({"_target_": f"{USER}.TwoActions"}, "laa-rl drives one action"),
        ({"name": "pendulum"}, "system name must be one of ('linear_vehicle', 'cartpole')"),
        (
            {"_target_": "laa_rl.systems.gym.gym_system", "env_name": "Pendulum-v2"},
            "system.env_name='Pendulum-v2' is not a registered gymnasium id; did you mean",
        ),
    ],
)
def test_a_bad_system_is_refused_naming_the_setting(system, expected):
    with pytest.raises(ValueError) as err:
        make_system(system, num_envs=2, seed=0)
    assert expected in str(err.value)


def test_a_filter_on_a_system_without_its_model_is_refused_before_any_work(tmp_path):
    from hydra import compose, initialize_config_dir

    from laa_rl.runs.jobs import run

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            "config", ["system=gym", "train=tiny", "eval=tiny", "eval.baselines=[ukf_held]"]
        )
    with pytest.raises(ValueError, match=r"ukf_held needs system cartpole, got 'Pendulum-v1'"):
        run(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()


def test_a_users_system_outside_the_package_trains_and_scores_through_run_py(tmp_path):
    """examples/custom_system.py on Hydra's search path, only its _target_ and own keys."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT / "examples"), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
    }
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "run.py"),
        "--config-dir",
        str(ROOT / "examples" / "conf"),
        "system=damped_oscillator",
        "train=tiny",
        "eval=tiny",
        f"hydra.run.dir={tmp_path}",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["run"]["system"] == "DampedOscillatorEnv"
    scores = metrics["settings"][0]["estimators"]
    assert set(scores) == {"laa", "hold", "extrapolation"}
    assert set(scores["hold"]["rmse_components"]) == {"obs_0", "obs_1"}
    recorded = (tmp_path / ".hydra" / "config.yaml").read_text()
    assert "custom_system.DampedOscillatorEnv" in recorded and "components:" in recorded


def test_a_policy_target_drives_the_controls_and_a_saved_module_loads():
    from tensordict.nn import TensorDictModule

    from laa_rl.factories import load_policy, make_policy

    env = make_env({"name": "linear_vehicle"}, FIXED, {}, num_envs=2, seed=0)
    policy = make_policy({"_target_": f"{USER}.ConstantPolicy", "value": 0.25}, env)
    rollout = env.rollout(4, policy, break_when_any_done=False)
    assert torch.equal(rollout["measurement"][:, 1:, 4:], torch.full((2, 3, 2), 0.25))
    # a TorchRL policy module saved with torch.save, loaded through conf/policy/checkpoint.yaml
    torch.manual_seed(0)
    net = TensorDictModule(torch.nn.Linear(6, 2), in_keys=["measurement"], out_keys=["action"])
    path = Path(pytest.importorskip("tempfile").mkdtemp()) / "actor.pt"
    torch.save(net, path)
    loaded = make_policy({"_target_": "laa_rl.factories.load_policy", "path": str(path)}, env)
    td = env.reset()
    expected = net.module(td["measurement"])
    assert torch.allclose(loaded(td)["action"], expected)
    with pytest.raises(ValueError, match=r"policy.key='actor' is not in"):
        load_policy(str(path), key="actor")


def _compose(*overrides: str):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", ["train=tiny", "eval=tiny", *overrides])


def test_a_policy_that_cannot_drive_the_system_is_refused_before_any_work(tmp_path):
    from laa_rl.runs.jobs import run

    cfg = _compose(f"policy._target_={USER}.out_of_spec_policy")
    with pytest.raises(ValueError, match=r"policy=.*out_of_spec_policy.*outside the system's"):
        run(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_a_system_a_baseline_a_policy_and_an_estimator_from_tests_only_run_through_the_job(
    tmp_path,
):
    """Nothing under laa_rl/ names them: each is a YAML file in tests/conf/ (on Hydra's
    search path, as a user's --config-dir) and a class of tests/_systems_user.py, composed
    by its _target_ as conf/'s own are."""
    from laa_rl.runs.jobs import checkpoint_config, model_from_checkpoint, run

    cfg = _compose(
        f"hydra.searchpath=[file://{Path(__file__).parent / 'conf'}]",
        "system=drift",
        "policy=constant",
        "estimator=tagged_laa",
        "eval.num_episodes=4",
        "eval.episode_len=30",
    )
    metrics = run(cfg, tmp_path / "run")
    scores = metrics["settings"][0]["estimators"]
    assert set(scores) == {"laa", "hold", "twice"}
    assert metrics["run"]["system"] == "UnbatchedDrift"
    # the scaled hold on the same episodes: 2 y~ - x = (y~ - x) + y~, so its error differs
    # from hold's exactly where y~ is not zero; under u = 0.5 the drift leaves zero
    assert scores["twice"]["rmse_total"] > scores["hold"]["rmse_total"]
    # the controls are recorded with the model (model-defining: a rerun may not change them)
    recorded = OmegaConf.load(tmp_path / "run" / ".hydra" / "config.yaml")
    assert recorded.policy == {"_target_": f"{USER}.ConstantPolicy", "value": 0.5}
    # the trained model is the user's LAA variant, its own setting and the YAML's cell kept
    evaluated, ckpt = checkpoint_config(
        _compose("train.enabled=false", f"eval.checkpoint={tmp_path / 'run'}")
    )
    laa = model_from_checkpoint(evaluated, ckpt)
    assert type(laa).__name__ == "TaggedLAA" and laa.tag == "from-tests"
    assert laa.hidden_size == 16 and laa.clone(out_key="x").tag == "from-tests"


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("no_such_module.LAA", r"^estimator._target_='no_such_module.LAA': "),
        (f"{USER}.not_an_laa", r"built a Linear, not an LAA \(laa_rl.estimators.LAA or a sub"),
    ],
)
def test_an_estimator_target_that_builds_no_laa_is_refused_naming_it(target, expected):
    from laa_rl.factories import make_laa

    cfg = _compose(f"estimator._target_={target}")
    with pytest.raises(ValueError, match=expected):
        make_laa(cfg, 6, 4)


def test_a_partial_filter_target_is_completed_with_the_keys_and_the_systems_model():
    """The issue's own example: the UKF with held control as a _target_ equals ukf_held."""
    from laa_rl.baselines import make_baseline

    system = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "system" / "cartpole.yaml"))
    system["env"]["mass_cart"] = 3.0  # the model must follow the system's own parameters
    entry = {"_target_": "laa_rl.estimators.UKFEstimator", "_partial_": True}
    entry["control_model"] = "held"
    by_target = make_baseline(entry, system, (4, 3), "age", "estimate_a")
    by_name = make_baseline("ukf_held", system, (4, 3), "age", "estimate_b")
    assert by_target.params == by_name.params and by_target.params.mass_cart == 3.0
    env = make_env(system, FIXED, {}, num_envs=2, seed=0)
    torch.manual_seed(0)
    rollout = env.rollout(40, RandomPolicy(env.action_spec), break_when_any_done=False)
    a = by_target.filter_sequence(rollout.clone())["estimate_a"]
    b = by_name.filter_sequence(rollout.clone())["estimate_b"]
    assert torch.equal(a, b)


def test_a_checkpoint_config_from_before_system_targets_resumes_as_the_same_model():
    from laa_rl.storage.rundir import changed_settings
    from laa_rl.systems.config import with_system_target

    cfg = _compose()
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["system"]["_target_"]  # what a checkpoint written before _target_ holds
    assert [c[0] for c in changed_settings(old, cfg)] == ["system._target_"]
    old["system"] = with_system_target(old["system"])
    assert changed_settings(old, cfg) == []


def test_the_optimizer_is_a_partial_target_completed_with_lr_and_weight_decay():
    from dataclasses import replace

    from laa_rl.factories import make_optimizer
    from laa_rl.settings import TrainSettings

    model = torch.nn.Linear(3, 2)
    settings = TrainSettings.from_config(_compose().train)
    adam = make_optimizer(model, settings)
    assert type(adam) is torch.optim.Adam
    assert adam.defaults["lr"] == settings.lr and adam.defaults["weight_decay"] == 1e-3
    adamw_spec = {"_target_": "torch.optim.AdamW", "_partial_": True, "amsgrad": True}
    adamw = make_optimizer(model, replace(settings, optimizer=adamw_spec))
    assert type(adamw) is torch.optim.AdamW and adamw.defaults["amsgrad"] is True
    linear = {"_target_": "torch.nn.Linear", "_partial_": True}
    not_an_optimizer = replace(settings, optimizer=linear)
    with pytest.raises(ValueError, match=r"^train.optimizer._target_='torch.nn.Linear'"):
        make_optimizer(model, not_an_optimizer)
