"""Run directories: one live run owns a directory; a rerun keeps its model's settings (or says
which differ); an evaluated checkpoint's config is the one recorded; CSV logs have no
duplicate steps after a resume."""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import laa_rl.train as train_mod
from laa_rl import jobs
from laa_rl.report import load_run
from laa_rl.rundir import (
    LOCK_NAME,
    ConfigChangedError,
    RunDirectoryBusyError,
    RunLock,
    changed_settings,
    trim_csv_logs,
)

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
# one round of 8 episodes x 50 slots (3 rounds where a test needs a resume), eval 4 x 60
TINY = ["train=tiny", "eval=tiny", "train.progress=false", "train.episodes=8"]
TINY += ["train.episode_len=50", "train.episode_len_mean_ages=null", "train.scaling_warmup=20"]
TINY += ["eval.num_episodes=4"]
TINY += ["eval.episode_len=60", "eval.baselines=[hold]"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished linear-vehicle run directory (through jobs.run, as scripts/run.py runs it)."""
    run = tmp_path_factory.mktemp("finished")
    jobs.run(cfg_of("logger.backend=none"), run)
    return run


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("cartpole")
    jobs.run(cfg_of("system=cartpole", "logger.backend=none"), run)
    return run


# --------------------------------------------------------------------------- the lock
HOLDER = textwrap.dedent(
    """
    import sys, time
    from laa_rl.rundir import RunLock
    with RunLock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(120)
    """
)


@pytest.fixture
def held(tmp_path):
    """A run directory locked by another live process."""
    run = tmp_path / "busy"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        yield run, proc.pid
    finally:
        proc.kill()
        proc.wait()


def test_a_second_live_run_is_refused_naming_the_holder(held):
    run, pid = held
    with pytest.raises(RunDirectoryBusyError, match=rf"in use by another run \(pid {pid} on host"):
        jobs.run(cfg_of("logger.backend=none"), run)
    assert sorted(p.name for p in run.iterdir()) == [LOCK_NAME]  # nothing else written


def test_the_lock_of_a_killed_run_is_taken_over(held, caplog):
    run, pid = held
    os.kill(pid, 9)
    os.waitpid(pid, 0)
    assert (run / LOCK_NAME).is_file()  # a SIGKILL leaves the file, not the lock
    with caplog.at_level(logging.WARNING, logger="laa_rl.rundir"), RunLock(run) as lock:
        holder = json.loads(lock.path.read_text())
    assert holder["pid"] == os.getpid() and {"host", "started", "command"} <= set(holder)
    assert f"pid {pid}" in caplog.text and "ended without releasing it" in caplog.text
    assert not (run / LOCK_NAME).exists()  # released


def test_the_lock_is_not_reentrant(tmp_path):
    with RunLock(tmp_path), pytest.raises(RunDirectoryBusyError, match=f"pid {os.getpid()}"):
        RunLock(tmp_path).acquire()


# --------------------------------------------------------------------------- reruns
def test_changed_settings_names_model_settings_only():
    before = {"network": {"p": 0.1, "q": 0.3}, "train": {"lr": 1e-3, "progress": True}, "seed": 0}
    after = {"network": {"p": 0.2, "q": 0.3}, "train": {"lr": 1e-3, "progress": False}, "seed": 0}
    after["eval"] = {"num_episodes": 200}
    assert changed_settings(before, after) == [("network.p", 0.1, 0.2)]


def test_rerun_with_other_model_settings_is_refused_naming_them(finished):
    record = (finished / ".hydra" / "config.yaml").read_text()
    metrics = (finished / "metrics.json").read_text()
    cfg = cfg_of("logger.backend=none", "network.p=0.2", "system.env.noise_var=5.0")
    with pytest.raises(ConfigChangedError) as err:
        jobs.run(cfg, finished)
    assert "network.p: 0.1 (run directory), 0.2 (this command)" in str(err.value)
    assert "system.env.noise_var: 0.2 (run directory), 5.0 (this command)" in str(err.value)
    assert "allow_config_change=true" in str(err.value)
    assert (finished / ".hydra" / "config.yaml").read_text() == record
    assert (finished / "metrics.json").read_text() == metrics


def test_rerun_with_the_same_model_may_change_the_evaluation(finished, tmp_path):
    run = tmp_path / "copy"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((finished / "checkpoint.pt").read_bytes())
    metrics = jobs.run(cfg_of("logger.backend=none", "eval.num_episodes=6"), run)
    assert metrics["train"]["resumed"] is True and metrics["eval"]["num_episodes"] == 6
    stored = torch.load(run / "checkpoint.pt", weights_only=False)["counters"]
    assert metrics["train"]["updates"] == stored["updates"] > 0  # no new update


def test_allow_config_change_goes_on_and_records_the_changes(finished, tmp_path):
    run = tmp_path / "copy"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((finished / "checkpoint.pt").read_bytes())
    cfg = cfg_of("logger.backend=none", "allow_config_change=true", "train.episodes=16")
    metrics = jobs.run(cfg, run)
    assert metrics["train"]["config_changes"] == [
        {"setting": "train.episodes", "before": 8, "now": 16}
    ]
    assert metrics["train"]["counters"]["round"] == 2  # one more round on the stored model
    assert OmegaConf.load(run / ".hydra" / "config.yaml").train.episodes == 16


# --------------------------------------------------------------------------- evaluation
def test_evaluating_a_checkpoint_with_a_conflicting_system_is_refused(cartpole, tmp_path):
    overrides = ["+experiment=evaluate", f"checkpoint={cartpole}", "system=linear_vehicle"]
    with pytest.raises(ConfigChangedError, match=r"system.name: 'cartpole' \(checkpoint\)"):
        jobs.run(cfg_of(*overrides), tmp_path / "eval", overrides=overrides)
    assert not (tmp_path / "eval").exists()


def test_an_evaluated_checkpoint_records_its_own_config(cartpole, tmp_path):
    """``checkpoint=<run directory>``: its checkpoint.pt, and the cartpole is what
    .hydra/config.yaml and metrics.json both say."""
    overrides = ["+experiment=evaluate", f"checkpoint={cartpole}"]
    metrics = jobs.run(cfg_of(*overrides), tmp_path / "eval", overrides=overrides)
    recorded = OmegaConf.load(tmp_path / "eval" / ".hydra" / "config.yaml")
    assert recorded.system.name == metrics["system"] == "cartpole"
    assert recorded.eval.checkpoint == metrics["train"]["checkpoint"]
    assert metrics["train"]["checkpoint"] == str(cartpole / "checkpoint.pt")


# --------------------------------------------------------------------------- logs and JSON
def _steps(run: Path, name: str) -> list[int]:
    (path,) = run.glob(f"logs/**/{name}.csv")
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()]


class _Killed(RuntimeError):
    pass


def test_a_resumed_run_logs_each_step_once(tmp_path, monkeypatch):
    cfg = cfg_of("train.episodes=24", "train.chunk_len=25")  # 3 rounds of 2 chunks
    jobs.run(cfg, tmp_path / "straight")
    calls = {"n": 0}
    real_step_mdp = train_mod.step_mdp

    def dying_step_mdp(td):  # dies in the second chunk of round 3
        calls["n"] += 1
        if calls["n"] == 2 * 2 + 2:
            raise _Killed("simulated kill")
        return real_step_mdp(td)

    monkeypatch.setattr(train_mod, "step_mdp", dying_step_mdp)
    with pytest.raises(_Killed):
        jobs.run(cfg, tmp_path / "killed")
    monkeypatch.setattr(train_mod, "step_mdp", real_step_mdp)
    jobs.run(cfg, tmp_path / "killed")
    expected = _steps(tmp_path / "straight", "train/loss")
    assert _steps(tmp_path / "killed", "train/loss") == expected
    seconds = _steps(tmp_path / "killed", "train/seconds")
    jobs.run(cfg, tmp_path / "killed")  # a rerun of the finished run logs nothing
    assert _steps(tmp_path / "killed", "train/seconds") == seconds
    assert _steps(tmp_path / "killed", "train/loss") == expected


def test_trim_csv_logs_keeps_the_rows_up_to_the_step(tmp_path):
    log = tmp_path / "logs" / "laa" / "scalars" / "train" / "loss.csv"
    log.parent.mkdir(parents=True)
    log.write_text("400,1.5\n800,1.2\n1200,0.9\n")
    assert trim_csv_logs(tmp_path / "logs", 800) == [log]
    assert log.read_text() == "400,1.5\n800,1.2\n"


def test_metrics_json_is_strict_with_one_episode(tmp_path):
    """With one episode the 95% interval is undefined: null, not a bare NaN."""
    jobs.run(cfg_of("logger.backend=none", "eval.num_episodes=1"), tmp_path)

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    metrics = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=refuse)
    assert metrics["settings"][0]["estimators"]["laa"]["rmse_total_ci95"] == [None, None]
    assert metrics["train"]["updates"] > 0
    (laa,) = [r for r in load_run(tmp_path) if r.estimator == "laa"]  # the figures read it
    assert math.isnan(laa.ci_low) and math.isnan(laa.ci_high) and laa.rmse > 0
