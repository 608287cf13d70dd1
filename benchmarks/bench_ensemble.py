"""Benchmark: a sweep's models trained by the ensemble launcher vs the basic launcher.

    python benchmarks/bench_ensemble.py                       # Fig. 4's six with-age models
    python benchmarks/bench_ensemble.py --seeds 3 --skip-basic
    python benchmarks/bench_ensemble.py --device cuda         # the same on a GPU

The jobs are Fig. 4's with-age linear-vehicle models (``+experiment=fig4_age_vs_noage
system=linear_vehicle estimator.use_age=true``, the six ``pq`` settings, ``--seeds`` seeds
each) at the quick budget scaled by ``--episode-len`` (quick: 1000 slots an episode, 4
rounds; the default 250 keeps 4 rounds of 250 slots: a quarter of the updates). Both
sides run in this process, one after the other (``--order``), with the same torch threads
(``--threads``: the jobs' ``num_threads``, 1 by default as ``conf/config.yaml``; ``default``
keeps torch's own, one per core):

* **basic**: each job as the basic launcher runs it, ``laa_rl.runs.jobs.run`` (train, evaluate,
  write), one by one; its mean is "one model";
* **ensemble**: what ``hydra/launcher=ensemble`` does: the groups of
  :func:`laa_rl.ensemble.launching.plan_groups` trained by ``train_ensemble``, every job
  finished by ``laa_rl.runs.jobs.run`` (its evaluation) in ``--eval-workers`` forked
  processes (the launcher's ``eval_workers``; default: one per core), the others alone.

Printed: a ``SUMMARY`` line per side (wall seconds, training and evaluation apart, the
threads and workers, the load average before and after) and the ratio to one model.
``--json`` also writes them. The paper-budget line (``--paper-rate``) times
``--paper-slots`` slots of ``train=paper``'s loop (one env a model, one update a slot) for
one model alone and for the six settings in one ensemble, and multiplies by the preset's
planned slots (200 x 40000 = 8e6 updates a model).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from laa_rl.ensemble import train_ensemble
from laa_rl.ensemble.launching import plan_groups
from laa_rl.ensemble.workers import run_calls, worker_count
from laa_rl.runs.jobs import run
from laa_rl.train import train

CONF = str(Path(__file__).resolve().parents[1] / "conf")
PQ = ("q03_p001", "q03_p01", "q03_p0297", "q05_p001", "q05_p03", "q05_p0499")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=1, help="seeds per setting")
    ap.add_argument("--episode-len", type=int, default=250, help="slots (quick: 1000)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--collect", default="shared", choices=("shared", "separate"))
    ap.add_argument("--skip-basic", action="store_true", help="ensemble side only")
    ap.add_argument("--threads", default="1", help="torch threads of both sides, or 'default'")
    ap.add_argument("--eval-workers", type=int, default=None, help="default: one per core")
    ap.add_argument("--order", choices=("basic-first", "ensemble-first"), default="basic-first")
    ap.add_argument("--basic-jobs", type=int, default=None, help="time only the first N")
    ap.add_argument("--paper-rate", action="store_true", help="the train=paper cost line")
    ap.add_argument("--paper-slots", type=int, default=500, help="slots timed for it")
    ap.add_argument("--json", type=Path, default=None)
    return ap.parse_args(argv)


def job_configs(args) -> list:
    overrides = [
        "+experiment=fig4_age_vs_noage", "system=linear_vehicle", "estimator.use_age=true",
        "train=quick", "eval=quick", "logger.backend=none", "train.progress=false",
        f"train.episode_len={args.episode_len}", f"device={args.device}",
        f"num_threads={'null' if args.threads == 'default' else int(args.threads)}",
    ]  # fmt: skip
    cfgs = []
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        for seed in range(args.seeds):
            for pq in PQ:
                cfgs.append(compose("config", overrides=[*overrides, f"pq={pq}", f"seed={seed}"]))
    return cfgs


def basic(cfgs, root: Path) -> dict:
    """Each job alone: train + evaluate, timed apart."""
    train_s, total_s, scores = [], [], []
    for i, cfg in enumerate(cfgs):
        start = time.perf_counter()
        metrics = run(cfg, root / f"basic{i}")
        total_s.append(time.perf_counter() - start)
        train_s.append(metrics["train"]["seconds"])
        scores.append(laa_score(metrics))
    return {"jobs": len(cfgs), "total_s": sum(total_s), "per_job_s": total_s,
            "train_loop_s": train_s, "laa": scores}  # fmt: skip


def laa_score(metrics: dict) -> list:
    """``[rmse, ci_low, ci_high]`` of the LAA on its training network, true age."""
    setting = next(s for s in metrics["settings"] if s.get("age_key", "age") == "age")
    laa = setting["estimators"]["laa"]
    return [laa["rmse_total"], *laa["rmse_total_ci95"]]


def ensemble(cfgs, root: Path, collect: str, eval_workers: int | None = None) -> dict:
    """The ensemble launcher's work: groups trained together, their jobs finished in
    ``eval_workers`` processes, the others alone."""
    start = time.perf_counter()
    groups, alone = plan_groups(cfgs, max_models=64)
    trained = {}
    for members in groups:
        dirs = [root / f"ens{i}" for i in members]
        results = train_ensemble([cfgs[i] for i in members], dirs, collect=collect)
        trained.update(zip(members, results, strict=True))
    train_done = time.perf_counter()
    positions = sorted(trained)
    calls = [
        lambda i=i: run(cfgs[i], root / f"ens{i}", train_fn=lambda _c, _d, r=trained[i]: r)
        for i in positions
    ]
    workers = worker_count(eval_workers, len(calls), [cfgs[i].num_threads for i in positions])
    metrics = dict(zip(positions, run_calls(calls, workers), strict=True))
    for i, cfg in enumerate(cfgs):
        if i not in metrics:
            metrics[i] = run(cfg, root / f"ens{i}")
    end = time.perf_counter()
    scores = [laa_score(metrics[i]) for i in range(len(cfgs))]
    return {"jobs": len(cfgs), "groups": [len(g) for g in groups], "alone": len(alone),
            "train_s": train_done - start, "total_s": end - start, "eval_workers": workers,
            "laa": scores}  # fmt: skip


def paper_rate(args) -> dict:
    """Seconds per slot of ``train=paper`` (one env a model, an update every slot) for one
    model trained alone (``laa_rl.train.train``) and the six settings in one ensemble,
    timed over ``--paper-slots`` slots of the real loop (after the scale warm-up), and what
    the preset's planned slots cost at those rates."""
    overrides = [
        "train=paper", "logger.backend=none", "train.progress=false", "num_threads=1",
        "train.episodes=1", f"train.episode_len={args.paper_slots}", "train.learning_starts=1",
        "train.scaling_envs=16", "train.scaling_warmup=50", "train.buffer_size=100000",
        f"device={args.device}",
    ]  # fmt: skip
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        paper = compose("config", overrides=["train=paper"])
        cfgs = [compose("config", overrides=[*overrides, f"+pq={pq}"]) for pq in PQ]
    planned = int(paper.train.episodes) * int(paper.train.episode_len)  # slots = updates
    with tempfile.TemporaryDirectory() as tmp:
        lone = train(cfgs[1], Path(tmp) / "lone")
        together = train_ensemble(cfgs, [Path(tmp) / f"e{i}" for i in range(len(cfgs))])
    lone_s = lone.seconds / args.paper_slots
    ens_s = together[0].seconds / args.paper_slots
    return {
        "planned_slots": planned,
        "lone_s_per_slot": lone_s,
        "ensemble6_s_per_slot": ens_s,
        "one_model_hours": lone_s * planned / 3600,
        "six_alone_hours": 6 * lone_s * planned / 3600,
        "six_ensemble_hours": ens_s * planned / 3600,
    }


def set_threads(threads: str) -> str:
    """Both sides' torch threads (``default``: torch's own); what they are, in words."""
    if threads != "default":
        torch.set_num_threads(int(threads))
    default = " (torch's default)" if threads == "default" else ""
    return f"{torch.get_num_threads()} torch thread(s){default}"


def load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    threads = set_threads(args.threads)
    result: dict = {"device": args.device, "episode_len": args.episode_len, "seeds": args.seeds,
                    "threads": threads}  # fmt: skip
    if args.paper_rate:
        result["paper"] = paper_rate(args)
        print(json.dumps(result["paper"], indent=2))
    else:
        cfgs = job_configs(args)
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            sides = ["basic", "ensemble"] if args.order == "basic-first" else ["ensemble", "basic"]
            for side in sides:
                if side == "basic" and args.skip_basic:
                    continue
                before = load()
                if side == "basic":
                    result["basic"] = basic(cfgs[: args.basic_jobs], root)
                else:
                    result["ensemble"] = ensemble(cfgs, root, args.collect, args.eval_workers)
                result[side]["load"] = f"{before} -> {load()}"
            print_summary(result, threads)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def print_summary(result: dict, threads: str) -> None:
    """One ``SUMMARY`` line per side, the ratio, each job's RMSE beside its lone run's."""
    ens = result["ensemble"]
    if "basic" in result:
        b = result["basic"]
        one = result["one_model_s"] = b["total_s"] / b["jobs"]
        print(f"SUMMARY basic: {b['jobs']} jobs {b['total_s']:.1f} s, one model {one:.1f} s "
              f"(training {sum(b['train_loop_s']) / b['jobs']:.1f} s); {threads}, one process; "
              f"{b['load']}")  # fmt: skip
    print(f"SUMMARY ensemble: {ens['jobs']} jobs (groups {ens['groups']}, {ens['alone']} alone) "
          f"{ens['total_s']:.1f} s (training {ens['train_s']:.1f} s, evaluation "
          f"{ens['total_s'] - ens['train_s']:.1f} s in {ens['eval_workers']} process(es)); "
          f"{threads}; {ens['load']}")  # fmt: skip
    if "basic" not in result:
        return
    result["ratio"] = ens["total_s"] / result["one_model_s"]
    print(f"SUMMARY ratio: ensemble / one model = {result['ratio']:.2f}x")
    pairs = zip(result["basic"]["laa"], ens["laa"], strict=False)  # --basic-jobs
    for i, (alone, together) in enumerate(pairs):
        inside = alone[1] <= together[0] <= alone[2]
        print(
            f"  job {i}: LAA RMSE alone {alone[0]:.4g} [{alone[1]:.4g}, {alone[2]:.4g}], "
            f"in the ensemble {together[0]:.4g}{'' if inside else '  (outside)'}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
