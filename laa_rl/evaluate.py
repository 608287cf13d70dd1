"""Evaluation from a config: the run's estimators on held-out episodes -> ``metrics.json``.

The scoring engine (one batched rollout, every estimator over the recorded sequence, the
RMSE and its interval) is :mod:`laa_rl.scoring`; the baselines are built by
:mod:`laa_rl.baselines` (``BASELINES``, ``make_baseline``, ``eval_estimators``); a metrics
dict prints as a table with :func:`laa_rl.figures.metrics_table.table_from_metrics`. Import each
name from its own module.

From a config (:func:`evaluate_config`, what ``scripts/run.py`` calls)
---------------------------------------------------------------------
Per network setting of ``eval.networks`` (default: the training network) there is ONE rollout
pass of ``eval.num_episodes x eval.episode_len`` slots in which every estimator of the run
(the LAA and ``eval.baselines``) runs once per age key of ``eval.age_keys``: ``age`` (true
age) and/or ``noisy_age`` (the age layer's: by default each received packet's delay D is
estimated once as ``D x U(0, 2) + N(0, (0.1 D)^2)``, then grows by one a slot, see
``age.noisy_age_model``; a key of its own: it reaches only the estimators built with it,
never the ground truth ``y(t)`` or the true age). All of them thus see the same
trajectories, packets and controls.
``metrics.json`` holds one ``settings`` entry per (network, age key), ``eval`` (budget,
seed, wall seconds) and ``run`` (what the LAA is: system, training network, age, control),
which :mod:`laa_rl.figures.report` reads to draw the paper's figures.

Cost: the UKF's work grows with the age (each packet is propagated from its stamp), so heavy
load costs more; memory is the recorded inputs, linear in episodes x slots. The memory and
the wall times of an ``eval=paper`` pass (``python benchmarks/bench.py eval``) are in
``benchmarks/README.md``.

Evaluating a checkpoint (``train.enabled=false``, ``+experiment=evaluate``):
:func:`config_for_checkpoint` rebuilds the run's model-defining sections (system, policy,
network, age, estimator, train, seed) from the config stored in the checkpoint and keeps this
command's ``eval``, ``device``, ``num_threads`` and ``logger``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import torch
from omegaconf import OmegaConf
from tensordict.nn import TensorDictModuleBase

from laa_rl.baselines import baseline_names, eval_estimators
from laa_rl.factories import make_policy, make_run_env, system_dims
from laa_rl.scoring import (
    EstimatorScore,
    evaluate,
)
from laa_rl.settings import eval_settings
from laa_rl.storage.rundir import MODEL_SECTIONS

__all__ = [
    "config_for_checkpoint",
    "evaluate_config",
    "evaluate_network",
    "network_label",
    "noisy_age_model",
    "run_info",
]


def network_label(network: Mapping) -> str:
    """Short label of a network setting, e.g. ``p=0.1,q=0.3`` or ``varying``."""
    model = network.get("model")
    suffix = ""
    if isinstance(model, Mapping) and "_target_" in model:
        suffix = " " + str(model["_target_"]).rsplit(".", 1)[-1]
    if network.get("mode", "fixed") == "fixed":
        return f"p={network['p']:g},q={network['q']:g}{suffix}"
    return f"{network.get('mode')}{suffix}"


def evaluate_network(
    cfg,
    laa: TensorDictModuleBase | None,
    network: Mapping,
    *,
    names: Sequence[str],
    age_keys: Sequence[str],
    defer: bool = True,
) -> tuple[dict[str, dict[str, EstimatorScore]], float]:
    """All estimators x age keys on one network setting, in one batched rollout pass.

    Returns ``({age_key: {name: score}}, wall seconds)``. Every estimator and age key sees the
    same trajectories, packets and controls; the noisy age is a separate key of the age
    layer, so it reaches only the estimators built with it, never the truth or the true age.
    """
    settings = eval_settings(cfg)
    system = OmegaConf.to_container(cfg.system, resolve=True)
    sub = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    sub.network = dict(network)  # replaced, not merged: a varying training network has other keys
    sub.age.noisy_age_model = noisy_age_model(cfg)
    eval_seed = settings.env_seed(cfg.seed)
    env = make_run_env(sub, num_envs=settings.num_episodes, seed=eval_seed)
    estimators = eval_estimators(laa, names, system, system_dims(env), age_keys)
    by_label = {f"{name}@{age_key}": est for (name, age_key), est in estimators.items()}
    start = time.perf_counter()
    with torch.random.fork_rng(devices=[]):  # controls independent of training
        torch.manual_seed(eval_seed)
        scores = evaluate(
            env,
            by_label,
            num_slots=settings.episode_len,
            components=list(cfg.system.components),
            defer=defer,
            driver=make_policy(cfg.get("policy"), env),
        )
    seconds = time.perf_counter() - start
    by_age: dict[str, dict[str, EstimatorScore]] = {age_key: {} for age_key in age_keys}
    for name, age_key in estimators:
        by_age[age_key][name] = scores[f"{name}@{age_key}"]
    return by_age, seconds


def noisy_age_model(cfg) -> str:
    """The noisy-age model the evaluation draws ``noisy_age`` with: ``eval.noisy_age_model``,
    or (null, the default) the run's own ``age.noisy_age_model``, i.e. the model it was
    trained with. The age model is a property of the test, not of the LAA, so a checkpoint
    trained with one can be tested with the other."""
    model = eval_settings(cfg).noisy_age_model
    return str(model if model is not None else cfg.age.get("noisy_age_model", "per_packet"))


def run_info(cfg) -> dict:
    """What a run's LAA is (for collecting runs into figures): system, training network,
    use of age, known control, parameterisation, seed, checkpoint evaluated."""
    return {
        "system": str(cfg.system.name),
        "train_network": OmegaConf.to_container(cfg.network, resolve=True),
        "use_age": bool(cfg.estimator.use_age),
        "known_control": bool(cfg.age.get("known_control", False)),
        "parameterisation": str(cfg.estimator.parameterisation),
        "trained_here": bool(cfg.train.enabled),
        "checkpoint": eval_settings(cfg).checkpoint,
        "seed": int(cfg.seed),
    }


def evaluate_config(cfg, laa) -> dict:
    """Evaluate ``laa`` and the configured baselines on held-out episodes (``cfg.eval``).

    For every network setting in ``eval.networks`` (default: the training network), one
    batched loop runs ``eval.num_episodes`` episodes of ``eval.episode_len`` slots with every
    estimator side by side, one instance per age key of ``eval.age_keys`` (``age``: the true
    age; ``noisy_age``: the paper's noisy age, which only the estimators read). The env stack
    and, in a forked RNG, the controls are seeded ``seed + eval.seed_offset`` (never a
    training seed), so every estimator, age key and run with the same seed sees the same
    episodes. ``laa=None`` scores the baselines only.

    Returns the ``metrics.json`` dict: ``settings`` holds one entry per (network, age key)
    with ``label``, ``network``, ``age_key``, ``seconds`` (wall time of the shared pass) and
    ``estimators`` (``{name: EstimatorScore.as_dict()}``); ``eval`` the budget; ``run``
    :func:`run_info`.
    """
    budget = eval_settings(cfg)  # resolved in the whole config: a model's dt is ${system...}
    training = cfg.network
    if OmegaConf.is_config(training):
        training = OmegaConf.to_container(training, resolve=True)
    networks = budget.networks if budget.networks is not None else [training]
    age_keys = list(budget.age_keys)
    names = baseline_names(cfg)
    settings = []
    total = 0.0
    for network in networks:
        network = OmegaConf.to_container(OmegaConf.create(network), resolve=True)
        by_age, seconds = evaluate_network(cfg, laa, network, names=names, age_keys=age_keys)
        total += seconds
        for age_key, scores in by_age.items():
            settings.append(
                {
                    "label": f"{network_label(network)} {age_key}",
                    "network": network,
                    "age_key": age_key,
                    "noisy_age_model": noisy_age_model(cfg) if age_key == "noisy_age" else None,
                    "seconds": seconds,
                    "estimators": {k: v.as_dict() for k, v in scores.items()},
                }
            )
    return {
        "system": str(cfg.system.name),
        "settings": settings,
        "eval": {
            "num_episodes": budget.num_episodes,
            "episode_len": budget.episode_len,
            "seed": budget.env_seed(cfg.seed),
            "age_keys": age_keys,
            "baselines": names,
            "seconds": total,
        },
        "run": run_info(cfg),
    }


def config_for_checkpoint(cfg, stored: Mapping | None):
    """The config to evaluate a checkpoint with: ``stored`` (the config saved in the
    checkpoint) for the model-defining sections (:data:`laa_rl.storage.rundir.MODEL_SECTIONS`:
    the system, the controls, the training network and age, the estimator, the training, the
    seed), this command's ``cfg`` for the rest (``eval`` above all); ``train.enabled`` stays
    false. ``stored=None``: ``cfg`` unchanged.
    """
    if stored is None:
        return cfg
    merged = OmegaConf.to_container(cfg, resolve=True)
    for section in MODEL_SECTIONS:
        if section in stored:
            merged[section] = stored[section]
    merged["train"] = {**dict(merged["train"]), "enabled": False}
    return OmegaConf.create(merged)
