"""hydra/launcher=ensemble: which jobs it groups, what it refuses, and that each job's run
directory is what a lone run writes (end to end through scripts/run.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from laa_rl.ensemble import train_ensemble
from laa_rl.ensemble.launching import (
    ALONE_NO_PARTNER,
    check_devices,
    check_launcher_options,
    plan_groups,
)
from laa_rl.ensemble.workers import check_eval_workers, run_calls, worker_count
from laa_rl.runs.jobs import checkpoint_config, model_from_checkpoint, run

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
TINY = ["train=tiny", "eval=tiny", "train.progress=false"]


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def test_jobs_group_by_everything_but_p_q_seed():
    cfgs = [
        cfg_of("network.p=0.1"),
        cfg_of("network.p=0.2", "seed=1"),
        cfg_of("network.p=0.1", "train.lr=0.01"),  # another lr: alone
        cfg_of("network.q=0.5", "seed=2", "eval.num_episodes=4"),  # eval may differ
        cfg_of("train.replay=sequence", "train.chunk_len=50"),
        cfg_of("train.enabled=false"),
        cfg_of("train.batch_size=0"),  # refused by the config check
    ]
    groups, alone = plan_groups(cfgs, max_models=32)
    assert groups == [[0, 1, 3]]
    assert alone[2] == ALONE_NO_PARTNER
    assert "train.replay='sequence'" in alone[4]
    assert "train.enabled=false" in alone[5]
    assert "train.batch_size" in alone[6]
    # two time-varying jobs differ only in seed, yet each runs alone, saying why (the
    # trainer's envs take each model's fixed p, q)
    _, varying = plan_groups([cfg_of("network=varying", f"seed={s}") for s in (0, 1)], 32)
    assert varying == {i: "network.mode='varying': the ensemble trains on fixed networks "
                       "(each model its p, q)" for i in (0, 1)}  # fmt: skip
    split, rest = plan_groups(cfgs[:2] + cfgs[3:4], max_models=2)
    assert split == [[0, 1]] and rest == {2: ALONE_NO_PARTNER}


@pytest.mark.parametrize(
    ("collect", "max_models", "match"),
    [("joint", 4, "hydra.launcher.collect='joint'"), ("shared", 0, "max_models=0"),
     ("shared", 2.5, "max_models=2.5"), ("shared", True, "max_models=True")],
)  # fmt: skip
def test_launcher_options_out_of_range_are_refused(collect, max_models, match):
    with pytest.raises(ValueError, match=match):
        check_launcher_options(collect, max_models)


@pytest.mark.parametrize("value", [0, -2, 1.5, True, "2"])
def test_eval_workers_out_of_range_are_refused(value):
    with pytest.raises(ValueError, match=f"eval_workers={value!r}"):
        check_eval_workers(value)
    assert check_eval_workers(None) is None and check_eval_workers(3) == 3
    assert worker_count(8, jobs=3) == 3 and worker_count(1, jobs=3) == 1
    assert worker_count(8, jobs=3, threads=[1, None]) == 3
    assert worker_count(8, jobs=3, threads=[1, 2]) == 1  # a forked child: one thread only


def test_calls_run_in_forked_workers_in_order_and_errors_come_back():
    here = os.getpid()
    calls = [lambda i=i: (i, os.getpid()) for i in range(4)]
    forked = run_calls(calls, workers=2)
    assert [i for i, _ in forked] == [0, 1, 2, 3] and all(pid != here for _, pid in forked)
    assert run_calls(calls, workers=1) == [(i, here) for i in range(4)]

    def fails():
        raise ValueError("job 1 failed")

    with pytest.raises(ValueError, match="job 1 failed"):
        run_calls([calls[0], fails], workers=2)


def test_forked_workers_of_a_multithreaded_parent_run_one_thread_each():
    # GNU OpenMP hangs in a forked child that enters the pool its parent started
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = torch.randn(256, 256)
        (x @ x).sum()  # the parent's pool is started
        out = run_calls([lambda: (torch.get_num_threads(), float((x @ x).sum()))] * 2, workers=2)
    finally:
        torch.set_num_threads(before)
    assert [n for n, _ in out] == [1, 1]
    assert out[0][1] == pytest.approx(float((x @ x).sum()), rel=1e-4)


def test_evaluations_in_workers_write_what_the_jobs_evaluated_here_write(tmp_path):
    short = ["train.episodes=8", "train.episode_len=50"]
    cfgs = [cfg_of("seed=0", "network.p=0.1", *short), cfg_of("seed=1", "network.p=0.2", *short)]
    trained = train_ensemble(cfgs, [tmp_path / "t0", tmp_path / "t1"])

    def finish(where: str, workers: int) -> list[dict]:
        calls = [
            lambda k=k: run(cfgs[k], tmp_path / f"{where}{k}", train_fn=lambda _c, _d: trained[k])
            for k in range(2)
        ]
        run_calls(calls, workers)
        return [json.loads((tmp_path / f"{where}{k}" / "metrics.json").read_text()) for k in (0, 1)]

    def scores(metrics: dict) -> list:
        return [(s["label"], s["estimators"]) for s in metrics["settings"]]

    here, forked = finish("here", 1), finish("forked", 2)
    for a, b in zip(here, forked, strict=True):
        assert scores(a) == scores(b) and a["error_by_age"] == b["error_by_age"]
    assert scores(here[0]) != scores(here[1])  # each on its own network and episodes


def test_an_unavailable_device_is_refused_naming_it():
    missing = f"cuda:{torch.cuda.device_count()}"
    with pytest.raises(ValueError, match=f"device='{missing}'"):
        check_devices([cfg_of(), cfg_of(f"device={missing}")])
    with pytest.raises(ValueError, match="device='tpu9'"):
        check_devices([cfg_of("device=tpu9")])
    check_devices([cfg_of()])


def run_sweep(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "run.py"), "-m", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def test_a_sweep_trains_its_group_as_one_and_writes_lone_run_directories(tmp_path):
    sweep = tmp_path / "sweep"
    args = [*TINY, "hydra/launcher=ensemble", f"hydra.sweep.dir={sweep}", "logger.backend=csv"]
    proc = run_sweep(*args, "seed=0,1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[ensemble] jobs #0, #1 trained as one ensemble" in proc.stdout
    dirs = sorted(p for p in sweep.iterdir() if p.name[0].isdigit())
    assert len(dirs) == 2
    for run_dir in dirs:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["train"]["resumed"] is False and metrics["train"]["updates"] > 50
        assert (run_dir / ".hydra" / "config.yaml").is_file()
        assert (run_dir / ".hydra" / "overrides.yaml").is_file()
        assert list(run_dir.glob("logs/**/train/loss.csv"))
        assert not (run_dir / "run.lock").exists()
        ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
        recorded = (run_dir / ".hydra" / "config.yaml").read_text()
        assert f"seed: {ckpt['config']['seed']}\n" in recorded
    # again with a third seed: the finished two and a fresh one cannot resume as one
    # ensemble, so each runs alone, saying why (the finished ones retrain nothing)
    again = run_sweep(*args, "seed=0,1,2", cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "[ensemble] job #2 runs alone: its ensemble could not train" in again.stdout
    assert json.loads((dirs[0] / "metrics.json").read_text())["train"]["resumed"] is True
    # a grouped job's checkpoint evaluates as a lone run's (+experiment=evaluate)
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=evaluate", f"checkpoint='{dirs[0]}'"])
    laa = model_from_checkpoint(*checkpoint_config(cfg))
    ckpt = torch.load(dirs[0] / "checkpoint.pt", weights_only=False)
    assert torch.equal(laa.fc2.weight, ckpt["model"]["net.fc2.weight"])
