"""Which jobs train as one ensemble, and on which clock.

Jobs batch when their resolved configs differ only in :data:`MEMBER_SETTINGS` (and
``eval``) and their episode plans fit one clock (:func:`batch_key`); :func:`make_plan`
gives the group's :class:`Plan`; :func:`group_seed` the shared collection's seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig

from laa_rl.episodes import chunk_lengths, episode_plan
from laa_rl.factories import config_dict
from laa_rl.settings import TrainSettings

COLLECT_MODES = ("shared", "separate")
#: the settings the models of one ensemble may differ in
MEMBER_SETTINGS = ("network.p", "network.q", "seed")


# --------------------------------------------------------------------------- grouping
def batch_key(cfg: DictConfig) -> tuple:
    """What must be equal for two jobs to train as one ensemble: the resolved config less
    ``network.p``, ``network.q``, ``seed``, ``eval`` and ``hydra``; of the episode plans
    (which the network's mean age can lengthen), the total slots and, unless ``chunk_len``
    divides the episodes, their length (:class:`Plan`)."""
    flat = config_dict(cfg)
    flat.pop("hydra", None)
    flat.pop("eval", None)
    flat.pop("seed", None)
    network = dict(flat.get("network", {}))
    network.pop("p", None)
    network.pop("q", None)
    flat["network"] = network
    return (repr(sorted(_flatten(flat).items())), _plan_key(cfg))


def unbatchable_reason(cfg: DictConfig) -> str | None:
    """Why a job cannot train in an ensemble (``None``: it can)."""
    if not cfg.train.enabled:
        return "it evaluates a checkpoint (train.enabled=false): nothing to train"
    if cfg.train.replay != "transition":
        return f"train.replay={cfg.train.replay!r}: the ensemble replays transitions only"
    if cfg.train.init_from:
        return "train.init_from is set: it starts from its own checkpoint"
    mode = cfg.network.get("mode", "fixed")
    if mode != "fixed":
        return f"network.mode={mode!r}: the ensemble trains on fixed networks (each model its p, q)"
    return None


def check_batchable(cfgs: Sequence[DictConfig]) -> None:
    """``ValueError`` naming the first job that cannot join the first one's ensemble."""
    for i, cfg in enumerate(cfgs):
        reason = unbatchable_reason(cfg)
        if reason:
            raise ValueError(f"job {i} cannot train in an ensemble: {reason}")
        if batch_key(cfg) != batch_key(cfgs[0]):
            diff = _differences(cfgs[0], cfg)
            raise ValueError(
                f"job {i} differs from job 0 in more than {', '.join(MEMBER_SETTINGS)}: "
                f"{diff or 'its episode plan (the network mean age lengthens episodes)'}"
            )


def _differences(a: DictConfig, b: DictConfig) -> list[str]:
    fa, fb = _flatten(config_dict(a)), _flatten(config_dict(b))
    skip = set(MEMBER_SETTINGS)
    return sorted(
        k
        for k in fa.keys() | fb.keys()
        if fa.get(k) != fb.get(k) and k not in skip and not k.startswith(("hydra.", "eval."))
    )


def _flatten(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: repr(value)}


def group_seed(seeds: Sequence[int]) -> int:
    """The shared collection's seed: one 62-bit draw of ``numpy.random.SeedSequence(seeds)``."""
    state = np.random.SeedSequence([int(s) for s in seeds]).generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(2))


@dataclass
class Plan:
    """The slots of an ensemble: each model's episodes (its lone run's plan) on one clock.

    ``chunks``: the chunk lengths, in slots, every model collects in (its lone run's);
    ``episode_lens[k]`` / ``rounds[k]``: model k's episodes. Every model has the same
    ``total_slots``; where the episode lengths differ, ``chunk_len`` divides each of them, so
    every model resets on a chunk boundary (its envs alone: a partial reset). A *sync
    point* is a slot where every model ends a round: checkpoints are written there.
    """

    episode_lens: list[int]
    rounds: list[int]
    chunks: list[int]

    @property
    def total_slots(self) -> int:
        return self.episode_lens[0] * self.rounds[0]

    def resets(self, slot: int) -> list[bool]:
        """Which models start an episode at ``slot``."""
        return [slot % length == 0 for length in self.episode_lens]


def make_plan(cfgs: Sequence[DictConfig]) -> Plan:
    """The :class:`Plan` of configs that :func:`check_batchable` accepts."""
    plans = [episode_plan(c.train, config_dict(c.network)) for c in cfgs]
    lens, rounds = [p[0] for p in plans], [p[1] for p in plans]
    chunk_len = int(cfgs[0].train.chunk_len)
    if len(set(lens)) == 1:
        chunks = list(chunk_lengths(lens[0], chunk_len)) * rounds[0]
    else:
        chunks = [chunk_len] * (lens[0] * rounds[0] // chunk_len)
    return Plan(lens, rounds, chunks)


def _plan_key(cfg: DictConfig) -> tuple:
    """What of the episode plan must agree across an ensemble: the total slots and, unless
    ``chunk_len`` divides the episodes, their length."""
    train = TrainSettings.from_config(cfg.train)
    length, rounds = episode_plan(train, config_dict(cfg.network))
    aligned = length % train.chunk_len == 0
    return (length * rounds, "chunk_len divides the episodes" if aligned else length)
