"""What a TorchRL user copies must keep working: the examples run (at a tiny budget), and the
docstring examples of the transforms, the envs, the systems and the queue."""

from __future__ import annotations

import doctest
import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

import laa_rl.envs
import laa_rl.network.queue
import laa_rl.systems.cartpole
import laa_rl.systems.linear_vehicle
import laa_rl.transforms.age
import laa_rl.transforms.network

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # (dataclasses look their module up while it loads)
    spec.loader.exec_module(module)
    return module


def test_networked_sac_example_trains_and_evaluates_three_agents(capsys):
    module = load("pendulum_networked_sac")
    results = module.main(["--tiny", "--p", "0.3", "--q", "0.4", "--seeds", "0", "0"])
    assert list(results) == ["undelayed", "delayed", "delayed + age"]
    # Pendulum's cost per slot is at most pi^2 + 0.1 * 8^2 + 0.001 * 2^2 (about 16.27)
    bound = module.TINY.eval_steps * (math.pi**2 + 0.1 * 8**2 + 0.001 * 2**2)
    for first, again in results.values():
        assert math.isfinite(first) and -bound <= first <= 0
        assert first == again  # the same seed twice: the same training and evaluation
    assert len({returns[0] for returns in results.values()}) == 3  # three different agents
    out = capsys.readouterr().out
    assert "mean age 7.21 slots" in out  # 1/p + 1/q - 2 + p^2 (1 - q) / (q^2 (q - p))
    assert out.count("mean return") == 3


def test_delayed_agent_sees_the_held_observation_its_age_and_the_actions_since():
    module = load("pendulum_networked_sac")
    history = 4
    env = module.make_env(0.3, 0.4, history)
    env.set_seed(0)
    actor, qvalue = module.make_agent(env, module.AGENT_INPUTS["delayed + age"], hidden=8)
    assert set(actor.in_keys) == {"received_measurement", "past_actions", "age"}
    assert set(qvalue.in_keys) == {"action", "observation", *actor.in_keys}

    td = env.rollout(250, actor, break_when_any_done=False)  # crosses the reset at 200
    slot, age = td["slot"][:, 0], td["age"][:, 0].long()
    action = td["action"][:, 0]
    assert td["action"].shape == (250, 1) and (action.abs() <= 2).all()
    assert age.max() > history  # the network holds observations for long enough
    for t in range(250):
        start = t - int(slot[t])  # the index of this episode's first slot
        # the held observation is the one taken age slots ago, in this episode
        assert torch.equal(td["received_measurement"][t], td["observation"][t - age[t]])
        # past_actions: the newest last; zeros before the episode began
        taken = action[max(start, t - history) : t]
        padding = torch.zeros(history - len(taken))
        assert torch.equal(td["past_actions"][t], torch.cat([padding, taken]))
    assert "state_action_value" in qvalue(td)


DOCTESTED = [
    laa_rl.transforms.network,
    laa_rl.transforms.age,
    laa_rl.envs,
    laa_rl.systems.linear_vehicle,
    laa_rl.systems.cartpole,
    laa_rl.network.queue,
]


@pytest.mark.parametrize("module", DOCTESTED, ids=lambda module: module.__name__)
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
