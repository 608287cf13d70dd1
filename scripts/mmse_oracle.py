"""The minimum-mean-square-error bound of a system under i.i.d. random controls: the best
any estimator can score on a job's evaluation episodes.

    python scripts/mmse_oracle.py system=pendulum \\
        'eval.networks=[{mode: fixed, p: 0.1, q: 0.3},{mode: varying}]' [--samples 1000] \\
        [--checkpoint RUN/checkpoint.pt] [--by-age] [--seed S] [--out FILE.json]

The arguments are a ``scripts/run.py`` job's overrides; the script scores hold and the
oracle on that job's evaluation episodes (the same env seed, packets and controls: its
hold numbers equal the job's ``metrics.json``) and prints ``oracle / hold`` per network;
with ``--checkpoint`` the run's LAA too (``LAA / hold``, ``LAA / oracle``), with
``--by-age`` each one's squared error by age bin (its share of hold's, and its RMSE there),
from a rollout of the same episodes.

Why it is the bound. When the measurement is the system's whole Markov state (Pendulum-v1's
observation ``(cos theta, sin theta, theta_dot)`` is), the controls are i.i.d. and
independent of the plant (``RandomPolicy`` over a bounded action spec: uniform in the box,
a fresh draw each slot), the network is independent of the plant and the age is the true
one, then the freshest packet's state ``x(s)`` and its age ``a = t - s`` are a sufficient
statistic of everything an estimator has seen for ``x(t)``: older packets add nothing given
``x(s)``, and the control part of a packet, ``u(s - 1)``, is independent of the torques to
come. The estimate of least mean square error is the conditional mean

    x^(t) = E[f^a(x(s), U_1, ..., U_a)],   U_k i.i.d. uniform over the action box,

which :class:`MMSEOracle` computes by Monte Carlo: ``num_samples`` control sequences from
each packet's state, through the system's own model ``f`` (``system.model.transition``,
e.g. :func:`laa_rl.systems.pendulum.pendulum_step`, which is gymnasium's step), averaged.
A finite sample adds its own variance to the error: the MSE of an ``M``-sample mean is the
MMSE plus ``E[Var(x(t) | x(s), a)] / M``, which the oracle measures as it goes
(``mc_variance_sums``) and this script subtracts (the ``oracle`` column; ``oracle (M)`` is
the raw score), so ``M`` is checked by its own standard error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.estimators.base import EstimatorBase, StepInputs

ROOT = Path(__file__).resolve().parents[1]

#: the seed of the oracle's control sampler
ORACLE_SEED = 12345

#: ``mc_variance_sums`` of every oracle's :meth:`MMSEOracle.filter_sequence`, in order (the
#: evaluation builds its estimators itself; the script reads them here)
MC_VARIANCE: list[torch.Tensor] = []


class MMSEOracle(EstimatorBase):
    """The conditional mean of the state given the freshest packet and its age, by Monte
    Carlo over i.i.d. controls uniform in ``[control_low, control_high]``.

    Args:
        transition: the model ``f(x, u, dt) -> x'`` on ``[..., target_dim]`` states and
            ``[..., control_dim]`` controls (batched over any leading dims).
        dt: the slot, s, passed to ``transition``.
        control_low, control_high: the action box (one value per control component, or a
            scalar), what ``RandomPolicy`` draws from uniformly.
        target_dim: size of the state (the state part of y).
        measurement_dim: size of y (checked when given).
        num_samples: control sequences per packet (``M``).
        seed: of the oracle's own generator (the rollout's draws are not touched).
        age_key, out_key, measurement_key, is_init_key: as every estimator
            (:class:`~laa_rl.estimators.base.EstimatorBase`); no ``**kwargs``, so the
            framework passes it only the model's keys it names (``transition``, ``dt``).
    """

    fast_sequence = True
    reads_received = False  # the stamp (t - age) says which packet a slot holds

    def __init__(
        self,
        transition: Callable[[torch.Tensor, torch.Tensor, float], torch.Tensor],
        dt: float,
        control_low: float | Sequence[float],
        control_high: float | Sequence[float],
        target_dim: int,
        measurement_dim: int | None = None,
        *,
        num_samples: int = 1000,
        seed: int = ORACLE_SEED,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        measurement_key: NestedKey = keys.RECEIVED_MEASUREMENT,
        is_init_key: NestedKey = keys.IS_INIT,
    ) -> None:
        super().__init__(
            measurement_dim,
            target_dim,
            age_key,
            out_key,
            measurement_key=measurement_key,
            is_init_key=is_init_key,
        )
        if not callable(transition):
            raise ValueError(f"transition={transition!r} must be a callable f(x, u, dt)")
        if not num_samples >= 2:
            raise ValueError(f"num_samples={num_samples} must be >= 2 (the variance needs two)")
        self.transition, self.dt = transition, float(dt)
        low = torch.as_tensor(control_low, dtype=torch.float64).reshape(-1)
        high = torch.as_tensor(control_high, dtype=torch.float64).reshape(-1)
        if low.shape != high.shape or not bool((high >= low).all()):
            raise ValueError(f"control box [{control_low}, {control_high}] is not a box")
        self.low, self.high = low, high
        self.num_samples, self.seed = int(num_samples), int(seed)
        #: per-episode sums over the slots of the Monte Carlo variance of the estimate
        #: (``Var / M`` per component) of the last :meth:`filter_sequence`, ``[N, target_dim]``
        self.mc_variance_sums: torch.Tensor | None = None

    def _step(self, inputs: StepInputs, state: dict) -> tuple[torch.Tensor, dict, dict]:
        raise NotImplementedError("MMSEOracle runs on whole sequences only (filter_sequence)")

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        n, t_len = inputs.is_init.shape
        dim = self.target_dim
        state = inputs.measurement[..., :dim].reshape(n * t_len, dim)
        age = torch.round(inputs.age[..., 0]).clamp_min(0).to(torch.int64)
        first, ages, lengths = packet_segments(age, inputs.is_init)
        mean, var = self._segment_means(state[first], ages, lengths, first)
        self.mc_variance_sums = (var / self.num_samples).reshape(n, t_len, dim).sum(1)
        MC_VARIANCE.append(self.mc_variance_sums)
        return mean.reshape(n, t_len, dim)

    def _segment_means(
        self, start: torch.Tensor, ages: torch.Tensor, lengths: torch.Tensor, first: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The Monte Carlo mean and variance ``[slots, dim]`` of every slot: segment ``j``
        (packet state ``start[j]``, age ``ages[j]`` at its flat slot ``first[j]``, then one
        more per slot for ``lengths[j]`` slots), simulated in lockstep, longest first, each
        dropped once its last slot is written."""
        last = ages + lengths - 1
        order = torch.argsort(last, descending=True)
        start, ages, last, first = start[order], ages[order], last[order], first[order]
        slots = int(lengths.sum())
        mean = start.new_empty(slots, start.shape[-1])
        var = start.new_empty(slots, start.shape[-1])
        gen = torch.Generator().manual_seed(self.seed)
        x = start[:, None, :].expand(-1, self.num_samples, -1).clone()
        span = self.high - self.low
        for k in range(int(last[0]) + 1 if len(last) else 0):
            active = int(torch.searchsorted(-last, -k, right=True))  # last >= k: a prefix
            x = x[:active]
            if k > 0:
                u = self.low + span * torch.rand(
                    (active, self.num_samples, len(span)), dtype=x.dtype, generator=gen
                )
                x = self.transition(x, u, self.dt)
            rows = (ages[:active] <= k).nonzero().squeeze(1)
            if len(rows):
                at = first[rows] + k - ages[rows]
                var[at], mean[at] = torch.var_mean(x[rows], dim=1)
        return mean, var


def packet_segments(
    age: torch.Tensor, is_init: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The runs of slots that hold the same packet, from the state-group age ``[N, T]``
    (int) and ``is_init``: a new run where an episode starts or the stamp ``t - age``
    changes. Returns each run's first flat slot, its age there, and its length."""
    n, t_len = age.shape
    stamp = torch.arange(t_len, device=age.device) - age
    new = is_init.clone()
    new[:, 1:] |= stamp[:, 1:] != stamp[:, :-1]
    new[:, 0] = True
    flat = new.reshape(-1)
    first = flat.nonzero().squeeze(1)
    lengths = torch.diff(first, append=torch.tensor([n * t_len], device=age.device))
    return first, age.reshape(-1)[first], lengths


# --------------------------------------------------------------------------- the script
def oracle_entry(cfg, num_samples: int, seed: int = ORACLE_SEED) -> dict:
    """The oracle as a ``_target_`` baseline of ``cfg``'s system (completed by the framework
    with the system's ``model.transition`` and ``dt``), or a ``ValueError`` naming what is
    missing for the bound to hold (a model, random controls over a bounded action spec)."""
    from omegaconf import OmegaConf
    from torchrl.data import Bounded

    from laa_rl.factories import make_run_env

    policy = OmegaConf.to_container(cfg.policy, resolve=True) if cfg.get("policy") else {}
    if policy and policy.get("_target_") != "torchrl.envs.utils.RandomPolicy":
        raise ValueError(f"policy={policy} is not RandomPolicy: the oracle needs i.i.d. controls")
    model = cfg.system.get("model")
    if model is None or "transition" not in model:
        raise ValueError(f"system {cfg.system.get('name')!r} has no model.transition")
    if cfg.age.get("known_control", False):
        raise ValueError("age.known_control=true: the oracle assumes the torques are unknown")
    spec = make_run_env(cfg, num_envs=1, seed=0).action_spec
    if not isinstance(spec, Bounded) or not spec.dtype.is_floating_point:
        raise ValueError(f"action spec {type(spec).__name__}: the oracle draws from a float box")
    low, high = spec.space.low.reshape(-1).tolist(), spec.space.high.reshape(-1).tolist()
    return {
        "name": "mmse",
        "_target_": "mmse_oracle.MMSEOracle",
        "_partial_": True,
        "control_low": low,
        "control_high": high,
        "num_samples": num_samples,
        "seed": seed,
    }


def compose_job(overrides: Sequence[str]):
    """The job's config, as ``scripts/run.py`` composes it from ``overrides``."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def corrected_rmse(score, mc_var: torch.Tensor) -> float:
    """The RMSE with the Monte Carlo variance ``mc_var`` (per-episode sums ``[E, D]``)
    taken out: ``sqrt(total^2 - mean_k sum_i mc_var_{k,i} / T)``."""
    inflation = float(mc_var.sum(-1).mean()) / score.num_slots
    return math.sqrt(max(score.rmse_total**2 - inflation, 0.0))


#: the age bins of ``--by-age`` (slots; the last is open)
AGE_EDGES = (0, 8, 16, 28, 56, 112)


def error_by_age(cfg, laa, network: dict, entry: dict) -> dict[str, list[tuple]]:
    """Hold's, the oracle's (and the LAA's) squared error by state-group age bin on the
    evaluation episodes of ``network``: ``{name: [(bin, share of hold's MSE, RMSE)]}``.
    The episodes are rolled out as the evaluation does (same env seed, controls seeded
    alike), so the totals equal the scored ones."""
    from omegaconf import OmegaConf

    from laa_rl.baselines import eval_estimators
    from laa_rl.factories import make_policy, make_run_env, system_dims
    from laa_rl.settings import eval_settings

    budget = eval_settings(cfg)
    sub = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    sub.network = dict(network)
    seed = budget.env_seed(cfg.seed)
    env = make_run_env(sub, num_envs=budget.num_episodes, seed=seed)
    dims = system_dims(env)
    system = OmegaConf.to_container(cfg.system, resolve=True)
    estimators = eval_estimators(laa, ["hold", entry], system, dims, [keys.AGE])
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        td = env.rollout(budget.episode_len, make_policy(cfg.get("policy"), env))
    truth = td.get(keys.MEASUREMENT)[..., : dims[1]].double()
    age = td.get(keys.AGE)[..., 0].round().long()
    bins = torch.bucketize(age, torch.tensor(AGE_EDGES[1:]), right=True)
    squared = {}
    for (name, _), est in estimators.items():
        with torch.no_grad():
            out = est.filter_sequence(td.clone(False)).get(est.out_key).double()
        squared[name] = (out - truth).pow(2).sum(-1)  # [E, T]
    hold_total = squared["hold"].sum()
    rows: dict[str, list[tuple]] = {}
    for name, sq in squared.items():
        rows[name] = []
        for b, low in enumerate(AGE_EDGES):
            mask = bins == b
            label = f"{low}-{AGE_EDGES[b + 1] - 1}" if b + 1 < len(AGE_EDGES) else f">={low}"
            share = float(sq[mask].sum() / hold_total)
            rmse = float(sq[mask].mean().sqrt()) if mask.any() else float("nan")
            rows[name].append((label, int(mask.sum()), share, rmse))
        total = float(sq.sum() / hold_total)
        rows[name].append(("all", sq.numel(), total, float(sq.mean().sqrt())))
    return rows


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="the job's Hydra overrides")
    parser.add_argument("--samples", type=int, default=1000, help="control sequences M")
    parser.add_argument("--seed", type=int, default=ORACLE_SEED, help="of the oracle's draws")
    parser.add_argument("--out", type=Path, help="write the numbers to this JSON file")
    parser.add_argument("--checkpoint", type=Path, help="also score this run's LAA")
    parser.add_argument("--by-age", action="store_true", help="the errors by age bin too")
    args = parser.parse_args(argv)
    from omegaconf import OmegaConf

    from laa_rl import evaluate as evaluation

    sys.path.insert(0, str(Path(__file__).resolve().parent))  # the entry's mmse_oracle
    import mmse_oracle as module  # the module Hydra instantiates the oracle from

    cfg = compose_job(args.overrides)
    torch.set_num_threads(int(cfg.num_threads or 1))
    entry = oracle_entry(cfg, args.samples, args.seed)
    laa = None
    if args.checkpoint is not None:
        from laa_rl.online.models import estimator_from_checkpoint

        laa, _ = estimator_from_checkpoint(args.checkpoint)
    networks = cfg.eval.networks if cfg.eval.networks is not None else [cfg.network]
    results = []
    for network in OmegaConf.to_container(OmegaConf.create(list(networks)), resolve=True):
        module.MC_VARIANCE.clear()
        by_age, seconds = evaluation.evaluate_network(
            cfg, laa, network, names=["hold", entry], age_keys=["age"]
        )
        hold, oracle = by_age["age"]["hold"], by_age["age"]["mmse"]
        learnt = by_age["age"].get("laa")
        best = corrected_rmse(oracle, module.MC_VARIANCE[0])
        row = {
            "network": evaluation.network_label(network),
            "hold": hold.rmse_total,
            "oracle_M": oracle.rmse_total,
            "oracle": best,
            "oracle_ci95": list(oracle.rmse_total_ci95),
            "oracle_components": oracle.rmse_components,
            "oracle_over_hold": best / hold.rmse_total,
            "samples": args.samples,
            "seconds": seconds,
        }
        if learnt is not None:
            row["laa"] = learnt.rmse_total
            row["laa_over_hold"] = learnt.rmse_total / hold.rmse_total
            row["laa_over_oracle"] = learnt.rmse_total / best
            print(
                f"  LAA {learnt.rmse_total:.4f}: /hold {row['laa_over_hold']:.3f}, "
                f"/oracle {row['laa_over_oracle']:.3f}"
            )
        if args.by_age:
            row["by_age"] = error_by_age(cfg, laa, network, entry)
            for name, cells in row["by_age"].items():
                shown = ", ".join(f"{b}: {share:.3f} ({rmse:.2f})" for b, _, share, rmse in cells)
                print(f"  {name} (share of hold's MSE (RMSE)): {shown}")
        results.append(row)
        print(
            f"{row['network']}: hold {hold.rmse_total:.4f}, oracle {best:.4f} "
            f"(M={args.samples}: {oracle.rmse_total:.4f} {oracle.rmse_total_ci95}), "
            f"oracle/hold {row['oracle_over_hold']:.3f}, {seconds:.0f} s",
            flush=True,
        )
    if args.out is not None:
        args.out.write_text(json.dumps({"overrides": args.overrides, "results": results}, indent=1))
    return {"results": results}


if __name__ == "__main__":
    main()
