"""The paper's figures (Figs. 3-7) and a markdown table from a set of run directories.

    python scripts/make_figures.py 'multirun/*/*' --out figures/
    python scripts/make_figures.py outputs/2026-01-01 multirun/2026-01-02 --out figures/

Each argument is a run directory, a folder above run directories, or a glob (quote it);
a run directory holds ``metrics.json`` (and ``.hydra/config.yaml``), as ``scripts/run.py``
writes. Writes into ``--out``: one PNG per figure panel, ``<figure>_<system>_q<q>.png``
(grouped bars of RMSE vs p per estimator with 95% CIs: over seeds where runs of several
seeds give the value, their mean; else over episodes; see ``laa_rl.figures.report``),
``results.md`` (the numbers behind every figure) and ``records.csv`` (every score of
every run, with per-component RMSEs).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from laa_rl.figures.plots import plot_rmse_bars
from laa_rl.figures.report import (
    collect,
    figure_file_stem,
    figure_groups,
    find_runs,
    markdown_table,
    write_records_csv,
)


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, collect runs, write figures and tables; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run directories, parents of them, or globs")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--linear-y", action="store_true", help="linear RMSE axis (default log)")
    args = parser.parse_args(argv)

    runs = find_runs(args.runs)
    if not runs:
        print(f"error: no run directory (with metrics.json) in {args.runs}", file=sys.stderr)
        return 2
    records = collect(runs)
    report = figure_groups(records)
    args.out.mkdir(parents=True, exist_ok=True)
    for fig in report.figures:
        groups = {
            f"{p:g}": {s: (r.rmse, *r.interval) for s, r in group.items()}
            for p, group in fig.groups.items()
        }
        path = plot_rmse_bars(
            groups,
            args.out / f"{figure_file_stem(fig)}.png",
            title=f"{fig.title}\n{fig.system}, q = {fig.q:g}",
            ylabel="RMSE (units of the estimated components)",
            series=fig.series,
            log_y=not args.linear_y,
        )
        print(f"wrote {path}")
    table = args.out / "results.md"
    table.write_text(markdown_table(report))
    write_records_csv(records, args.out / "records.csv")
    print(f"wrote {table} and {args.out / 'records.csv'} ({len(runs)} runs, {len(records)} scores)")
    for conflict in report.conflicts:
        print(f"warning: differing values across runs: {conflict}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
