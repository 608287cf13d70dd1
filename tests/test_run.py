"""scripts/run.py end to end (subprocess, tiny budget) and the Hydra config surface."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf.errors import ConfigAttributeError, ConfigKeyError

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
TINY = ["train=tiny", "eval=tiny", "train.progress=false"]


def run_script(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "run.py"), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_run_script_end_to_end_writes_config_checkpoint_metrics_logs(tmp_path):
    run_dir = tmp_path / "run"
    proc = run_script(*TINY, "+experiment=ablation_noage", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    setting = metrics["settings"][0]
    assert setting["network"] == {"mode": "fixed", "p": 0.1, "q": 0.3}
    assert set(setting["estimators"]) == {"laa", "hold", "kalman_noise"}
    laa = setting["estimators"]["laa"]
    assert set(laa["rmse_components"]) == {"p_x", "p_y", "v_x", "v_y"}
    lo, hi = laa["rmse_total_ci95"]
    assert lo <= laa["rmse_total"] <= hi
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["signature"]["input_size"] == 10  # no age: 4 + 6
    assert list(run_dir.glob("logs/**/train/loss.csv"))
    assert "kalman_noise" in proc.stdout and "RMSE" in proc.stdout
    # the same command again resumes the finished run from its checkpoint (no new updates)
    again = run_script(
        *TINY, "+experiment=ablation_noage", f"hydra.run.dir={run_dir}", cwd=tmp_path
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads((run_dir / "metrics.json").read_text())["train"]["resumed"] is True
    # ... and the same directory with another model is refused, its record kept as it was
    record = (run_dir / ".hydra" / "config.yaml").read_text()
    other = run_script(
        *TINY,
        "+experiment=ablation_noage",
        "network.p=0.2",
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert other.returncode != 0
    assert "network.p: 0.1 (run directory), 0.2 (this command)" in other.stderr
    assert (run_dir / ".hydra" / "config.yaml").read_text() == record


def test_unknown_key_and_unknown_experiment_fail_in_the_script(tmp_path):
    proc = run_script(*TINY, "train.no_such_key=1", cwd=tmp_path)
    assert proc.returncode != 0
    assert "no_such_key" in proc.stderr


def _compose(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_default_config_is_the_quick_linear_vehicle_job():
    cfg = _compose()
    assert (cfg.system.name, cfg.network.p, cfg.network.q) == ("linear_vehicle", 0.1, 0.3)
    assert cfg.estimator.parameterisation == "relative"
    paper = _compose("train=paper").train
    assert (paper.num_envs, paper.episodes, paper.episode_len) == (1, 200, 40000)
    assert (paper.updates_per_step, paper.batch_size, paper.buffer_size) == (1.0, 256, 2000000)
    assert (paper.lr, paper.weight_decay, paper.lr_schedule) == (1e-4, 1e-3, "constant")


@pytest.mark.parametrize(
    ("experiment", "check"),
    [
        ("fixed", lambda c: list(c.eval.age_keys) == ["age", "noisy_age"]),
        ("varying", lambda c: c.network.mode == "varying" and len(c.eval.networks) == 6),
        ("ablation_noage", lambda c: c.estimator.use_age is False),
        ("known_control", lambda c: c.age.known_control is True),
    ],
)
def test_experiments_compose(experiment, check):
    assert check(_compose(f"+experiment={experiment}"))


def test_paper_grid_group_holds_the_six_settings():
    grid = {
        (c.network.p, c.network.q)
        for c in (
            _compose(f"+pq={name}")
            for name in ["q03_p001", "q03_p01", "q03_p0297", "q05_p001", "q05_p03", "q05_p0499"]
        )
    }
    assert grid == {(0.01, 0.3), (0.1, 0.3), (0.297, 0.3), (0.01, 0.5), (0.3, 0.5), (0.499, 0.5)}


@pytest.mark.parametrize("override", ["train.nope=1", "nope=1", "network.p_typo=0.2"])
def test_struct_mode_rejects_unknown_keys(override):
    with pytest.raises((ConfigCompositionException, ConfigAttributeError, ConfigKeyError)):
        _compose(override)


def test_unknown_experiment_is_an_error():
    with pytest.raises(ConfigCompositionException, match="experiment"):
        _compose("+experiment=no_such_experiment")


@pytest.mark.parametrize("launcher", ["joblib", "local", "slurm"])
def test_launcher_configs_compose(launcher):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(
            config_name="config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True
        )
    target = cfg.hydra.launcher._target_
    expected = {"joblib": "JoblibLauncher", "local": "ProcessJoblibLauncher", "slurm": "Slurm"}
    assert expected[launcher] in target


# --------------------------------------------------------------------------- sweeps
# one round of 8 episodes x 50 slots, eval 4 x 60; train.lr=1e6 explodes at its 2nd update
# (a loss ~1e28, finite: the RMSE would be ~1e14)
SWEEP = [*TINY, "logger.backend=none", "train.episode_len=50"]
SWEEP += ["train.scaling_warmup=20", "eval.num_episodes=4", "eval.episode_len=60"]


@pytest.mark.parametrize("launcher", ["basic", "local"])
def test_a_diverged_sweep_job_fails_alone_and_is_summarised(tmp_path, launcher):
    sweep = tmp_path / "sweep"
    args = ["-m", "train.lr=1e6,1e-3", "train.episodes=8", *SWEEP, f"hydra.sweep.dir={sweep}"]
    args.append("network/model=fcfs")  # a group override: its "/" must not nest the job dirs
    if launcher == "local":  # side by side: the healthy job must not be killed
        args.append("hydra/launcher=local")
    proc = run_script(*args, cwd=tmp_path)
    assert proc.returncode != 0
    (healthy,) = sweep.glob("1_*/metrics.json")
    assert healthy.parent.parent == sweep and ",network.model=fcfs," in healthy.parent.name
    assert json.loads(healthy.read_text())["train"]["updates"] > 0
    assert not list(sweep.glob("0_*/metrics.json"))
    summary = proc.stderr[proc.stderr.index("[sweep]") :]
    assert summary.startswith("[sweep] 2 job(s): 1 completed, 1 failed or unfinished:")
    assert "#0 train.lr=1000000.0: DivergedError: training diverged: loss" in summary
    assert "above divergence.loss_factor=10000 x the first update's loss" in summary
    assert "#1" not in summary


def _job_status(sweep: Path, num: int) -> dict | None:
    for path in (sweep / ".jobs").glob(f"*.{num}.json"):
        try:
            return json.loads(path.read_text())
        except ValueError:  # being replaced
            return None
    return None


def test_a_killed_job_fails_alone_and_is_named(tmp_path):
    """kill -9 of one job's process (what the out-of-memory killer does) under
    hydra/launcher=local: the other job finishes, the summary names the killed one."""
    sweep = tmp_path / "sweep"
    args = ["-m", "train.episodes=800,8", *SWEEP, "train.lr=1e-3", f"hydra.sweep.dir={sweep}"]
    args.append("network/model=fcfs")  # a group override: its "/" must not nest the job dirs
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    cmd = [sys.executable, str(ROOT / "scripts" / "run.py"), *args, "hydra/launcher=local"]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 240
        while (status := _job_status(sweep, 0)) is None or "pid" not in status:
            assert proc.poll() is None and time.monotonic() < deadline, "job #0 never started"
            time.sleep(0.2)
        os.kill(status["pid"], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
        for num in (0, 1):  # a job process left running by a failed test
            left = _job_status(sweep, num) or {}
            if left.get("status") == "running" and left.get("pid"):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(left["pid"], signal.SIGKILL)
    assert proc.returncode != 0
    (healthy,) = sweep.glob("1_*/metrics.json")
    assert healthy.parent.parent == sweep and ",network.model=fcfs," in healthy.parent.name
    assert json.loads(healthy.read_text())["train"]["updates"] > 0
    summary = stderr[stderr.index("[sweep]") :]
    assert summary.startswith("[sweep] 2 job(s): 1 completed, 1 failed or unfinished:")
    assert "#0 train.episodes=800: JobKilledError: its process was killed by signal 9" in summary
    assert "#1" not in summary


# --------------------------------------------------------------------------- set-up
def _quickstart() -> list[str]:
    """The commands of the README's Quickstart section."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Quickstart\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)\n```", section, flags=re.DOTALL)


def test_ci_runs_the_readme_test_command_as_written():
    run_cmd, test_cmd = _quickstart()
    assert run_cmd == "bash scripts/setup.sh && scripts/python scripts/run.py"
    assert test_cmd == "bash scripts/setup.sh && scripts/python -m pytest -q"
    assert test_cmd in (ROOT / ".ci" / "run").read_text().splitlines()


def _fake_python(prefix: Path) -> Path:
    (prefix / "bin").mkdir(parents=True)
    (prefix / "bin" / "python").symlink_to(sys.executable)
    return prefix / "bin" / "python"


@pytest.mark.parametrize("case", ["venv", "conda", "project", "plain"])
def test_scripts_python_picks_the_interpreter_setup_installs_into(tmp_path, case):
    """The active venv, else the active conda env, else the project's .venv/, else python3."""
    checkout = tmp_path / "checkout"
    (checkout / "scripts").mkdir(parents=True)
    shutil.copy2(ROOT / "scripts" / "python", checkout / "scripts" / "python")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "CONDA_PREFIX")}
    env["PYTHON"] = sys.executable
    expected = {"plain": sys.executable}
    expected["project"] = str(_fake_python(checkout / ".venv"))
    if case in ("venv", "conda"):
        expected["conda"] = str(_fake_python(tmp_path / "conda"))
        env["CONDA_PREFIX"] = str(tmp_path / "conda")
    if case == "venv":
        expected["venv"] = str(_fake_python(tmp_path / "venv"))
        env["VIRTUAL_ENV"] = str(tmp_path / "venv")
    if case == "plain":
        shutil.rmtree(checkout / ".venv")
    proc = subprocess.run(
        [str(checkout / "scripts" / "python"), "-c", "import sys; print(sys.executable)"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert proc.stdout.strip() == expected[case]


@pytest.mark.skipif(shutil.which("dash") is None, reason="needs a POSIX sh that is not bash")
@pytest.mark.parametrize("script", ["setup.sh", "python"])
def test_the_bash_scripts_run_with_sh_say_run_it_with_bash(tmp_path, script):
    """Before: ``Illegal option -o pipefail``. A copy alone in a scratch checkout, so the
    guard's failure could not install anything."""
    (tmp_path / "scripts").mkdir()
    copy = tmp_path / "scripts" / script
    shutil.copy2(ROOT / "scripts" / script, copy)
    env = {**os.environ, "PYTHON": "/bin/false"}
    proc = subprocess.run(
        ["dash", str(copy), "-c", "pass"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr == f"{copy}: run it with bash: bash {copy}\n"
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted(["scripts", script])


def test_run_script_on_a_python_without_the_dependencies_says_to_run_the_setup(tmp_path):
    """``python -S``: no site-packages, so no hydra (before: ``No module named 'hydra'``)."""
    proc = subprocess.run(
        [sys.executable, "-S", str(ROOT / "scripts" / "run.py")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )
    assert proc.returncode == 1
    assert proc.stderr.startswith("scripts/run.py: No module named 'hydra' in ")
    assert "`bash scripts/setup.sh`" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("where", ["empty", "under a file"])
def test_an_unusable_run_directory_is_refused_before_hydra_makes_it(tmp_path, where):
    """Before: an empty hydra.run.dir ran in the current directory (the repository root, as
    the README runs it); a directory that cannot be made ended in Hydra's traceback."""
    (tmp_path / "afile").write_text("")
    run_dir = "" if where == "empty" else str(tmp_path / "afile" / "run")
    proc = run_script(*TINY, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 1
    expected = {
        "empty": f"Error: hydra.run.dir='' is empty: the run would write into the current "
        f"directory ({tmp_path}); give hydra.run.dir a directory of its own\n",
        "under a file": f"Error: hydra.run.dir={run_dir}: {tmp_path / 'afile'} is a file, not "
        "a directory\n",
    }[where]
    assert proc.stderr.endswith(expected), proc.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_sweep_without_subdirectories_is_refused(tmp_path):
    proc = run_script(
        "-m", *TINY, f"hydra.sweep.dir={tmp_path / 's'}", "hydra.sweep.subdir=", cwd=tmp_path
    )
    assert proc.returncode == 1
    assert (
        "Error: hydra.sweep.subdir='' is empty: every job of the sweep would write" in proc.stderr
    )
    assert not (tmp_path / "s").exists()
