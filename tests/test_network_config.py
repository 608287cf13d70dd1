"""The network/model config group: each model composes and builds, the default adds
nothing to the config, bad settings are refused before any work naming them, and
scripts/run.py trains and evaluates on another model with eval.networks of mixed models."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from laa_rl.envs import make_network
from laa_rl.network import MODELS
from laa_rl.runs.validate import validate_config
from tests.test_run import TINY, run_script

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
MODEL_FILES = sorted(p.stem for p in (ROOT / "conf" / "network" / "model").glob("*.yaml"))


def cfg_of(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, "logger.backend=none", *overrides])


def test_every_model_has_a_config_and_back():
    assert sorted(MODELS) == MODEL_FILES


@pytest.mark.parametrize("name", MODEL_FILES)
@pytest.mark.parametrize("network", ["fixed", "varying"])
def test_each_model_config_builds_its_model(name, network, monkeypatch):
    monkeypatch.chdir(ROOT)  # the trace config's path is relative to the repo root
    cfg = cfg_of(f"network={network}", f"network/model={name}")
    transform = make_network(OmegaConf.to_container(cfg.network, resolve=True), seed=0)
    assert type(transform.model) is MODELS[name]


def test_the_default_network_config_is_unchanged():
    assert OmegaConf.to_container(cfg_of().network) == {"mode": "fixed", "p": 0.1, "q": 0.3}
    assert make_network(OmegaConf.to_container(cfg_of().network), seed=0).model is None


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["network/model=blocking", "network.model.loss=1.5"], "loss must be a number in [0, 1]"),
        (["network/model=fcfs", "network.model.buffer=0"], "buffer must be an int >= 1, got 0"),
        (["network/model=fcfs", "network.model.loss=true"], "got True"),
        (
            [
                "network/model=random_delay",
                "network.model.distribution=pmf",
                "network.model.pmf=[0.5,0.4]",
            ],
            "pmf must sum to 1",
        ),
        (["network/model=trace", "network.model.path=/no/such.csv"], "/no/such.csv"),
    ],
)
def test_bad_model_settings_are_refused_naming_them(overrides, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        validate_config(cfg_of(*overrides))


def test_run_trains_and_evaluates_on_another_model_and_mixed_eval_networks(tmp_path):
    run_dir = tmp_path / "run"
    networks = (
        "eval.networks=[{mode:fixed,p:0.1,q:0.3},"
        "{mode:fixed,p:0.3,q:0.5,model:{_target_:laa_rl.network.FixedDelay,delay:[1,4]}}]"
    )
    proc = run_script(
        *TINY,
        "network/model=lcfs_preemptive",
        "network.model.loss=0.1",
        networks,
        f"hydra.run.dir={run_dir}",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    labels = [s["label"] for s in metrics["settings"]]
    assert labels == ["p=0.1,q=0.3 age", "p=0.3,q=0.5 FixedDelay age"]
    assert metrics["run"]["train_network"]["model"]["_target_"] == "laa_rl.network.LCFSPreemptive"
    assert set(metrics["settings"][1]["estimators"]) >= {"laa", "hold"}
