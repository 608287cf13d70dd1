"""Wall time of one evaluation pass (``laa_rl.evaluate.evaluate_network``) at a budget.

``python benchmarks/bench.py eval [--system linear_vehicle] [--p 0.1 --q 0.3] [--episodes 200]
[--slots 40000] [--reference-slots 2000]``

One network setting, every estimator of the paper's figures side by side in one pass with the
controls over the network: the LAA (untrained: its weights do not change the cost), ``hold``
and the filters (linear vehicle: the KF with ``noise``, ``held`` and ``known`` controls, the
last given the applied controls; cartpole: the UKF with ``held`` and ``known``), true age, as
:func:`~laa_rl.evaluate.evaluate_config` runs them: the estimators run on their
whole-sequence paths after the rollout (``defer``). The reference, measured in the same run,
is the slot-by-slot path of the same evaluation over ``--reference-slots`` slots (two passes:
a known-control filter stepped needs the known-control age layer), extrapolated linearly to
``--slots`` -- optimistic for the UKF at heavy load, whose per-slot cost grows with the age
(``bench.py filters`` models that).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from laa_rl.evaluate import evaluate_network
from laa_rl.factories import make_laa, make_run_env, system_dims

CONF = Path(__file__).resolve().parents[1] / "conf"
BASELINES = {
    "linear_vehicle": ["hold", "kalman_noise", "kalman_held", "kalman_known"],
    "cartpole": ["hold", "ukf_held", "ukf_known"],
}


def timed(cfg, laa, network: dict, names: list[str], slots: int, defer: bool) -> float:
    cfg.eval.episode_len = slots
    _, seconds = evaluate_network(cfg, laa, network, names=names, age_keys=["age"], defer=defer)
    return seconds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", default="linear_vehicle", choices=sorted(BASELINES))
    parser.add_argument("--p", type=float, default=0.1)
    parser.add_argument("--q", type=float, default=0.3)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--slots", type=int, default=40000)
    parser.add_argument("--reference-slots", type=int, default=2000, help="0: skip")
    parser.add_argument("--baselines", default=None, help="comma-separated; default: all above")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = [f"system={args.system}", f"eval.num_episodes={args.episodes}"]
    with initialize_config_dir(str(CONF), version_base=None):
        cfg = compose("config", overrides=overrides)
    network = {"mode": "fixed", "p": args.p, "q": args.q}
    cfg.network = network
    laa = make_laa(cfg, *system_dims(make_run_env(cfg, num_envs=1, seed=0))).eval()
    names = args.baselines.split(",") if args.baselines else BASELINES[args.system]
    row = dict(vars(args))
    row["seconds"] = timed(cfg, laa, network, names, args.slots, True)
    total = row["seconds"]
    line = (
        f"{args.system} p={args.p} q={args.q}: {args.episodes} x {args.slots} slots, LAA + "
        f"{', '.join(names)}, one pass: {total / 60:.2f} min"
    )
    if args.reference_slots:  # stepped, a known-control filter needs the known-control layer
        stepped = [n for n in names if not n.endswith("_known")]
        ref = timed(cfg, laa, network, stepped, args.reference_slots, False)
        cfg.age.known_control = True
        ref += timed(
            cfg, None, network, [n for n in names if n not in stepped], args.reference_slots, False
        )
        row["stepped_extrapolated_s"] = ref * args.slots / args.reference_slots
        row["speedup"] = row["stepped_extrapolated_s"] / total
        line += (
            f"; slot by slot (two passes), extrapolated: "
            f"{row['stepped_extrapolated_s'] / 60:.2f} min (x{row['speedup']:.1f})"
        )
    print(line, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()
