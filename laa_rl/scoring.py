"""The scoring engine: several estimators side by side on the same episodes, and their RMSE.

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

This module knows no config: :mod:`laa_rl.evaluate` builds the env and the estimators from
one (:func:`laa_rl.evaluate.evaluate_config`) and calls :func:`evaluate`.
"""

from __future__ import annotations

import math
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
    episodes = mse_per_episode.numel()
    mean = float(mse_per_episode.mean())
    if episodes > 1:
        half = Z95 * float(mse_per_episode.std()) / math.sqrt(episodes)
    else:
        half = float("nan")
    return math.sqrt(mean), (math.sqrt(max(mean - half, 0.0)), math.sqrt(mean + half))


def score(sq_err_sum: torch.Tensor, num_slots: int, components: Sequence[str]) -> EstimatorScore:
    """Metrics from per-episode sums of squared errors ``[E, D]`` over ``num_slots`` slots."""
    if sq_err_sum.dim() != 2 or sq_err_sum.shape[-1] != len(components):
        raise ValueError(
            f"sq_err_sum must be [episodes, {len(components)}], got {list(sq_err_sum.shape)}"
        )
    mse = sq_err_sum.double() / num_slots  # [E, D]
    total, total_ci = _rmse_ci(mse.sum(-1))
    per_component, per_component_ci = {}, {}
    for index, name in enumerate(components):
        per_component[name], per_component_ci[name] = _rmse_ci(mse[:, index])
    return EstimatorScore(total, total_ci, per_component, per_component_ci, mse.shape[0], num_slots)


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
    fast = {name for name, est in estimators.items() if getattr(est, "fast_sequence", False)}
    deferred = {name: est for name, est in estimators.items() if defer and name in fast}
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
        num_envs = self.num_envs = td.batch_size.numel()
        values = {key: td.get(key).reshape(num_envs, -1) for key in self.keys}
        if self.buffers is None:
            shape = (num_envs, self.num_slots)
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
            state_dim = est.target_dim
            received = seq.get(keys.RECEIVED_MEASUREMENT)
            applied = self.buffers[keys.MEASUREMENT][..., state_dim:].to(received.dtype)  # u(t-1)
            received_state = received[..., :state_dim]
            seq.set(keys.RECEIVED_MEASUREMENT, torch.cat([received_state, applied], -1))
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
    return {name: score(sq_err, num_slots, components) for name, sq_err in sums.items()}
