"""``outputs/reference/models.json``: the index of the shipped models is complete, true to each
run's config, and every entry loads through the ``+experiment=evaluate`` path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

from laa_rl.runs.jobs import checkpoint_config, model_from_checkpoint

ROOT = Path(__file__).resolve().parents[1]
INDEX = ROOT / "outputs" / "reference" / "models.json"
PAPER_SETTINGS = {(0.01, 0.3), (0.1, 0.3), (0.297, 0.3), (0.01, 0.5), (0.3, 0.5), (0.499, 0.5)}
ENTRIES = json.loads(INDEX.read_text())


def test_index_covers_the_varying_and_six_fixed_models_of_both_systems():
    for system in ("linear_vehicle", "cartpole"):
        mine = [e for e in ENTRIES if e["system"] == system]
        assert any(e["network"] == {"mode": "varying"} for e in mine), system
        fixed = {
            (e["network"]["p"], e["network"]["q"])
            for e in mine
            if e["network"]["mode"] == "fixed" and e["use_age"] and not e["known_control"]
        }
        assert fixed >= PAPER_SETTINGS, (system, PAPER_SETTINGS - fixed)


@pytest.mark.parametrize("entry", ENTRIES, ids=[e["name"] for e in ENTRIES])
def test_entry_matches_its_run_and_loads_as_evaluate_would(entry):
    checkpoint = ROOT / entry["checkpoint"]
    assert checkpoint.is_file() and not Path(entry["checkpoint"]).is_absolute()
    assert entry["command"].endswith(f"checkpoint={entry['checkpoint']}")
    stored = yaml.safe_load((checkpoint.parent / ".hydra" / "config.yaml").read_text())
    assert entry["system"] == stored["system"]["name"]
    assert entry["use_age"] == stored["estimator"]["use_age"]
    assert entry["known_control"] == stored["age"]["known_control"]
    assert entry["network"]["mode"] == stored["network"]["mode"]
    if entry["network"]["mode"] == "fixed":
        assert (entry["network"]["p"], entry["network"]["q"]) == (
            stored["network"]["p"],
            stored["network"]["q"],
        )
    command = ["+experiment=evaluate", f"checkpoint={checkpoint}", "eval=tiny"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=command)
    cfg, ckpt = checkpoint_config(cfg, command)
    laa = model_from_checkpoint(cfg, ckpt)
    assert cfg.system.name == entry["system"] and laa.use_age == entry["use_age"]


def test_the_first_varying_entry_runs_from_its_command(tmp_path):
    entry = next(e for e in ENTRIES if e["network"] == {"mode": "varying"})
    args = entry["command"].split()[2:]  # after "python3 scripts/run.py"
    cmd = [sys.executable, str(ROOT / "scripts" / "run.py"), *args, "eval=tiny"]
    cmd.append(f"hydra.run.dir={tmp_path}")
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, timeout=300)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["run"]["system"] == entry["system"]
