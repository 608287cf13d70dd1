"""Generate the small network traces shipped in examples/traces/ (deterministic, seeded).

    python scripts/make_trace.py           # examples/traces/{link.csv,opportunities.txt}
    python scripts/make_trace.py --out DIR

``link.csv`` is a per-packet log (``sent_at``, ``received_at`` in seconds; empty: lost) of a
sensor sending at the times of a Poisson process (2.5 packets/s, 1200 s) over a link whose
one-way delay is 20 ms of propagation plus log-normal jitter (median 150 ms, sigma 0.6),
three times longer while the link is congested, and whose losses are bursty: a
continuous-time two-state channel (congested 10% of the time, mean sojourn 4 s) losing 1%
of the packets when clear and 40% when congested. Independent delays reorder packets.

``opportunities.txt`` is a delivery-opportunity trace in mahimahi's format (one integer ms
timestamp a line; the trace repeats with its last timestamp as the period): 120 s of a
link whose delivery rate wanders between 2 and 8 opportunities per second.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SEED = 20


def packet_log(rng: np.random.Generator, duration_s: float = 1200.0) -> list[str]:
    """The CSV lines (header first) of the per-packet log."""
    sent = np.cumsum(rng.exponential(1 / 2.5, size=int(duration_s * 2.5 * 1.2)))
    sent = sent[sent < duration_s]
    # the channel: alternating clear / congested sojourns (exponential, means 36 s / 4 s)
    edges, congested, t = [0.0], [False], 0.0
    while t < duration_s:
        t += rng.exponential(4.0 if congested[-1] else 36.0)
        edges.append(t)
        congested.append(not congested[-1])
    state = np.array(congested)[np.searchsorted(edges, sent, side="right") - 1]
    delay = 0.02 + np.exp(np.log(0.15) + 0.6 * rng.standard_normal(len(sent)))
    delay = np.where(state, 3 * delay, delay)
    lost = rng.random(len(sent)) < np.where(state, 0.4, 0.01)
    lines = ["sent_at,received_at"]
    for s, d, gone in zip(sent, delay, lost, strict=True):
        lines.append(f"{s:.6f}," if gone else f"{s:.6f},{s + d:.6f}")
    return lines


def opportunities(rng: np.random.Generator, duration_ms: int = 120_000) -> list[str]:
    """The mahimahi lines: a Bernoulli opportunity each ms at a slowly wandering rate."""
    steps = rng.standard_normal(duration_ms // 1000 + 1) * 0.8
    rate_per_s = np.clip(5 + np.cumsum(steps), 2, 8)  # one rate per second
    rate = np.repeat(rate_per_s, 1000)[:duration_ms] / 1000
    stamps = np.flatnonzero(rng.random(duration_ms) < rate) + 1
    return [str(int(ms)) for ms in stamps]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "examples" / "traces")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    (args.out / "link.csv").write_text("\n".join(packet_log(rng)) + "\n")
    (args.out / "opportunities.txt").write_text("\n".join(opportunities(rng)) + "\n")
    print(f"wrote {args.out / 'link.csv'} and {args.out / 'opportunities.txt'}")


if __name__ == "__main__":
    main()
