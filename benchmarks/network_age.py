"""Long runs of each discipline's simulated mean age against its closed form (Fig. 2's grid).

Fig. 2 (``scripts/age_vs_rate.py``) simulates through the whole TorchRL stack, 16 envs per
point: enough for the figure, not for a 1% check near ``p = q``, where the FCFS queue's
length (and with it the age) relaxes in ~``1 / (q (1 - sqrt(p (1-q) / (q (1-p)))) ** 2)``
slots (tens of thousands at Fig. 2's last points). This benchmark runs the network
simulators alone (the same ones ``NetworkTransform`` steps), with many envs per point, and
keeps the freshest delivered stamp per env, so the true age after each slot is
``slot - stamp`` (what ``AgeTransform`` writes; the first packet held is ``y(0)``, stamp 0).

For each point it prints the time-average age over slots ``warmup..slots`` (mean over the
envs, which are independent, so its standard error is their spread over ``sqrt(envs)``),
the closed form, the gap and its standard error in percent. For FCFS it also prints a
control-variate estimate: the same runs' age corrected by the queue length's deviation
from its exact stationary mean, ``E[L] = p (1 - q) / (q - p)`` (the length after a slot is
a birth-death chain, up ``p (1 - q)``, down ``(1 - p) q``: geometric with ratio
``p (1 - q) / ((1 - p) q)``), with the coefficient fitted over the envs. Near ``p = q``
the age's slow fluctuations are the queue's, so this removes most of the variance; it uses
no age formula.

    python benchmarks/network_age.py [--envs 512] [--slots 200000] [--warmup 50000]
        [--disciplines fcfs lcfs_preemptive blocking replace] [--points 12] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from laa_rl.figures.age_vs_rate import discipline_grid, rate_grid
from laa_rl.network import DISCIPLINES, MODELS, average_age


@torch.no_grad()
def simulate(
    discipline: str,
    p: list[float],
    q: list[float],
    envs: int,
    slots: int,
    warmup: int,
    seed: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per env time-averages over slots ``warmup..slots``: ``(age, queue length)``,
    float64 ``[len(p), envs]``."""
    p_env = torch.tensor(p, dtype=torch.float64).repeat_interleave(envs)
    q_env = torch.tensor(q, dtype=torch.float64).repeat_interleave(envs)
    rates = {"p": p_env, "q": q_env, "mode": "fixed"}
    network = MODELS[discipline]().build(
        len(p_env), (), rates=rates, check_finite=False, seed=seed, capacity=1024
    )
    payload = torch.zeros(len(p_env))
    held = torch.zeros(len(p_env), dtype=torch.int64)  # y(0): stamp 0
    age_sum = torch.zeros(len(p_env), dtype=torch.float64)
    length_sum = torch.zeros(len(p_env), dtype=torch.float64)
    for t in range(slots):
        delivery = network.step(payload)
        torch.maximum(held, delivery.stamp, out=held)
        if t >= warmup:
            age_sum += network.slot - held
            if discipline == "fcfs":
                length_sum += network.length
    n = slots - warmup
    shape = (len(p), envs)
    return (age_sum / n).view(shape), (length_sum / n).view(shape)


def control_variate(age: torch.Tensor, length: torch.Tensor, mean_length: torch.Tensor):
    """``(estimate, standard error)`` per row of the age corrected by the length's deviation
    from ``mean_length`` (its exact stationary mean), the coefficient fitted per row."""
    da, dl = age - age.mean(1, keepdim=True), length - length.mean(1, keepdim=True)
    beta = (da * dl).sum(1) / (dl * dl).sum(1)
    corrected = age - beta.unsqueeze(1) * (length - mean_length.unsqueeze(1))
    envs = age.shape[1]
    return corrected.mean(1), corrected.std(1) / math.sqrt(envs - 1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--disciplines", nargs="+", default=list(DISCIPLINES))
    parser.add_argument("--q", type=float, nargs="+", default=[0.3, 0.5], help="FCFS's q")
    parser.add_argument("--discipline-q", type=float, default=0.5, help="the others' q")
    parser.add_argument("--points", type=int, default=12)
    parser.add_argument("--only-last", type=int, default=0, help="only the last N points")
    parser.add_argument("--envs", type=int, default=512, help="envs per point")
    parser.add_argument("--slots", type=int, default=200_000)
    parser.add_argument("--warmup", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{args.envs} envs per point, slots {args.warmup}..{args.slots}, seed {args.seed}")
    print(
        "| discipline | p | q | simulated | closed form | gap % | s.e. % | CV gap % | CV s.e. % |"
    )
    print("|---" * 9 + "|")
    for name in args.disciplines:
        report(name, args)


def grid(name: str, args: argparse.Namespace) -> list[tuple[float, float]]:
    """The ``(p, q)`` points of ``name``: Fig. 2's grids (``--only-last``: the heaviest)."""
    qs = args.q if name == "fcfs" else [args.discipline_q]
    pairs = []
    for q in qs:
        fcfs = name == "fcfs"
        rates = rate_grid(q, args.points) if fcfs else discipline_grid(name, q, args.points)
        pairs += [(p, q) for p in rates[len(rates) - (args.only_last or len(rates)) :]]
    return pairs


def report(name: str, args: argparse.Namespace) -> None:
    """Simulate ``name`` on its grid and print one row a point."""
    pairs = grid(name, args)
    p = torch.tensor([a for a, _ in pairs], dtype=torch.float64)
    q = torch.tensor([b for _, b in pairs], dtype=torch.float64)
    start = time.process_time()
    age, length = simulate(
        name, p.tolist(), q.tolist(), args.envs, args.slots, args.warmup, args.seed
    )
    elapsed = time.process_time() - start
    theory = torch.tensor([float(average_age(a, b, name)) for a, b in pairs])
    theory = theory.to(torch.float64)
    gap = 100 * (age.mean(1) / theory - 1)
    se = 100 * age.std(1) / math.sqrt(args.envs) / theory
    cv_cells = ["- | -"] * len(pairs)
    if name == "fcfs":
        cv, cv_se = control_variate(age, length, p * (1 - q) / (q - p))
        cv_gap, cv_se = 100 * (cv / theory - 1), 100 * cv_se / theory
        cv_cells = [f"{g:+.2f} | {e:.2f}" for g, e in zip(cv_gap, cv_se, strict=True)]
    for i, (a, b) in enumerate(pairs):
        simulated = f"{age[i].mean():.3f} | {theory[i]:.3f} | {gap[i]:+.2f} | {se[i]:.2f}"
        print(f"| {name} | {a:.4f} | {b} | {simulated} | {cv_cells[i]} |", flush=True)
    print(f"({name}: {elapsed:.0f} CPU s)", flush=True)


if __name__ == "__main__":
    main()
