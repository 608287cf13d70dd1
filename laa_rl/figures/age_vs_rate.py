"""Figure 2 of the paper: the mean age of information vs the arrival rate ``p``.

The simulation runs through the whole TorchRL stack (a system, ``NetworkTransform``,
``AgeTransform``) with one env per (p, q, replica), all in one batch, so the figure checks
the closed form :func:`laa_rl.network.average_age` against the code the estimators see.
A second panel does the same for every discipline with a closed form (FCFS, LCFS with
preemption, blocking, Geo/Geo/1/2*) at one ``q``.

    python scripts/age_vs_rate.py            # writes outputs/age_vs_rate/<date>_<time>/
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

import torch
from torchrl.envs.utils import RandomPolicy

from laa_rl import keys
from laa_rl.envs import make_env
from laa_rl.figures.plots import plot_age_by_discipline, plot_age_vs_rate
from laa_rl.network import DISCIPLINES, MODELS, average_age


def rate_grid(q: float, n_points: int) -> list[float]:
    """``n_points`` arrival rates spread over ``(0, q)``, denser near both ends."""
    fractions = [0.5 - 0.5 * math.cos(math.pi * (k + 0.5) / n_points) for k in range(n_points)]
    return [q * (0.02 + 0.97 * f) for f in fractions]


@torch.no_grad()
def simulate_mean_age(
    p: Sequence[float],
    q: Sequence[float],
    *,
    replicas: int = 16,
    slots: int = 20_000,
    warmup: int = 2_000,
    seed: int = 0,
    discipline: str = "fcfs",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Long-run mean true age (slots) of the state group for each ``(p[i], q[i])``, on the
    network model of ``discipline`` (one of :data:`laa_rl.network.DISCIPLINES`).

    Returns ``(mean, ci95)``: the mean over ``replicas`` envs of each env's time-average age
    over slots ``warmup..slots``, and the 95% half-width over those replicas.
    """
    if len(p) != len(q):
        raise ValueError(f"p and q must pair up, got {len(p)} and {len(q)} values")
    p_env = torch.tensor(p, dtype=torch.float64).repeat_interleave(replicas)
    q_env = torch.tensor(q, dtype=torch.float64).repeat_interleave(replicas)
    network = {"mode": "fixed", "p": p_env, "q": q_env}
    if discipline != "fcfs":
        network["model"] = {"_target_": f"laa_rl.network.{MODELS[discipline].__name__}"}
    env = make_env({"name": "linear_vehicle"}, network, num_envs=len(p_env), seed=seed)
    driver = RandomPolicy(env.full_action_spec)
    td = env.reset()
    age_sum = torch.zeros(len(p_env), dtype=torch.float64)
    for t in range(slots):
        _, td = env.step_and_maybe_reset(driver(td))
        if t >= warmup:
            age_sum += td[keys.AGE][:, 0].double()
    per_env = (age_sum / (slots - warmup)).view(len(p), replicas)
    ci95 = 1.96 * per_env.std(dim=1) / math.sqrt(replicas)
    return per_env.mean(dim=1), ci95


def run(
    out_dir: str | Path | None = None,
    qs: Sequence[float] = (0.3, 0.5),
    n_points: int = 12,
    disciplines: Sequence[str] = DISCIPLINES,
    discipline_q: float = 0.5,
    **sim_kwargs,
) -> Path:
    """Simulate, write ``metrics.json``, ``figures/fig2_age_vs_rate.png`` (FCFS, one curve
    per ``q``) and ``figures/fig2_disciplines.png`` (each of ``disciplines`` at
    ``discipline_q``; none if empty) into ``out_dir``."""
    if out_dir is None:
        out_dir = Path("outputs/age_vs_rate") / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    out_dir = Path(out_dir)
    pairs = [(p, q) for q in qs for p in rate_grid(q, n_points)]
    mean, ci95 = simulate_mean_age([p for p, _ in pairs], [q for _, q in pairs], **sim_kwargs)
    results: dict[float, dict[str, list[float]]] = {
        q: {"p": [], "mean_age": [], "ci95": [], "closed_form": []} for q in qs
    }
    for (p, q), m, c in zip(pairs, mean.tolist(), ci95.tolist(), strict=True):
        row = results[q]
        row["p"].append(p)
        row["mean_age"].append(m)
        row["ci95"].append(c)
        row["closed_form"].append(float(average_age(p, q)))
    by_discipline = {
        name: _simulate_discipline(name, discipline_q, n_points, sim_kwargs) for name in disciplines
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = {
        "experiment": "age_vs_rate",
        "settings": sim_kwargs,
        "results": {str(q): r for q, r in results.items()},
    }
    if by_discipline:
        metrics["disciplines"] = {"q": discipline_q, "results": by_discipline}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    plot_age_vs_rate(results, out_dir / "figures" / "fig2_age_vs_rate.png")
    if by_discipline:
        path = out_dir / "figures" / "fig2_disciplines.png"
        plot_age_by_discipline(by_discipline, discipline_q, path)
    return out_dir


def discipline_grid(discipline: str, q: float, n_points: int) -> list[float]:
    """The rates of ``discipline``'s curve: inside ``(0, q)`` for FCFS (stability), up to
    ``p = 1`` for the others (they hold at most two packets)."""
    return rate_grid(q if discipline == "fcfs" else 1.0, n_points)


def _simulate_discipline(name: str, q: float, n_points: int, sim_kwargs) -> dict[str, list]:
    grid = discipline_grid(name, q, n_points)
    mean, ci95 = simulate_mean_age(grid, [q] * len(grid), discipline=name, **sim_kwargs)
    closed = [float(average_age(p, q, name)) for p in grid]
    return {"p": grid, "mean_age": mean.tolist(), "ci95": ci95.tolist(), "closed_form": closed}
