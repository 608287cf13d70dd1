"""Estimates with error bars from a recorded packet log (``docs/online.md``).

    python scripts/estimate.py --model NAME --packets log.csv --out estimates.csv
    python scripts/estimate.py --checkpoint run_dir/checkpoint.pt --packets log.csv \
        --out estimates.csv --period 0.1 --plot estimates.png

A plain command line (argparse): the model comes from a checkpoint (``--checkpoint``, its
config gives the system, ``dt`` and age settings), a reference name of
``outputs/reference/models.json`` (``--model``) or an exported step (``--export``), not from
a config, so there is nothing for Hydra to compose. The log is a CSV of ``received_at``,
``sent_at``, the measurement columns and optionally ``stream`` and ``truth_<component>``
(``examples/data/packets_linear_vehicle.csv``); the output has one row per packet, or per
``--period`` seconds, with the estimate, its age and its error bar.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from laa_rl.online import OnlineEstimator
from laa_rl.online.packet_log import PacketLog, estimate_log, read_packet_log, write_rows


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a checkpoint file or a run directory")
    source.add_argument("--model", help="a name of outputs/reference/models.json")
    source.add_argument("--export", help="an exported step (scripts/export_step.py)")
    parser.add_argument("--estimator", default="laa", help="laa (default) or a baseline name")
    parser.add_argument("--packets", type=Path, required=True, help="the packet log (CSV)")
    parser.add_argument("--out", type=Path, required=True, help="the estimates (CSV)")
    parser.add_argument(
        "--period", type=float, help="seconds between estimates (default: one estimate per packet)"
    )
    parser.add_argument("--plot", type=Path, help="draw the estimates into this image")
    parser.add_argument("--stream", type=int, default=0, help="the stream --plot draws")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def load_model(args: argparse.Namespace, num_streams: int) -> OnlineEstimator:
    """The online model the arguments name, for ``num_streams`` streams."""
    if args.export:
        if args.estimator != "laa":
            raise SystemExit("--export holds an LAA: drop --estimator")
        return OnlineEstimator.from_export(args.export, num_streams=num_streams)
    kwargs = {"estimator": args.estimator, "num_streams": num_streams}
    if args.model:
        return OnlineEstimator.from_name(args.model, **kwargs)
    return OnlineEstimator.from_checkpoint(args.checkpoint, **kwargs)


def plot(path: Path, rows: list[dict], log: PacketLog, online: OnlineEstimator, stream: int):
    """One panel per component: the estimate, its band (+- the error bar), the received
    measurements and, when the log has it, the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = [r for r in rows if r["stream"] == stream]
    if not mine:
        raise SystemExit(f"--stream {stream}: no estimate of that stream")
    packets = log.stream == stream
    times = [r["time"] for r in mine]
    fig, axes = plt.subplots(
        len(online.components),
        1,
        sharex=True,
        figsize=(8, 2.2 * len(online.components)),
        squeeze=False,
    )
    for i, (name, ax) in enumerate(zip(online.components, axes[:, 0], strict=True)):
        est = [r[f"estimate_{name}"] for r in mine]
        err = [r[f"error_{name}"] for r in mine]
        ax.plot(times, est, lw=1.2, label="estimate")
        lo = [e - b for e, b in zip(est, err, strict=True)]
        hi = [e + b for e, b in zip(est, err, strict=True)]
        ax.fill_between(times, lo, hi, alpha=0.25, label="+- expected RMSE")
        ax.plot(
            log.received_at[packets],
            log.measurement[packets, i],
            "k.",
            ms=4,
            label="received measurement (at reception)",
        )
        if log.truth is not None and name in log.truth_components:
            j = log.truth_components.index(name)
            ax.plot(log.received_at[packets], log.truth[packets, j], "g-", lw=0.8, label="truth")
        ax.set_ylabel(name)
    axes[0, 0].legend(fontsize=7, loc="best")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    log = read_packet_log(args.packets)
    online = load_model(args, num_streams=int(log.stream.max()) + 1)
    progress = None if args.no_progress else (lambda steps: tqdm(steps, desc="packets"))
    rows = estimate_log(online, log, period=args.period, progress=progress)
    write_rows(args.out, rows)
    if args.plot:
        plot(args.plot, rows, log, online, args.stream)
    counts = {
        name: int(v)
        for name, v in zip(
            ("accepted", "stale", "duplicate", "future"), online.counts.sum(0).tolist(), strict=True
        )
    }
    print(f"{len(rows)} estimates -> {args.out}; packets: {counts}", file=sys.stderr)


if __name__ == "__main__":
    main()
