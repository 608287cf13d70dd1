"""The error bar of the online estimator: each estimator's empirical RMSE by age, measured
on held-out simulated episodes at evaluation time and written beside the checkpoint.

:func:`measure_error_tables` runs ``num_episodes`` episodes of ``episode_len`` slots on the
run's training network with the true age (seeded apart from training and from the scored
evaluation episodes), runs the LAA and the run's baselines over them (``filter_sequence``)
and bins every (episode, slot)'s squared error by the state-group age
(:func:`laa_rl.online.error_table.table_from_samples`). :func:`write_error_by_age` is the
evaluation job's hook: it writes ``error_by_age.json`` into the run directory and returns
the summary that ``metrics.json`` records under ``error_by_age``.

The table is an empirical error (how wrong the estimator was at that age, averaged over
the simulated traffic and trajectories), not a posterior; ``docs/online.md`` says how to
read it.
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import OmegaConf

from laa_rl import keys
from laa_rl.baselines import baseline_names, eval_estimators
from laa_rl.factories import make_policy, make_run_env, system_dims
from laa_rl.online.error_table import (
    ERROR_FILE_NAME,
    ErrorByAge,
    table_from_samples,
    write_error_file,
)
from laa_rl.settings import eval_settings
from laa_rl.systems.config import system_dt

#: added to ``seed + eval.seed_offset``: the error episodes are not the scored ones
ERROR_SEED_OFFSET = 7919
#: at most this many episodes (of ``eval.episode_len`` slots) are run for the tables
MAX_ERROR_EPISODES = 64


def measure_error_tables(
    cfg,
    laa,
    *,
    num_episodes: int,
    episode_len: int,
    seed: int,
    min_count: int = 1000,
) -> tuple[dict, dict[str, ErrorByAge]]:
    """``(header, {estimator name: table})`` for ``laa`` (``"laa"``; ``None``: baselines
    only) and the run's baselines on ``num_episodes x episode_len`` slots of the training
    network (true age), env and controls seeded ``seed``."""
    if num_episodes < 1 or episode_len < 1:
        raise ValueError(f"num_episodes={num_episodes} and episode_len={episode_len} must be >= 1")
    env = make_run_env(cfg, num_envs=num_episodes, seed=seed)
    dims = system_dims(env)
    system = OmegaConf.to_container(cfg.system, resolve=True)
    estimators = eval_estimators(laa, baseline_names(cfg), system, dims, [keys.AGE])
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = make_policy(cfg.get("policy"), env)
        td = env.rollout(episode_len, policy, break_when_any_done=False)
        truth = td.get(keys.MEASUREMENT)[..., : dims[1]].double()
        age = td.get(keys.AGE)[..., 0].round().long()
        tables = {}
        for (name, _), est in estimators.items():
            estimate = est.filter_sequence(_view_for(est, td.clone(False), dims[1]))
            sq_err = (estimate.get(est.out_key).double() - truth).pow(2)
            tables[name] = table_from_samples(
                sq_err, age, list(cfg.system.components), min_count=min_count
            )
    header = {
        "system": str(cfg.system.name),
        "components": [str(c) for c in cfg.system.components],
        "dt": system_dt(OmegaConf.to_container(cfg.system, resolve=True)),
        "network": OmegaConf.to_container(cfg.network, resolve=True),
        "age_key": keys.AGE,
        "num_episodes": int(num_episodes),
        "episode_len": int(episode_len),
        "seed": int(seed),
        "min_count": int(min_count),
    }
    return header, tables


def _view_for(est, td, target_dim: int):
    """A known-control filter in a run whose controls come over the network sees the
    applied control at control age 0 (as :mod:`laa_rl.scoring` gives it)."""
    age = td.get(keys.AGE)
    if getattr(est, "control_model", None) != "known" or not bool(age[..., 1].any()):
        return td
    applied = td.get(keys.MEASUREMENT)[..., target_dim:]
    received = td.get(keys.RECEIVED_MEASUREMENT)
    td.set(keys.RECEIVED_MEASUREMENT, torch.cat([received[..., :target_dim], applied], -1))
    td.set(keys.AGE, torch.stack([age[..., 0], torch.zeros_like(age[..., 0])], -1))
    return td


def write_error_by_age(cfg, laa, run_dir: str | Path) -> dict:
    """Measure the tables (``min(eval.num_episodes, MAX_ERROR_EPISODES)`` episodes of
    ``eval.episode_len`` slots) and write ``run_dir/error_by_age.json``; returns the
    summary for ``metrics.json``."""
    settings = eval_settings(cfg)
    seed = settings.env_seed(cfg.seed) + ERROR_SEED_OFFSET
    header, tables = measure_error_tables(
        cfg,
        laa,
        num_episodes=min(settings.num_episodes, MAX_ERROR_EPISODES),
        episode_len=settings.episode_len,
        seed=seed,
    )
    write_error_file(Path(run_dir) / ERROR_FILE_NAME, header, tables)
    return {
        "file": ERROR_FILE_NAME,
        "estimators": sorted(tables),
        "num_episodes": header["num_episodes"],
        "episode_len": header["episode_len"],
        "seed": seed,
        "meaning": "empirical RMSE per component by state-group age bin (not a posterior)",
    }
