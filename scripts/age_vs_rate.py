"""Figure 2: mean age vs arrival rate p for q = 0.3 and 0.5, closed form vs simulation.

    python scripts/age_vs_rate.py [--out DIR] [--slots 20000] [--replicas 16]
    python scripts/age_vs_rate.py --disciplines fcfs blocking --discipline-q 0.5

Writes ``metrics.json``, ``figures/fig2_age_vs_rate.png`` (FCFS, per q) and
``figures/fig2_disciplines.png`` (FCFS, LCFS with preemption, blocking and Geo/Geo/1/2* at
one q; ``--disciplines`` with no name: none) into a run directory (default
``outputs/age_vs_rate/<date>_<time>/``).
"""

from __future__ import annotations

import argparse

from laa_rl.figures.age_vs_rate import run
from laa_rl.network import DISCIPLINES


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="run directory to write")
    parser.add_argument("--q", type=float, nargs="+", default=[0.3, 0.5])
    parser.add_argument("--points", type=int, default=12, help="values of p per q")
    parser.add_argument("--replicas", type=int, default=16, help="envs per (p, q)")
    parser.add_argument("--slots", type=int, default=20_000)
    parser.add_argument("--warmup", type=int, default=2_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--disciplines",
        nargs="*",
        default=list(DISCIPLINES),
        choices=DISCIPLINES,
        help="curves of the per-discipline figure",
    )
    parser.add_argument("--discipline-q", type=float, default=0.5)
    args = parser.parse_args(argv)
    out = run(
        args.out,
        qs=args.q,
        n_points=args.points,
        replicas=args.replicas,
        slots=args.slots,
        warmup=args.warmup,
        seed=args.seed,
        disciplines=args.disciplines,
        discipline_q=args.discipline_q,
    )
    print(f"wrote {out / 'metrics.json'} and {out / 'figures' / 'fig2_age_vs_rate.png'}")


if __name__ == "__main__":
    main()
