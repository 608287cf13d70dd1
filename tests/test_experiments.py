"""Every experiment of conf/experiment runs end to end at a tiny budget (1-2 runs each)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from laa_rl.runs import jobs

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
# the tiny presets, shorter still: one round of 8 episodes x 50 slots, eval 4 x 60
TINY = ["train=tiny", "eval=tiny", "logger.backend=none", "train.progress=false"]
TINY += ["train.episodes=8", "train.episode_len=50", "train.scaling_warmup=20"]
TINY += ["eval.num_episodes=4", "eval.episode_len=60"]
EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))


def compose_cfg(*overrides: str, hydra_cfg: bool = False):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(
            config_name="config", overrides=[*TINY, *overrides], return_hydra_config=hydra_cfg
        )


def run_tiny(tmp_path: Path, name: str, *overrides: str) -> dict:
    cfg = compose_cfg(f"+experiment={name}", *overrides)
    return jobs.run(cfg, tmp_path / name)


def estimators(metrics: dict, index: int = 0) -> set[str]:
    return set(metrics["settings"][index]["estimators"])


# (experiment, overrides picking 1 point of its sweep, estimators, networks, age keys)
CASES = [
    (
        "fig3_known_control",
        ["network.p=0.01"],
        {"laa", "hold", "kalman_noise", "kalman_known"},
        1,
        ["age"],
    ),
    (
        "fig3_known_control",
        ["system=cartpole", "network.p=0.297"],
        {"laa", "hold", "ukf_known"},
        1,
        ["age"],
    ),
    (
        "fig4_age_vs_noage",
        ["estimator.use_age=false"],
        {"laa", "hold", "kalman_noise", "kalman_held"},
        1,
        ["age", "noisy_age"],
    ),
    (
        "fig4_age_vs_noage",
        ["system=cartpole", "pq=q05_p0499"],
        {"laa", "hold", "ukf_held"},
        1,
        ["age", "noisy_age"],
    ),
    (
        "fig5_noisy_age",
        ["network.p=0.297"],
        {"laa", "hold", "kalman_noise", "kalman_held"},
        1,
        ["age", "noisy_age"],
    ),
    ("fig6_fixed", ["pq=q03_p0297"], {"laa", "hold", "kalman_noise", "kalman_held"}, 1, ["age"]),
    (
        "fig7_fixed",
        ["system=cartpole", "network.p=0.0069"],
        {"laa", "hold", "ukf_held"},
        1,
        ["age"],
    ),
    ("fig67_varying", [], {"laa", "hold", "kalman_noise", "kalman_held"}, 9, ["age"]),
    ("fixed", [], {"laa", "hold", "kalman_noise"}, 1, ["age", "noisy_age"]),
    ("varying", ["system=cartpole"], {"laa", "hold", "ukf_held"}, 6, ["age"]),
    ("known_control", [], {"laa", "hold", "kalman_known"}, 1, ["age"]),
    ("ablation_noage", [], {"laa", "hold", "kalman_noise"}, 1, ["age"]),
    ("learning_curve", [], {"laa", "hold", "kalman_noise"}, 1, ["age"]),
    (
        "networks",
        ["network/model=blocking", "+pq=q05_p03"],
        {"laa", "hold", "kalman_noise"},
        1,
        ["age"],
    ),
    (
        "networks",
        ["network/model=trace", f"network.model.path={ROOT / 'examples/traces/link.csv'}"],
        {"laa", "hold", "kalman_noise"},
        1,
        ["age"],
    ),
]


@pytest.mark.parametrize(
    ("name", "overrides", "names", "n_networks", "age_keys"),
    CASES,
    ids=[f"{c[0]}-{'-'.join(c[1]) or 'default'}" for c in CASES],
)
def test_experiment_runs_end_to_end(tmp_path, name, overrides, names, n_networks, age_keys):
    metrics = run_tiny(tmp_path, name, *overrides)
    settings = metrics["settings"]
    assert len(settings) == n_networks * len(age_keys)
    assert [s["age_key"] for s in settings[: len(age_keys)]] == age_keys
    for s in settings:
        assert set(s["estimators"]) == names
        for score in s["estimators"].values():
            assert score["rmse_total"] > 0 and score["num_slots"] == 60
    assert (tmp_path / name / "metrics.json").is_file()
    assert (tmp_path / name / "checkpoint.pt").is_file()


def test_every_experiment_file_is_covered_and_documented():
    covered = {c[0] for c in CASES} | {"evaluate"}
    assert covered == set(EXPERIMENTS)
    for name in EXPERIMENTS:
        text = (ROOT / "conf" / "experiment" / f"{name}.yaml").read_text()
        assert text.startswith("# @package _global_"), name
        assert f"+experiment={name}" in text or name in (
            "fixed",
            "varying",
            "ablation_noage",
            "known_control",
        ), name


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("fig3_known_control", {"system": 2, "network.p": 3}),
        ("fig4_age_vs_noage", {"system": 2, "pq": 6, "estimator.use_age": 2}),
        ("fig5_noisy_age", {"system": 2, "network.p": 3}),
        ("fig6_fixed", {"system": 2, "pq": 6}),
        ("fig7_fixed", {"system": 2, "network.p": 3}),
        ("fig67_varying", {"system": 2}),
        ("networks", {"network/model": 3, "+pq": 2}),
    ],
)
def test_figure_sweeps_compose_at_every_point(name, expected):
    cfg = compose_cfg(f"+experiment={name}", hydra_cfg=True)
    params = dict(cfg.hydra.sweeper.params)
    assert set(params) == set(expected)
    settings = set()
    for key, values in params.items():
        options = sorted(p.stem for p in (ROOT / "conf" / "pq").glob("*.yaml"))
        values = options if values == "glob(*)" else values.split(",")
        assert len(values) == expected[key]
        for value in values:
            point = compose_cfg(f"+experiment={name}", f"{key}={value}")
            if key in ("pq", "network.p"):
                settings.add((point.network.p, point.network.q))
    if name in ("fig4_age_vs_noage", "fig6_fixed"):
        assert settings == {
            (0.01, 0.3),
            (0.1, 0.3),
            (0.297, 0.3),
            (0.01, 0.5),
            (0.3, 0.5),
            (0.499, 0.5),
        }
    if name in ("fig3_known_control", "fig5_noisy_age"):
        assert settings == {(0.01, 0.3), (0.1, 0.3), (0.297, 0.3)}


def test_evaluate_experiment_loads_a_checkpoint_and_does_not_train(tmp_path):
    trained = run_tiny(tmp_path, "fig5_noisy_age", "system=cartpole")
    ckpt = tmp_path / "fig5_noisy_age" / "checkpoint.pt"
    stamp = ckpt.stat().st_mtime_ns
    cfg = compose_cfg("+experiment=evaluate", f"checkpoint={ckpt}", "eval.age_keys=[age]")
    assert cfg.train.enabled is False and cfg.eval.checkpoint == str(ckpt)
    metrics = jobs.run(cfg, tmp_path / "eval")
    # the checkpoint's config (cartpole) wins over the command's default (linear vehicle) and
    # the same held-out episodes give the same numbers as the training run's own evaluation
    assert metrics["system"] == "cartpole" and metrics["run"]["trained_here"] is False
    assert metrics["run"]["checkpoint"] == str(ckpt)
    assert metrics["settings"][0]["estimators"] == trained["settings"][0]["estimators"]
    assert ckpt.stat().st_mtime_ns == stamp
    assert not (tmp_path / "eval" / "checkpoint.pt").exists()


def test_evaluate_experiment_needs_a_checkpoint():
    with pytest.raises(Exception, match="checkpoint"):
        cfg = compose_cfg("+experiment=evaluate")
        jobs.run(cfg, Path("unused"))


def test_multirun_of_an_experiment_restricted_from_the_command_line(tmp_path):
    sweep = tmp_path / "sweep"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "run.py"),
            "-m",
            "+experiment=fig5_noisy_age",
            *TINY,
            "system=linear_vehicle",
            "network.p=0.297",
            f"hydra.sweep.dir={sweep}",
        ],
        cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = sorted(sweep.glob("*/metrics.json"))
    assert len(runs) == 1  # the command line replaced the file's 2 x 3 sweep
    metrics = json.loads(runs[0].read_text())
    assert metrics["settings"][0]["network"] == {"mode": "fixed", "p": 0.297, "q": 0.3}
    assert [s["age_key"] for s in metrics["settings"]] == ["age", "noisy_age"]
