"""A system config may tune how the LAA learns on its plant (docs/systems.md, "A system's
own training settings"): ``conf/system/pendulum.yaml`` sets ``train`` and ``estimator``
keys over every preset, a command-line key still wins, and the other systems keep the
presets as they are."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
#: conf/system/pendulum.yaml as written (the truth the composed configs are held to)
PENDULUM = OmegaConf.to_container(OmegaConf.load(CONF / "system" / "pendulum.yaml"))
TUNED = ("train", "estimator")


def _compose(*overrides: str):
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("config", list(overrides))


def _group(group: str, name: str) -> dict:
    """A group file's own keys, its ``defaults`` chain followed (quick <- medium)."""
    node = OmegaConf.to_container(OmegaConf.load(CONF / group / f"{name}.yaml"))
    out: dict = {}
    for parent in node.pop("defaults", []):
        if parent != "_self_":
            out.update(_group(group, parent))
    return {**out, **node}


def test_the_pendulum_file_holds_the_system_and_its_tuning():
    assert set(PENDULUM) == {"system", *TUNED}
    assert PENDULUM["system"]["env_name"] == "Pendulum-v1"
    # the tuning leaves the budget alone: a preset means the same frames and updates
    budget = {"episodes", "episode_len", "num_envs", "updates_per_step", "batch_size"}
    assert PENDULUM["train"] and not budget & set(PENDULUM["train"])


@pytest.mark.parametrize("preset", ["quick", "medium"])
def test_the_pendulum_tuning_wins_over_the_presets(preset):
    cfg = _compose(f"train={preset}", "system=pendulum")
    assert cfg.system.name == "pendulum" and cfg.system.env_name == "Pendulum-v1"
    assert "train" not in cfg.system and "estimator" not in cfg.system
    presets = {"train": _group("train", preset), "estimator": _group("estimator", "laa")}
    for section in TUNED:
        want = {**presets[section], **PENDULUM[section]}
        got = OmegaConf.to_container(cfg[section], resolve=False)
        assert {k: got[k] for k in want} == want, section
    assert cfg.train.episodes == presets["train"]["episodes"]  # medium: 8x quick's


def test_a_command_line_key_wins_over_the_tuning():
    lr = PENDULUM["train"]["lr"]
    cfg = _compose("system=pendulum", f"train.lr={lr / 3}", "estimator.hidden_size=16")
    assert cfg.train.lr == pytest.approx(lr / 3)
    assert cfg.estimator.hidden_size == 16
    assert cfg.train.weight_decay == PENDULUM["train"]["weight_decay"]  # the rest stays


def test_an_experiment_wins_over_the_tuning(tmp_path):
    """``+experiment=`` files are merged after the defaults list: an experiment of a user's
    (on Hydra's search path) that sets a tuned key keeps its value on the pendulum."""
    (tmp_path / "experiment").mkdir()
    (tmp_path / "experiment" / "mine.yaml").write_text(
        "# @package _global_\ntrain:\n  lr: 0.0123\n"
    )
    cfg = _compose(f"hydra.searchpath=[file://{tmp_path}]", "system=pendulum", "+experiment=mine")
    assert cfg.train.lr == pytest.approx(0.0123)
    assert cfg.estimator.hidden_size == PENDULUM["estimator"]["hidden_size"]


@pytest.mark.parametrize("system", ["linear_vehicle", "cartpole", "gym"])
def test_the_other_systems_keep_the_presets(system):
    cfg = _compose(f"system={system}")
    for section, preset in (
        ("train", _group("train", "quick")),
        ("estimator", _group("estimator", "laa")),
    ):
        got = OmegaConf.to_container(cfg[section], resolve=False)
        assert {k: got[k] for k in preset} == preset, section
