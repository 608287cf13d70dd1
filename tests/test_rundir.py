"""Run directories: one live run owns a directory; a rerun keeps its model's settings (or says
which differ); an evaluated checkpoint's config is the one recorded; CSV logs have no
duplicate steps after a resume."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import laa_rl.train as train_mod
from laa_rl.figures.report import find_runs, load_run
from laa_rl.runs import jobs
from laa_rl.runs.jobs import RunDirectoryTakenError
from laa_rl.storage.rundir import (
    LOCK_NAME,
    ConfigChangedError,
    RunDirectoryBusyError,
    RunLock,
    changed_settings,
    trim_csv_logs,
)
from laa_rl.train import DivergedError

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
    from laa_rl.storage.rundir import RunLock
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
    with caplog.at_level(logging.WARNING, logger="laa_rl.storage.rundir"), RunLock(run) as lock:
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


# --------------------------------------------------------------------------- fresh starts
def _files(run: Path) -> dict[Path, bytes]:
    return {p.relative_to(run): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def test_a_fresh_start_in_a_finished_directory_moves_the_old_run_aside(tmp_path):
    """train.resume=false: the first run's files go, unchanged, to previous/<time>/; the new
    run's logs hold each step once and its snapshots are its own."""
    run = tmp_path / "run"
    jobs.run(cfg_of("train.snapshot_updates=[1]"), run)
    old = _files(run)
    assert any(p.parts[0] == "snapshots" for p in old)
    metrics = jobs.run(cfg_of("train.resume=false", "train.snapshot_updates=[100000]"), run)
    assert metrics["train"]["resumed"] is False
    (previous,) = (run / "previous").iterdir()
    assert _files(previous) == old  # nothing lost
    assert _steps(run, "train/loss") == _steps(previous, "train/loss")  # once each
    assert not list(run.glob("snapshots/*.pt"))  # none planned in the new run
    assert sorted(p.name for p in run.iterdir()) == sorted(
        [
            ".hydra",
            "checkpoint.pt",
            "error_by_age.json",
            "evaluations",
            "logs",
            "metrics.json",
            "previous",
        ]
    )
    assert find_runs([tmp_path]) == [run]  # the figures read the new run only


def test_a_fresh_start_moves_only_what_a_run_writes(tmp_path):
    """hydra.run.dir pointed at a folder that holds other things: those stay."""
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "data").mkdir()
    jobs.run(cfg_of("logger.backend=none", "train.resume=false"), tmp_path)
    assert not (tmp_path / "previous").exists()
    jobs.run(cfg_of("logger.backend=none", "train.resume=false"), tmp_path)
    (previous,) = (tmp_path / "previous").iterdir()
    assert sorted(p.name for p in previous.iterdir()) == [
        ".hydra",
        "checkpoint.pt",
        "error_by_age.json",
        "evaluations",
        "metrics.json",
    ]
    assert (tmp_path / "notes.txt").read_text() == "mine" and (tmp_path / "data").is_dir()


# --------------------------------------------------------------------------- evaluations kept
def test_a_rerun_keeps_the_larger_evaluation_and_every_evaluation(finished, tmp_path, caplog):
    """Evaluated at 6 episodes, rerun with the everyday 4: metrics.json keeps the 6 (with a
    warning), evaluations/ holds both; an equal budget replaces it; a metrics.json written
    before evaluations were named (no eval.model) is kept by its training counters."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes((finished / "checkpoint.pt").read_bytes())
    large = jobs.run(cfg_of("logger.backend=none", "eval.num_episodes=6"), run)
    with caplog.at_level(logging.WARNING, logger="laa_rl.storage.rundir"):
        small = jobs.run(cfg_of("logger.backend=none"), run)
    assert small["eval"]["num_episodes"] == 4 and small["eval"]["name"] != large["eval"]["name"]
    kept = json.loads((run / "metrics.json").read_text())
    assert kept["eval"]["name"] == large["eval"]["name"]
    assert kept["settings"] == json.loads(json.dumps(large["settings"]))
    assert "keeps the larger evaluation of this model (6 episodes x 60 slots)" in caplog.text
    names = {p.stem for p in (run / "evaluations").glob("*.json")}
    assert names == {large["eval"]["name"], small["eval"]["name"]}

    legacy = {**kept, "eval": {k: v for k, v in kept["eval"].items() if k not in ("model", "name")}}
    (run / "metrics.json").write_text(json.dumps(legacy))
    jobs.run(cfg_of("logger.backend=none"), run)
    assert json.loads((run / "metrics.json").read_text()) == legacy

    same_size = cfg_of("logger.backend=none", "eval.num_episodes=6", "eval.seed_offset=7")
    other = jobs.run(same_size, run)
    assert json.loads((run / "metrics.json").read_text())["eval"]["name"] == other["eval"]["name"]
    assert len(list((run / "evaluations").glob("*.json"))) == 4  # the legacy file kept too


def test_an_evaluation_never_writes_over_another_runs_record(finished, cartpole):
    """A cartpole checkpoint evaluated into the vehicle run's directory is refused before
    any work, every file of that run as it was."""
    before = _files(finished)
    overrides = ["+experiment=evaluate", f"checkpoint={cartpole}"]
    with pytest.raises(RunDirectoryTakenError, match=r"holds the record of a training run"):
        jobs.run(cfg_of(*overrides), finished, overrides=overrides)
    assert _files(finished) == before


def test_an_evaluation_in_the_checkpoints_own_run_directory_joins_its_record(finished, tmp_path):
    """checkpoint=<run dir> hydra.run.dir=<run dir>: the training record and .hydra/ stay;
    the larger evaluation becomes metrics.json, the first one stays in evaluations/."""
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    record = (run / ".hydra" / "config.yaml").read_text()
    trained = json.loads((run / "metrics.json").read_text())
    overrides = ["+experiment=evaluate", f"checkpoint={run}", "eval.num_episodes=6"]
    metrics = jobs.run(cfg_of(*overrides), run, overrides=overrides)
    assert metrics["eval"]["model"] == trained["eval"]["model"]  # the same model
    on_disk = json.loads((run / "metrics.json").read_text())
    assert on_disk["train"] == trained["train"] and on_disk["eval"]["num_episodes"] == 6
    assert (run / ".hydra" / "config.yaml").read_text() == record
    names = {p.stem for p in (run / "evaluations").glob("*.json")}
    assert names == {trained["eval"]["name"], metrics["eval"]["name"]}


# --------------------------------------------------------------------------- divergence
def test_a_loss_that_explodes_stops_the_training(tmp_path):
    with pytest.raises(DivergedError, match=r"training diverged: loss .*e\+\d\d at update 2"):
        jobs.run(cfg_of("logger.backend=none", "train.lr=1e6"), tmp_path)
    assert not (tmp_path / "metrics.json").exists()


def test_a_model_whose_rmse_explodes_fails_and_its_evaluation_is_kept_aside(tmp_path):
    """The loss test off, lr=1e6 trains to an RMSE ~1e14 (hold's ~7): the run fails naming
    the setting and both RMSEs; the evaluation is kept, marked, but not as metrics.json."""
    cfg = cfg_of("logger.backend=none", "train.lr=1e6", "divergence.loss_factor=null")
    with pytest.raises(DivergedError, match=r"rmse_factor=10 x hold's .*age: LAA RMSE .*e\+\d+ vs"):
        jobs.run(cfg, tmp_path)
    assert not (tmp_path / "metrics.json").exists()
    (kept,) = (tmp_path / "evaluations").glob("*.json")
    assert json.loads(kept.read_text())["outcome"]["status"] == "diverged"


BAD_FACTORS = ["divergence.rmse_factor=1", "divergence.loss_factor=-5", "divergence.loss_factor=x"]


@pytest.mark.parametrize("override", BAD_FACTORS)
def test_a_bad_divergence_factor_is_refused_before_any_work(tmp_path, override):
    with pytest.raises(ValueError, match=rf"{override.split('=')[0]}=.* must be a number > 1"):
        jobs.run(cfg_of(override), tmp_path / "run")
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- the controls
def test_rerun_under_other_controls_is_refused_naming_the_policy(finished, monkeypatch):
    """The policy drives the training data, so it defines the model as the system does."""
    monkeypatch.syspath_prepend(str(ROOT / "tests"))  # _systems_user.ConstantPolicy
    record = (finished / ".hydra" / "config.yaml").read_text()
    cfg = cfg_of("logger.backend=none", "policy._target_=_systems_user.ConstantPolicy")
    with pytest.raises(ConfigChangedError) as err:
        jobs.run(cfg, finished)
    assert (
        "policy._target_: 'torchrl.envs.utils.RandomPolicy' (run directory), "
        "'_systems_user.ConstantPolicy' (this command)"
    ) in str(err.value)
    assert (finished / ".hydra" / "config.yaml").read_text() == record


def test_evaluating_a_checkpoint_under_other_controls_is_refused(finished, tmp_path):
    overrides = ["+experiment=evaluate", f"checkpoint={finished}"]
    overrides += ["policy._target_=_systems_user.ConstantPolicy"]
    with pytest.raises(ConfigChangedError, match=r"policy._target_: 'torchrl.envs.utils.Random"):
        jobs.run(cfg_of(*overrides), tmp_path / "eval", overrides=overrides)
    assert not (tmp_path / "eval").exists()


def test_a_stored_config_from_before_policy_and_estimator_targets_is_the_same_model():
    """A checkpoint written before the policy section, estimator._target_ and
    train.optimizer ran RandomPolicy, the LAA and Adam: read so, its rerun changes nothing."""
    cfg = cfg_of()
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["policy"], old["estimator"]["_target_"], old["estimator"]["_partial_"]
    del old["train"]["optimizer"]
    assert {c[0] for c in changed_settings(old, cfg)} == {
        "policy._target_",
        "estimator._target_",
        "estimator._partial_",
        "train.optimizer._target_",
        "train.optimizer._partial_",
    }
    assert changed_settings(jobs.backfill_stored_config(old), cfg) == []
    assert "optimizer" not in old["train"]  # the stored config itself is left as it was
