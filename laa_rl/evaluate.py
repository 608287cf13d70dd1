"""Run several estimators side by side on the same episodes and score them.

One batched loop drives ``E`` episodes at once (``batch_size=[E]``); the driver
(``RandomPolicy`` by default) draws the controls, then the env steps; the estimators' inputs
are recorded. Every estimator then runs once over the recorded sequence
(``filter_sequence``; each has its own ``out_key``), and is scored::

    td = env.reset()
    for t in range(num_slots):
        td = driver(td); record(td)                  # y~(t), ages, received, is_init, y(t)
        td = step_mdp(env.step(td))
    for est in estimators:
        sum over t of (y^_k(t) - y(t)[:target_dim])^2 per episode and component

An estimator without a whole-sequence path (``fast_sequence`` false), or every estimator with
``defer=False``, is stepped inside the loop instead (``TensorDictSequential(estimators,
driver)``) and its squared errors accumulate online; both give the same scores.

Metrics (per estimator)
-----------------------
With ``e_i(t) = y^_i(t) - y_i(t)`` and ``MSE_{k,i} = (1/T) sum_t e_i(t)^2`` in episode ``k``:

* ``rmse_components[i] = sqrt(mean_k MSE_{k,i})`` in the unit of component ``i``;
* ``rmse_total = sqrt(mean_k sum_i MSE_{k,i})``: the paper's estimation error, the square root
  of the average squared measurement residual ``e^T e`` (so ``total^2 = sum_i comp_i^2``);
* ``*_ci95``: a 95% interval over episodes, ``sqrt(m +- 1.96 s / sqrt(E))`` with ``m``, ``s``
  the mean and standard deviation of the per-episode mean squared error (lower end clamped
  at 0); episodes are i.i.d., so this is the normal interval of the mean mapped through
  the square root.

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
which :mod:`laa_rl.report` reads to draw the paper's figures.

Cost: the UKF's work grows with the age (each packet is propagated from its stamp), so heavy
load costs more; memory is the recorded inputs, about 110 bytes per episode-slot. The wall
times of an ``eval=paper`` pass (``python benchmarks/bench.py eval``) are in
``benchmarks/README.md``.

Evaluating a checkpoint (``train.enabled=false``, ``+experiment=evaluate``):
:func:`config_for_checkpoint` rebuilds the run's model-defining sections (system, network,
age, estimator, train, seed) from the config stored in the checkpoint and keeps this
command's ``eval``, ``device``, ``num_threads`` and ``logger``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import RandomPolicy, step_mdp

from laa_rl import keys

Z95 = 1.959963984540054


@dataclass
class EstimatorScore:
    """RMSE of one estimator over a set of episodes (units of the components)."""

    rmse_total: float
    rmse_total_ci95: tuple[float, float]
    rmse_components: dict[str, float]
    rmse_components_ci95: dict[str, tuple[float, float]]
    num_episodes: int
    num_slots: int

    def as_dict(self) -> dict:
        """JSON-friendly dict."""
        return {
            "rmse_total": self.rmse_total,
            "rmse_total_ci95": list(self.rmse_total_ci95),
            "rmse_components": self.rmse_components,
            "rmse_components_ci95": {k: list(v) for k, v in self.rmse_components_ci95.items()},
            "num_episodes": self.num_episodes,
            "num_slots": self.num_slots,
        }


def _rmse_ci(mse_per_episode: torch.Tensor) -> tuple[float, tuple[float, float]]:
    """``sqrt(mean)`` and the 95% interval of a per-episode MSE vector [E]."""
    e = mse_per_episode.numel()
    mean = float(mse_per_episode.mean())
    half = Z95 * float(mse_per_episode.std()) / math.sqrt(e) if e > 1 else float("nan")
    return math.sqrt(mean), (math.sqrt(max(mean - half, 0.0)), math.sqrt(mean + half))


def score(sq_err_sum: torch.Tensor, num_slots: int, components: Sequence[str]) -> EstimatorScore:
    """Metrics from per-episode sums of squared errors ``[E, D]`` over ``num_slots`` slots."""
    if sq_err_sum.dim() != 2 or sq_err_sum.shape[-1] != len(components):
        raise ValueError(
            f"sq_err_sum must be [episodes, {len(components)}], got {list(sq_err_sum.shape)}"
        )
    mse = sq_err_sum.double() / num_slots  # [E, D]
    total, total_ci = _rmse_ci(mse.sum(-1))
    comps, comps_ci = {}, {}
    for i, name in enumerate(components):
        comps[name], comps_ci[name] = _rmse_ci(mse[:, i])
    return EstimatorScore(total, total_ci, comps, comps_ci, mse.shape[0], num_slots)


def with_primers(env: EnvBase, estimators: Mapping[str, TensorDictModuleBase]) -> EnvBase:
    """``env`` with the ``TensorDictPrimer`` of every estimator that has recurrent state."""
    primers = []
    for est in estimators.values():
        make = getattr(est, "make_tensordict_primer", None)
        primer = make() if make is not None else None
        if primer is not None and len(primer.primers.keys()) > 0:
            primers.append(primer)
    return TransformedEnv(env, Compose(*primers), auto_unwrap=False) if primers else env


def run_episodes(
    env: EnvBase,
    estimators: Mapping[str, TensorDictModuleBase],
    *,
    num_slots: int,
    target_dim: int,
    driver: Callable[[TensorDictBase], TensorDictBase] | None = None,
    defer: bool = True,
) -> dict[str, torch.Tensor]:
    """Per-episode sums of squared errors ``{name: [E, target_dim]}`` (float64).

    ``env`` is a batched env stack ``[E]`` (one episode per batch entry); every estimator
    must write its own ``out_key``. The slots ``t = 0 .. num_slots - 1`` are scored.

    With ``defer`` (the default), the estimators with a whole-sequence path
    (``fast_sequence``: the LAA, hold, dead reckoning, the KF and the UKF) are not stepped in
    the loop: their inputs and ``y(t)`` are recorded (``[E, T]``; about ``E x T x 110`` bytes
    for the linear vehicle with two age keys: 0.9 GB at 200 x 40000) and each runs once over
    the whole sequence afterwards (``filter_sequence``). An estimator reads nothing but the
    env's outputs and its estimate never reaches the env (the driver draws the controls) or
    another estimator, so the scores are those of the slot-by-slot run (equal to rounding;
    tested) -- as long as ``driver`` ignores the estimates, which is what deferring assumes.

    A ``known``-control filter (``kalman_known``, ``ukf_known``) deferred in a run whose
    controls come over the network is given the known-control view of the same slots:
    ``y~(t)``'s state part with the applied control ``u(t-1)`` (the control part of ``y(t)``)
    at control age 0 -- what the age layer's ``known_control`` mode would show. It is then the
    known-control bar on the very same trajectories and packets.
    """
    if num_slots < 1:
        raise ValueError(f"num_slots={num_slots} must be >= 1")
    out_keys = {name: getattr(est, "out_key", keys.ESTIMATE) for name, est in estimators.items()}
    if len(set(out_keys.values())) != len(out_keys):
        raise ValueError(f"estimators must write distinct out_keys, got {out_keys}")
    fast = {n for n, est in estimators.items() if getattr(est, "fast_sequence", False)}
    deferred = {n: est for n, est in estimators.items() if defer and n in fast}
    stepped = {name: est for name, est in estimators.items() if name not in deferred}
    env = with_primers(env, stepped)
    driver = RandomPolicy(env.action_spec) if driver is None else driver
    policy = TensorDictSequential(*stepped.values(), driver)
    sums = {name: None for name in stepped}
    recorder = _InputRecorder(deferred.values(), num_slots) if deferred else None
    with torch.no_grad():
        td = env.reset()
        for t in range(num_slots):
            td = policy(td)
            if stepped:
                truth = td.get(keys.MEASUREMENT)[..., :target_dim].double()
            for name in stepped:
                err = (td.get(out_keys[name]).double() - truth).pow(2).reshape(-1, target_dim)
                sums[name] = err if sums[name] is None else sums[name] + err
            if recorder is not None:
                recorder.record(t, td)
            if t + 1 < num_slots:
                td = step_mdp(env.step(td))
        for name, est in deferred.items():
            sums[name] = recorder.squared_error_sums(est, target_dim)
    return {name: sums[name] for name in estimators}


class _InputRecorder:
    """The inputs of the deferred estimators and ``y(t)``, slot by slot, into ``[E, T]``
    buffers; then each estimator's whole-sequence squared-error sums ``[E, target_dim]``."""

    def __init__(self, estimators, num_slots: int) -> None:
        self.keys = [keys.RECEIVED_MEASUREMENT, keys.RECEIVED, keys.IS_INIT, keys.MEASUREMENT]
        self.keys += sorted({est.age_key for est in estimators})
        self.num_envs, self.num_slots = 0, num_slots
        self.buffers: dict[str, torch.Tensor] | None = None

    def record(self, t: int, td: TensorDictBase) -> None:
        n = self.num_envs = td.batch_size.numel()
        values = {key: td.get(key).reshape(n, -1) for key in self.keys}
        if self.buffers is None:
            shape = (n, self.num_slots)
            self.buffers = {k: v.new_empty(*shape, v.shape[-1]) for k, v in values.items()}
        for key, value in values.items():
            self.buffers[key][:, t] = value

    def sequence(self, est) -> TensorDict:
        """The estimator's inputs as a ``[E, T]`` tensordict; a ``known``-control filter in
        a run whose controls come over the network gets the known-control view."""
        seq = TensorDict(
            {k: v for k, v in self.buffers.items() if k != keys.MEASUREMENT},
            [self.num_envs, self.num_slots],
        )
        age = seq.get(est.age_key)
        if getattr(est, "control_model", None) == "known" and bool(age[..., 1].any()):
            d = est.target_dim
            meas = seq.get(keys.RECEIVED_MEASUREMENT)
            applied = self.buffers[keys.MEASUREMENT][..., d:].to(meas.dtype)  # u(t - 1)
            seq.set(keys.RECEIVED_MEASUREMENT, torch.cat([meas[..., :d], applied], -1))
            seq.set(est.age_key, torch.stack([age[..., 0], torch.zeros_like(age[..., 0])], -1))
        return seq

    def squared_error_sums(self, est, target_dim: int) -> torch.Tensor:
        estimate = est.filter_sequence(self.sequence(est)).get(est.out_key)
        truth = self.buffers[keys.MEASUREMENT][..., :target_dim].double()
        return (estimate.double() - truth).pow(2).sum(1)


def evaluate(
    env: EnvBase,
    estimators: Mapping[str, TensorDictModuleBase],
    *,
    num_slots: int,
    components: Sequence[str],
    driver: Callable[[TensorDictBase], TensorDictBase] | None = None,
    defer: bool = True,
) -> dict[str, EstimatorScore]:
    """Score ``estimators`` on the episodes of ``env`` (see the module docstring and
    :func:`run_episodes` for ``defer``)."""
    sums = run_episodes(
        env,
        estimators,
        num_slots=num_slots,
        target_dim=len(components),
        driver=driver,
        defer=defer,
    )
    return {name: score(s, num_slots, components) for name, s in sums.items()}


# --------------------------------------------------------------------------- from a config
def _hold(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
    from laa_rl.estimators.simple import HoldEstimator

    return HoldEstimator(dims[1], dims[0], age_key=age_key, out_key=out_key)


def _kalman(control_model: str):
    def make(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
        from laa_rl.estimators.kalman import KalmanFilterEstimator

        if system["name"] != "linear_vehicle":
            raise ValueError(
                f"kalman_{control_model} needs system linear_vehicle, got {system['name']!r}"
            )
        return KalmanFilterEstimator(
            control_model, age_key=age_key, out_key=out_key, **dict(system.get("env", {}))
        )

    return make


def _ukf(control_model: str):
    def make(system: Mapping, dims: tuple[int, int], age_key: str, out_key: str):
        from laa_rl.estimators import ukf

        if system["name"] != "cartpole":
            raise ValueError(f"ukf_{control_model} needs system cartpole, got {system['name']!r}")
        return ukf.UKFEstimator(
            control_model, age_key=age_key, out_key=out_key, **dict(system.get("env", {}))
        )

    return make


#: baseline name -> factory(system_cfg, (measurement_dim, target_dim), age_key, out_key)
BASELINES: dict[str, Callable] = {
    "hold": _hold,
    "kalman_noise": _kalman("noise"),
    "kalman_held": _kalman("held"),
    "kalman_known": _kalman("known"),
    "ukf_held": _ukf("held"),
    "ukf_known": _ukf("known"),
}


def make_baseline(
    name: str,
    system: Mapping,
    dims: tuple[int, int],
    age_key: str,
    out_key: str | None = None,
):
    """Build the baseline ``name`` reading ``age_key``, writing ``out_key``
    (default ``f"estimate_{name}"``)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {sorted(BASELINES)}")
    out_key = f"{keys.ESTIMATE}_{name}" if out_key is None else out_key
    return BASELINES[name](system, dims, age_key, out_key)


def network_label(network: Mapping) -> str:
    """Short label of a network setting, e.g. ``p=0.1,q=0.3`` or ``varying``."""
    if network.get("mode", "fixed") == "fixed":
        return f"p={network['p']:g},q={network['q']:g}"
    return str(network.get("mode"))


def baseline_names(cfg) -> list[str]:
    """The baselines of a run: ``eval.baselines`` (a list, or a mapping from system name to a
    list), else ``system.baselines`` (``system.baselines_known_control`` with known control).
    """
    from omegaconf import OmegaConf

    chosen = cfg.eval.baselines
    if chosen is not None:
        if OmegaConf.is_config(chosen):
            chosen = OmegaConf.to_container(chosen, resolve=True)
        if isinstance(chosen, Mapping):
            if cfg.system.name not in chosen:
                raise ValueError(
                    f"eval.baselines has no entry for system {cfg.system.name!r}; "
                    f"it has {sorted(chosen)}"
                )
            chosen = chosen[cfg.system.name]
        names = [str(n) for n in chosen]
    else:
        default = "baselines_known_control" if cfg.age.get("known_control") else "baselines"
        names = [str(n) for n in cfg.system[default]]
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; known: {sorted(BASELINES)}")
    return names


def eval_estimators(
    laa: TensorDictModuleBase | None,
    names: Sequence[str],
    system: Mapping,
    dims: tuple[int, int],
    age_keys: Sequence[str],
) -> dict[tuple[str, str], TensorDictModuleBase]:
    """One instance of every estimator per age key, ``{(name, age_key): module}``.

    Each writes ``f"estimate_{name}_{age_key}"`` (so all coexist in one rollout) and keeps its
    own recurrent state; ``laa`` (if given) is cloned with the age key as ``"laa"``.
    """
    ests: dict[tuple[str, str], TensorDictModuleBase] = {}
    for age_key in age_keys:
        if age_key not in (keys.AGE, keys.NOISY_AGE):
            raise ValueError(f"eval.age_keys entry {age_key!r} is not one of ('age', 'noisy_age')")
        if laa is not None:
            out_key = f"{keys.ESTIMATE}_laa_{age_key}"
            ests[("laa", age_key)] = laa.clone(out_key=out_key, age_key=age_key).eval()
        for name in names:
            out_key = f"{keys.ESTIMATE}_{name}_{age_key}"
            ests[(name, age_key)] = make_baseline(name, system, dims, age_key, out_key)
    return ests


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
    from omegaconf import OmegaConf

    from laa_rl.train import make_train_env, system_dims

    ecfg = cfg.eval
    system = OmegaConf.to_container(cfg.system, resolve=True)
    sub = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    sub.network = dict(network)  # replaced, not merged: a varying training network has other keys
    sub.age.noisy_age_model = noisy_age_model(cfg)
    eval_seed = int(cfg.seed) + int(ecfg.seed_offset)
    env = make_train_env(sub, num_envs=int(ecfg.num_episodes), seed=eval_seed)
    ests = eval_estimators(laa, names, system, system_dims(env), age_keys)
    flat = {f"{name}@{age_key}": est for (name, age_key), est in ests.items()}
    start = time.perf_counter()
    with torch.random.fork_rng(devices=[]):  # controls independent of training
        torch.manual_seed(eval_seed)
        scores = evaluate(
            env,
            flat,
            num_slots=int(ecfg.episode_len),
            components=list(cfg.system.components),
            defer=defer,
        )
    seconds = time.perf_counter() - start
    by_age: dict[str, dict[str, EstimatorScore]] = {a: {} for a in age_keys}
    for (name, age_key), _ in ests.items():
        by_age[age_key][name] = scores[f"{name}@{age_key}"]
    return by_age, seconds


def noisy_age_model(cfg) -> str:
    """The noisy-age model the evaluation draws ``noisy_age`` with: ``eval.noisy_age_model``,
    or (null, the default) the run's own ``age.noisy_age_model``, i.e. the model it was
    trained with. The age model is a property of the test, not of the LAA, so a checkpoint
    trained with one can be tested with the other."""
    model = cfg.eval.get("noisy_age_model")
    return str(model if model is not None else cfg.age.get("noisy_age_model", "per_packet"))


def run_info(cfg) -> dict:
    """What a run's LAA is (for collecting runs into figures): system, training network,
    use of age, known control, parameterisation, seed, checkpoint evaluated."""
    from omegaconf import OmegaConf

    return {
        "system": str(cfg.system.name),
        "train_network": OmegaConf.to_container(cfg.network, resolve=True),
        "use_age": bool(cfg.estimator.use_age),
        "known_control": bool(cfg.age.get("known_control", False)),
        "parameterisation": str(cfg.estimator.parameterisation),
        "trained_here": bool(cfg.train.enabled),
        "checkpoint": cfg.eval.get("checkpoint"),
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
    from omegaconf import OmegaConf

    ecfg = cfg.eval
    networks = ecfg.networks if ecfg.networks is not None else [cfg.network]
    age_keys = [str(a) for a in ecfg.age_keys]
    if not age_keys:
        raise ValueError("eval.age_keys is empty; use [age], [noisy_age] or [age, noisy_age]")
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
            "num_episodes": int(ecfg.num_episodes),
            "episode_len": int(ecfg.episode_len),
            "seed": int(cfg.seed) + int(ecfg.seed_offset),
            "age_keys": age_keys,
            "baselines": names,
            "seconds": total,
        },
        "run": run_info(cfg),
    }


def table_from_metrics(metrics: Mapping) -> str:
    """A plain-text table of a ``metrics.json`` dict: RMSE total, its 95% CI, components."""
    lines = []
    for setting in metrics["settings"]:
        ests = setting["estimators"]
        comps = list(next(iter(ests.values()))["rmse_components"])
        if not lines:
            header = f"{'setting':<26} {'estimator':<14} {'RMSE':>9} {'95% CI':>20}"
            header += "".join(f" {c:>9}" for c in comps)
            lines += [header, "-" * len(header)]
        for name, s in ests.items():
            lo, hi = s["rmse_total_ci95"]
            row = f"{setting['label']:<26} {name:<14} {s['rmse_total']:>9.4g}"
            row += f" {f'[{lo:.4g}, {hi:.4g}]':>20}"
            row += "".join(f" {v:>9.4g}" for v in s["rmse_components"].values())
            lines.append(row)
    return "\n".join(lines)


#: sections of a checkpoint's config that define its model and its training network
CHECKPOINT_SECTIONS = ("system", "network", "age", "estimator", "train", "seed")

#: settings added after the first checkpoints were written, each with the value that rebuilds
#: the models written before it; a stored config that lacks one gets it from here
CHECKPOINT_BACKFILL = {"estimator": {"increment_scale": "constant"}}


def config_for_checkpoint(cfg, stored: Mapping | None):
    """The config to evaluate a checkpoint with: ``stored`` (the config saved in the
    checkpoint) for :data:`CHECKPOINT_SECTIONS`, this command's ``cfg`` for the rest
    (``eval`` above all), with :data:`CHECKPOINT_BACKFILL` for what an older checkpoint
    lacks; ``train.enabled`` stays false. ``stored=None``: ``cfg`` unchanged.
    """
    from omegaconf import OmegaConf

    if stored is None:
        return cfg
    merged = OmegaConf.to_container(cfg, resolve=True)
    for section in CHECKPOINT_SECTIONS:
        if section in stored:
            merged[section] = stored[section]
    for section, settings in CHECKPOINT_BACKFILL.items():
        merged[section] = {**settings, **merged[section]}
    merged["train"] = {**dict(merged["train"]), "enabled": False}
    return OmegaConf.create(merged)
