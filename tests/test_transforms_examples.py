"""The examples run (at a tiny budget): what a TorchRL user copies must keep working."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # (dataclasses look their module up while it loads)
    spec.loader.exec_module(module)
    return module


def test_networked_sac_example_trains_and_evaluates_three_agents(capsys):
    module = load("pendulum_networked_sac")
    results = module.main(["--tiny", "--p", "0.3", "--q", "0.4"])
    assert set(results) == {"undelayed", "delayed", "delayed + age"}
    # a tiny evaluation: 20 slots of Pendulum cost between 0 and 20 * 16.3 per slot
    assert all(math.isfinite(r) and -20 * 16.3 <= r <= 0 for r in results.values())
    out = capsys.readouterr().out
    assert "mean age 7.2 slots" in out and "delayed + age" in out


def test_sac_agent_with_age_reads_the_age_layer():
    module = load("pendulum_networked_sac")
    env = module.make_env(0.3, 0.4)
    actor, qvalue = module.make_agent(env, module.AGENT_INPUTS["delayed + age"], hidden=8)
    assert set(actor.in_keys) == {"received_measurement", "age"}
    td = env.rollout(5, actor)
    assert td["action"].shape == (5, 1) and (td["action"].abs() <= 2).all()
    assert "state_action_value" in qvalue(td)
