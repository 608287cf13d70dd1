"""Held-out RMSE against gradient updates, from a run's weight snapshots.

    python scripts/run.py +experiment=learning_curve hydra.run.dir=outputs/lc_varying
    python scripts/learning_curve.py outputs/lc_varying --out outputs/reference/learning_curve

Every ``snapshots/updates_*.pt`` of the run (``train.snapshot_updates``) is evaluated as
``+experiment=evaluate checkpoint=<snapshot>`` would be, on the same held-out episodes
(``--episodes`` x ``--episode-len`` slots on each ``--networks`` setting, with the hold
estimator and the noise-control Kalman filter as bars), into ``<out>/<run name>/<snapshot>/``;
already evaluated snapshots are skipped, so the script can be rerun while training goes on.
Writes ``<out>/<run name>.csv`` (one row per snapshot and setting) and
``<out>/<run name>.png`` (the LAA's RMSE over the noise-control Kalman filter's against
updates, log axis).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from hydra import compose, initialize_config_dir

from laa_rl.runs.jobs import run

CONF = Path(__file__).resolve().parents[1] / "conf"
BASELINES = ("hold", "kalman_noise")


def evaluate_snapshots(run_dir: Path, out: Path, overrides: list[str]) -> list[dict]:
    """Evaluate every snapshot not yet evaluated; the rows of all of them."""
    rows = []
    for snapshot in sorted((run_dir / "snapshots").glob("updates_*.pt")):
        target = out / snapshot.stem
        if not (target / "metrics.json").is_file():
            command = ["+experiment=evaluate", f"checkpoint={snapshot}", *overrides]
            with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
                cfg = compose(config_name="config", overrides=command)
            run(cfg, target, overrides=command)
        rows += curve_rows(json.loads((target / "metrics.json").read_text()), snapshot)
    return rows


def curve_rows(metrics: dict, snapshot: Path) -> list[dict]:
    """One row per evaluated setting: updates, setting, the LAA's and the baselines' RMSE."""
    updates = int(snapshot.stem.split("_")[-1])
    rows = []
    for setting in metrics["settings"]:
        scores = setting["estimators"]
        row = {"updates": updates, "setting": setting["label"]}
        for name in ("laa", *BASELINES):
            if name in scores:
                row[name] = scores[name]["rmse_total"]
        rows.append(row)
    return rows


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    """The LAA's RMSE relative to the noise-control Kalman filter's on the same episodes,
    against updates (log axis), one line per setting; 1 is the filter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, setting in enumerate(dict.fromkeys(r["setting"] for r in rows)):
        mine = sorted((r for r in rows if r["setting"] == setting), key=lambda r: r["updates"])
        ratio = [r["laa"] / r["kalman_noise"] for r in mine]
        hold = mine[0]["hold"] / mine[0]["kalman_noise"]
        label = f"{setting} (hold: {hold:.2f})"
        ax.plot([r["updates"] for r in mine], ratio, "o-", color=f"C{i}", label=label)
    ax.axhline(1.0, color="k", linestyle="--", linewidth=1, label="noise-control KF")
    ax.set_xscale("log")
    ax.set_xlabel("gradient updates")
    ax.set_ylabel("LAA RMSE / KF RMSE (held-out episodes)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run with snapshots/ (train.snapshot_updates)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--episode-len", type=int, default=4000)
    parser.add_argument(
        "--networks",
        default="0.1,0.3;0.3,0.5",
        help="fixed test settings 'p,q;p,q;...' (default: 0.1,0.3;0.3,0.5)",
    )
    args = parser.parse_args()
    networks = [tuple(pair.split(",")) for pair in args.networks.split(";")]
    overrides = [
        f"eval.num_episodes={args.episodes}",
        f"eval.episode_len={args.episode_len}",
        "eval.networks=[" + ",".join(f"{{mode:fixed,p:{p},q:{q}}}" for p, q in networks) + "]",
        f"eval.baselines=[{','.join(BASELINES)}]",
    ]
    name = args.run_dir.resolve().name
    rows = evaluate_snapshots(args.run_dir, args.out / name, overrides)
    if not rows:
        raise SystemExit(f"no snapshots in {args.run_dir / 'snapshots'}")
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / f"{name}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["updates", "setting", "laa", *BASELINES])
        writer.writeheader()
        writer.writerows(rows)
    plot_curve(rows, args.out / f"{name}.png", f"learning curve: {name}")
    print(f"{len(rows)} points in {args.out / name}.csv and .png")


if __name__ == "__main__":
    main()
