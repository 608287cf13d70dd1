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

``--planned`` runs the FCFS points a block of slots at a time through the queue's own block
plan (:func:`laa_rl.network.slots.plan_slots`, what :class:`~laa_rl.network.FCFSQueue`
steps, without the payloads), ~80 ns an env-slot (~2.5x faster), for the long runs the
heaviest points need (near ``p = q`` the plain estimate's variance per env-slot grows as
``(1 - p/q)^-2``):
e.g. ``--planned --q 0.3 --only-last 1 --envs 1024 --slots 12000000 --warmup 500000``.
``--checkpoint FILE`` saves the run every ``--save-every`` blocks and resumes from it.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import torch

from laa_rl.figures.age_vs_rate import discipline_grid, rate_grid
from laa_rl.network import DISCIPLINES, MODELS, average_age
from laa_rl.network.slots import plan_slots
from laa_rl.ring_buffer import grow_ring, grown_capacity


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


@torch.no_grad()
def simulate_planned(
    p: list[float],
    q: list[float],
    envs: int,
    slots: int,
    warmup: int,
    seed: int,
    block: int = 64,
    checkpoint: Path | None = None,
    save_every: int = 2000,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`simulate` for FCFS, a block of ``block`` slots at a time through
    :func:`~laa_rl.network.slots.plan_slots` (the stamps only: the age needs no payload).
    ``slots`` and ``warmup`` are rounded up to whole blocks."""
    num = len(p) * envs
    pq = torch.tensor([p, q], dtype=torch.float32).repeat_interleave(envs, dim=1)
    run = {
        "block": 0,
        "capacity": 1024,
        "stamps": torch.zeros(1024 * num + 2, dtype=torch.int64),
        "state": torch.zeros(3, num, dtype=torch.int64),
        "held": torch.zeros(num, dtype=torch.int64),  # y(0): stamp 0
        "sums": torch.zeros(2, num, dtype=torch.float64),  # age, queue length
        "generator": torch.Generator().manual_seed(seed).get_state(),
    }
    run["stamps"][1024 * num] = -1
    if checkpoint is not None and checkpoint.exists():
        run = torch.load(checkpoint)
        print(f"(resumed at slot {run['block'] * block})", flush=True)
    generator = torch.Generator()
    generator.set_state(run["generator"])
    env_index = torch.arange(num)
    blocks, first = -(-slots // block), -(-warmup // block)
    while run["block"] < blocks:
        _grow(run, num, block)
        uniforms = torch.rand(block, 2, num, generator=generator)
        plan = plan_slots(uniforms, pq, run["state"], run["stamps"], run["capacity"], env_index)
        held = torch.maximum(plan.stamps.cummax(0).values, run["held"])
        if run["block"] >= first:
            run["sums"][0] += (plan.slots - held).sum(0)
            run["sums"][1] += plan.lengths().sum(0)
        run["held"], run["state"] = held[-1], plan.state(block - 1)
        run["block"] += 1
        if checkpoint is not None and (run["block"] % save_every == 0 or run["block"] == blocks):
            run["generator"] = generator.get_state()
            torch.save(run, f"{checkpoint}.tmp")
            os.replace(f"{checkpoint}.tmp", checkpoint)
    means = run["sums"] / ((blocks - first) * block)
    return means[0].view(len(p), envs), means[1].view(len(p), envs)


def _grow(run: dict, num: int, block: int) -> None:
    """Room in the stamp ring for the longest queue plus a block (plan_slots' contract)."""
    capacity = run["capacity"]
    longest = int((run["state"][1] - run["state"][2]).max())
    if 4 * (longest + block) <= 3 * capacity:
        return
    grown = grown_capacity(capacity, 2 * (longest + block))
    ring = run["stamps"][: capacity * num].view(capacity, num)
    stamps = torch.zeros(grown * num + 2, dtype=torch.int64)
    stamps[: grown * num] = grow_ring(ring, grown, run["state"][2]).flatten()
    stamps[grown * num] = -1
    run["stamps"], run["capacity"] = stamps, grown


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
    parser.add_argument("--p", type=float, nargs="+", help="FCFS's points (p, one a --q)")
    parser.add_argument("--envs", type=int, default=512, help="envs per point")
    parser.add_argument("--slots", type=int, default=200_000)
    parser.add_argument("--warmup", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--planned", action="store_true", help="FCFS by its block plan")
    parser.add_argument("--block", type=int, default=64, help="slots a block (--planned)")
    parser.add_argument("--checkpoint", type=Path, help="save and resume here (--planned)")
    parser.add_argument("--save-every", type=int, default=2000, help="blocks (--planned)")
    args = parser.parse_args(argv)
    if args.planned:
        args.disciplines = ["fcfs"]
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
    if name == "fcfs" and args.p:
        return list(zip(args.p, qs, strict=True))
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
    common = (p.tolist(), q.tolist(), args.envs, args.slots, args.warmup, args.seed)
    if args.planned:
        age, length = simulate_planned(*common, args.block, args.checkpoint, args.save_every)
    else:
        age, length = simulate(name, *common)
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
