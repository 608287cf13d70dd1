"""The random streams a checkpoint saves: each stateful part names its own generators."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv
from torchrl.envs.custom import PendulumEnv

from laa_rl.envs import make_env
from laa_rl.rng import env_generators, rng_state, set_rng_state
from laa_rl.transforms import ActionNetworkTransform

NETWORK = {"mode": "fixed", "p": 0.3, "q": 0.5}


class TwoStreams(Transform):
    """A transform keeping its streams under attribute names of its own."""

    def __init__(self) -> None:
        super().__init__()
        self.stream_a, self.stream_b = torch.Generator(), torch.Generator()

    def generators(self) -> dict[str, torch.Generator]:
        return {"a": self.stream_a, "b": self.stream_b}


def test_the_stack_names_the_system_queue_and_noisy_age_streams():
    env = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=2, seed=0)
    env.reset()  # builds the transforms' lazily created generators
    found = env_generators(env)
    network, age = env.transform[0], env.transform[1]
    assert found == {
        "transform.0.queue": network.queue.generator,
        "transform.1.noisy_age": age.generator,
        "base_env.rng": env.base_env.rng,
    }


def test_the_action_channel_names_its_network_stream():
    env = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=2, seed=0)
    env.append_transform(ActionNetworkTransform(1.0, 0.6, seed=2))
    env.reset()
    found = env_generators(env)
    assert found["transform.3.network"] is env.transform[3].network.generator
    assert len(found) == 4  # system, queue, noisy age, action channel


def test_a_part_names_its_streams_whatever_its_attributes_are_called():
    inner = TransformedEnv(PendulumEnv(seed=0), Compose(InitTracker(), TwoStreams()))
    env = TransformedEnv(inner, TwoStreams(), auto_unwrap=False)  # kept nested
    found = env_generators(env)
    assert set(found) == {
        "transform.a",
        "transform.b",
        "base_env.transform.1.a",
        "base_env.transform.1.b",
        "base_env.base_env.rng",  # PendulumEnv's own generator, by TorchRL's convention
    }
    assert found["transform.a"] is env.transform.stream_a


def test_restored_streams_replay_the_draws_in_a_fresh_stack():
    env = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=2, seed=0)
    env.reset()
    saved = rng_state(env)
    first = env.rollout(20, break_when_any_done=False)
    resumed = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=2, seed=1)
    resumed.reset()  # builds the streams, as a resumed run does, then restores them
    set_rng_state(saved, resumed)
    torch.testing.assert_close(resumed.rollout(20, break_when_any_done=False), first)


def test_a_checkpoint_of_other_streams_is_refused():
    env = make_env({"name": "linear_vehicle"}, NETWORK, num_envs=2, seed=0)
    saved = rng_state(env)  # before the reset: the system's stream only
    env.reset()
    with pytest.raises(ValueError, match="do not match"):
        set_rng_state(saved, env)
