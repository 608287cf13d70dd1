"""The whole composed config is checked before any work, each error naming the setting as
the user wrote it."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from laa_rl import jobs
from laa_rl.validate import integer, validate_config

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


BAD = [
    ("eval.num_episodes=-3", "eval.num_episodes=-3 must be an integer >= 1"),
    ("eval.num_episodes=abc", "eval.num_episodes='abc' must be an integer >= 1"),
    ("eval.episode_len=0", "eval.episode_len=0 must be an integer >= 1"),
    ("eval.age_keys=[bogus]", "eval.age_keys=['bogus']: ['bogus'] not among ('age', 'noisy_age')"),
    ("eval.age_keys=[]", "eval.age_keys=[] must be a non-empty list"),
    ("eval.age_keys=[age,age]", "eval.age_keys=['age', 'age'] lists an age key twice"),
    ("eval.baselines=[bogus]", "eval.baselines=['bogus']: unknown baseline(s) ['bogus']"),
    (
        "eval.baselines=[ukf_held]",
        "eval.baselines=['ukf_held'] on system linear_vehicle: ukf_held needs system cartpole",
    ),
    (
        "eval.baselines={cartpole:[hold]}",
        "eval.baselines={'cartpole': ['hold']}: eval.baselines has no entry for system",
    ),
    (
        "eval.networks=[{mode:fixed,p:0.5,q:0.3}]",
        "eval.networks[0]={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: the queue is unstable",
    ),
    ("eval.networks=[0.3]", "eval.networks[0]=0.3 must be a network setting"),
    ("eval.networks=[]", "eval.networks=[] must be a non-empty list"),
    ("eval.seed_offset=-1", "eval.seed_offset=-1 must be an integer >= 0"),
    ("train.episodes=2.5", "train.episodes=2.5 must be an integer >= 1"),
    ("train.episode_len_min=0", "train.episode_len_min=0 must be an integer >= 1"),
    ("train.episode_len_min=2.5", "train.episode_len_min=2.5 must be an integer >= 1"),
    ("train.loss_hold_power=2", "train.loss_hold_power=2 must be in (0, 1] (or null: 1)"),
    ("train.lr=-1", "train.lr=-1 must be a finite number > 0"),
    ("train.lr_schedule=steps", "train.lr_schedule='steps' is not one of"),
    ("train.buffer_size=100", "train.buffer_size=100 < train.learning_starts=256"),
    ("network.p=0.5", "network={'mode': 'fixed', 'p': 0.5, 'q': 0.3}: the queue is unstable"),
    ("system.env.dt=-1", "system=linear_vehicle, system.env={'dt': -1"),
    ("estimator.hidden_size=0", "estimator.hidden_size=0 must be an integer >= 1"),
    ("estimator.age_key=true_age", "estimator.age_key='true_age' is not one of"),
    ("seed=-1", "seed=-1 must be an integer >= 0"),
    ("num_threads=0", "num_threads=0 must be an integer >= 1"),
    ("logger.backend=mlflow", "logger.backend='mlflow' is not one of"),
    ("allow_config_change=maybe", "allow_config_change='maybe' must be true or false"),
]


@pytest.mark.parametrize(("override", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_setting_is_refused_before_any_work_naming_it(tmp_path, monkeypatch, override, message):
    def no_work(*args, **kwargs):
        raise AssertionError("the job started working on a bad config")

    monkeypatch.setattr(jobs, "train", no_work)
    monkeypatch.setattr(jobs, "RunLock", no_work)
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        jobs.run(cfg_of(override), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_budget_without_a_single_update_is_refused():
    """train.num_envs=1 x train.episodes=2 x 100 slots = 200 frames < learning_starts=256:
    the LAA would stay the untrained, hold-like net."""
    with pytest.raises(ValueError, match="= 200 frames < train.learning_starts=256: no gradient"):
        validate_config(cfg_of("train.num_envs=1", "train.episodes=2"))
    validate_config(cfg_of("train.num_envs=1", "train.episodes=3"))  # 300 frames: updates


def test_no_updates_by_choice_is_a_warning_and_is_recorded(tmp_path, caplog):
    cfg = cfg_of("train.updates_per_step=0", "eval.baselines=[hold]", "eval.num_episodes=2")
    with caplog.at_level(logging.WARNING):
        metrics = jobs.run(cfg, tmp_path)
    assert "train.updates_per_step=0" in caplog.text
    assert metrics["train"]["updates"] == 0
    assert "no gradient update" in metrics["train"]["warnings"][0]


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_a_device_that_is_not_there_is_refused():
    with pytest.raises(ValueError, match="device='cuda': torch sees no CUDA device"):
        validate_config(cfg_of("device=cuda"))


@pytest.mark.parametrize(
    "experiment",
    sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml") if p.stem != "evaluate"),
)
@pytest.mark.parametrize("system", ["linear_vehicle", "cartpole"])
def test_every_experiment_passes(experiment, system):
    overrides = [f"+experiment={experiment}", f"system={system}"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        validate_config(compose(config_name="config", overrides=overrides))


@pytest.mark.parametrize(
    ("value", "ok"), [(3, True), (3.0, True), (True, False), ("3", False), (2.5, False), (0, False)]
)
def test_integer_accepts_integral_numbers_only(value, ok):
    if ok:
        assert integer("x", value, 1) == 3
    else:
        with pytest.raises(ValueError, match=rf"^x={re.escape(repr(value))} must be an integer"):
            integer("x", value, 1)
