"""How a training run lays out its slots: the episode plan, the chunks of a round, and the
warm-up rollout that fits the LAA's scales.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase

from laa_rl.envs import network_model
from laa_rl.factories import make_policy, make_run_env
from laa_rl.network import average_age
from laa_rl.settings import SCALING_SEED_OFFSET, TrainSettings


def episode_plan(train: TrainSettings | Mapping, network: Mapping) -> tuple[int, int]:
    """``(episode_len, rounds)`` of a run: ``train.episode_len`` and
    ``ceil(train.episodes / train.num_envs)`` rounds, unless episodes must be longer.

    Episodes must be at least :func:`needed_episode_len` slots: a minimum of the system's
    (``train.episode_len_min``) or of the network's mean age. They are then made longer and
    fewer, keeping the batched slots (``rounds * episode_len``), hence the frames and the
    gradient updates, as planned: ``rounds`` becomes the largest count whose episodes are
    long enough (at least 1, so episodes reach at most ``rounds * episode_len`` slots).
    ``train``: the settings, or a ``train`` section they are built from.
    """
    train = TrainSettings.from_config(train)
    episode_len, rounds = train.episode_len, train.rounds
    needed = needed_episode_len(train, network)
    if needed <= episode_len:
        return episode_len, rounds
    batched_slots = rounds * episode_len
    rounds = max(1, batched_slots // needed)
    return batched_slots // rounds, rounds


def needed_episode_len(train: TrainSettings, network: Mapping) -> int:
    """The shortest training episode a run needs, in slots (0: no minimum): the larger of

    - ``train.episode_len_min`` (by default ``system.min_train_episode_len``: the cartpole's
      explicit Euler adds energy, so its test's late slots reach states that short episodes
      never show; null: none), and
    - on a fixed network, its stationary mean age (:func:`laa_rl.network.average_age`) times
      ``train.episode_len_mean_ages`` (heavy load, p close to q: 233 slots at p = 0.297,
      q = 0.3; 500-9900 at q = 0.007: short episodes would train only on the transient
      from the reset, never on the ages they are tested on; null: off; a varying network
      has no single mean age; per-env p, q lists: the largest of their mean ages).
    """
    needed = train.episode_len_min or 0
    factor = train.episode_len_mean_ages
    if factor is not None and network.get("mode", "fixed") == "fixed":
        mean_age = _mean_age(network)
        if mean_age is not None:  # a model without theory (a trace, random delays): none
            needed = max(needed, math.ceil(factor * mean_age))
    return needed


def _mean_age(network: Mapping) -> float | None:
    """The fixed network's stationary mean age in slots, where theory gives it."""
    model = network_model(network.get("model"))
    if model is None:
        # per-env lists: the longest mean age decides (one episode length for the batch)
        p, q = (torch.as_tensor(network[k], dtype=torch.float64) for k in ("p", "q"))
        return float(torch.as_tensor(average_age(p, q)).max())
    return model.mean_age(network["p"], network["q"])


def chunk_lengths(episode_len: int, chunk_len: int) -> Iterator[int]:
    """The lengths of the chunks a round of ``episode_len`` slots is collected in:
    ``chunk_len`` each, the last one shorter if ``chunk_len`` does not divide it."""
    done = 0
    while done < episode_len:
        step = min(chunk_len, episode_len - done)
        yield step
        done += step


def scaling_rollout(cfg: DictConfig, train: TrainSettings | None = None) -> TensorDictBase:
    """The warm-up that fits the LAA's scales: ``train.scaling_envs`` episodes of
    ``train.scaling_warmup`` slots under the run's controls (``policy``), on its own env
    stack; ``train``: the run's settings (default: built from ``cfg.train``).

    Its size is its own, not the training run's (``num_envs`` is 1 in the paper preset), so
    every preset fits the same scales for a system and network; its seed (env and controls)
    is derived from the run's seed and kept apart from the training and evaluation streams.
    """
    train = TrainSettings.from_config(cfg.train if train is None else train)
    envs, slots = train.scaling_envs, train.scaling_warmup
    seed = int(cfg.seed) + SCALING_SEED_OFFSET
    env = make_run_env(cfg, num_envs=envs, seed=seed)
    # the random controls draw from torch's global RNG: a forked, seeded one keeps the
    # warm-up a function of the seed alone and leaves the training stream untouched
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        policy = make_policy(cfg.get("policy"), env)
        return env.rollout(max(slots, 2), policy, break_when_any_done=False)
