"""A trained LAA estimating a plant online from timestamped packets (``docs/online.md``).

    python examples/online_estimation.py                        # 2 vehicles, 600 slots
    python examples/online_estimation.py --streams 8 --slots 4000
    python examples/online_estimation.py --write-log packets.csv  # also write the packets

A simulated plant (the linear vehicle, or the cartpole with ``--model`` a cartpole model)
sends its measurement over a laa-rl network (the FCFS Geo/Geo/1 queue of
``NetworkTransform``, p = 0.1, q = 0.3 by default) to a service that sees only packets: a
payload, its send time on a wall clock (seconds since the epoch, with jitter within the
slot) and its reception time. Every 10th packet arrives twice, and one arrives corrupted
(a NaN). The service runs :class:`laa_rl.online.OnlineEstimator` on a reference model and
asks for an estimate in every slot of wall-clock time; the script prints the RMSE of the
LAA, the hold estimator and the model-based filter of the run, online, against the truth,
and how the packets were counted.
"""

from __future__ import annotations

import argparse
import csv
import math
import warnings

import torch
from torchrl.envs.utils import RandomPolicy

from laa_rl.envs import make_env
from laa_rl.online import OnlineEstimator

DEFAULT_MODEL = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"
EPOCH_S = 1.8e9  # the wall clock's time at the plant's slot 0


def simulate(system: str, p: float, q: float, streams: int, slots: int, seed: int):
    """A rollout ``[streams, slots]`` of the plant behind the network."""
    env = make_env(
        {"name": system}, {"mode": "fixed", "p": p, "q": q}, {}, num_envs=streams, seed=seed
    )
    torch.manual_seed(seed)
    with torch.no_grad():
        return env.rollout(slots, RandomPolicy(env.action_spec), break_when_any_done=False)


def packets(td, dt: float, seed: int) -> list[dict]:
    """The packets as the service sees them, in order of reception: each stream's first
    measurement at slot 0, then every delivered one (wall-clock send and receive times with
    sub-slot jitter; every 10th duplicated, one corrupted)."""
    gen = torch.Generator().manual_seed(seed)
    n, t_len = td.batch_size
    out = []
    for stream in range(n):
        out.append(
            {
                "measurement": td["received_measurement"][stream, 0].tolist(),
                "sent_at": EPOCH_S,
                "received_at": EPOCH_S,
                "stream": stream,
            }
        )
    delivered = td["delivered"][..., 0].clone()
    delivered[:, 0] = False
    for stream, slot in sorted(delivered.nonzero().tolist(), key=lambda e: (e[1], e[0])):
        jitter = (torch.rand(2, generator=gen) * 0.4 * dt).tolist()  # within the slot
        stamp = int(td["delivered_stamp"][stream, slot, 0])
        out.append(
            {
                "measurement": td["delivered_measurement"][stream, slot].tolist(),
                "sent_at": EPOCH_S + stamp * dt + jitter[0],
                "received_at": EPOCH_S + slot * dt + jitter[1],
                "stream": stream,
                "truth": td["measurement"][stream, slot].tolist(),
            }
        )
    for i in range(len(out) - 1, n, -10):  # duplicates, arriving right after the original
        out.insert(i + 1, dict(out[i]))
    bad = dict(out[len(out) // 2])
    bad["measurement"] = [math.nan, *bad["measurement"][1:]]
    out.insert(len(out) // 2, bad)
    return out


def run(
    model: str,
    p: float,
    q: float,
    streams: int,
    slots: int,
    seed: int,
    write_log: str | None = None,
) -> dict[str, float]:
    """Simulate, estimate online; returns ``{estimator: RMSE}`` over every stream and slot."""
    names = ["laa", "hold"]
    online = {
        name: OnlineEstimator.from_name(model, estimator=name, num_streams=streams)
        for name in names
    }
    filters = [b for b in ("kalman_noise", "ukf_held") if b.split("_")[0] in _filter_of(online)]
    for name in filters:
        online[name] = OnlineEstimator.from_name(model, estimator=name, num_streams=streams)
    laa = online["laa"]
    dt, d = laa.dt, laa.target_dim
    td = simulate(laa.info["system"], p, q, streams, slots, seed)
    log = packets(td, dt, seed)
    if write_log:
        _write_log(write_log, log, laa)
    refused = 0
    sq_err = {name: torch.zeros(d, dtype=torch.float64) for name in online}
    truth = td["measurement"][..., :d].double()
    next_packet = 0
    for slot in range(slots):
        now = EPOCH_S + slot * dt + 0.45 * dt  # the service asks late in each slot
        while next_packet < len(log) and log[next_packet]["received_at"] <= now:
            packet = {k: v for k, v in log[next_packet].items() if k != "truth"}
            next_packet += 1
            for est in online.values():
                try:
                    est.receive_packet(packet)
                except ValueError:
                    refused += est is laa  # a bad packet: refused, nothing changed
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for name, est in online.items():
                out = est.estimate(now)
                sq_err[name] += (out.estimate - truth[:, slot]).pow(2).sum(0)
    counts = laa.counts.sum(0).tolist()
    print(f"{model}: {streams} streams x {slots} slots of {dt} s, p={p}, q={q}")
    print(
        f"packets: accepted {counts[0]}, duplicates {counts[2]}, stale {counts[1]}, "
        f"clamped {counts[3]}, refused {refused}"
    )
    rmse = {name: math.sqrt(float(s.sum()) / (streams * slots)) for name, s in sq_err.items()}
    for name, value in rmse.items():
        print(f"  online RMSE {name:>12}: {value:.4f}  ({value / rmse['hold']:.2f} x hold)")
    return rmse


def _filter_of(online: dict) -> str:
    return "kalman" if online["laa"].info["system"] == "linear_vehicle" else "ukf"


def _write_log(path: str, log: list[dict], online: OnlineEstimator) -> None:
    """The packets as a packet log for ``scripts/estimate.py`` (without the corrupt one)."""
    m = online.measurement_dim
    header = ["received_at", "sent_at", "stream", *[f"y{i}" for i in range(m)]]
    header += [f"truth_{c}" for c in online.components]
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for packet in log:
            if any(math.isnan(v) for v in packet["measurement"]):
                continue
            truth = packet.get("truth", packet["measurement"])[: online.target_dim]
            writer.writerow(
                [
                    f"{packet['received_at']:.4f}",
                    f"{packet['sent_at']:.4f}",
                    packet["stream"],
                    *[f"{v:.6g}" for v in packet["measurement"]],
                    *[f"{v:.6g}" for v in truth],
                ]
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=DEFAULT_MODEL, help="a name of models.json")
    parser.add_argument("--p", type=float, default=0.1)
    parser.add_argument("--q", type=float, default=0.3)
    parser.add_argument("--streams", type=int, default=2)
    parser.add_argument("--slots", type=int, default=600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-log", help="also write the packets as a CSV packet log")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run(args.model, args.p, args.q, args.streams, args.slots, args.seed, args.write_log)


if __name__ == "__main__":
    main()
