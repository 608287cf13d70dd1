"""The online estimator's cost per call, against filterpy's KF step timed in the same run.

``python benchmarks/online.py [--calls 2000] [--streams 1024] [--threads 1]``

* ``single``: one ``receive`` (a packet every slot) + one ``estimate`` (one slot later) of
  one stream, the LAA of a reference checkpoint: the median of ``--calls`` pairs, and its
  ratio to filterpy's ``KalmanFilter.predict() + update()`` on the vehicle's 4-state model
  (median per step), the cost of the lightest model-based step in Python;
* ``batch``: the same pair for ``--streams`` streams at once (one batched call each);
* ``laa_step_alone``: the LAA's own step (``LAA.step``, no wrapper) on 1 and ``--streams``
  rows, the floor under a pair (what the wrapper adds is the difference);
* ``memory``: the bytes of the online state (``state_dict``) per stream after 10 and after
  ``5 --calls`` slots, and the growth of the process's allocated Python memory
  (``tracemalloc``) over ``--calls`` slots and over the ``4 --calls`` after them, which a
  history growing with the stream would show.

The figures go to ``benchmarks/README.md`` (the median of each; the machine and threads
printed).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import tracemalloc

import numpy as np
import torch
from filterpy.kalman import KalmanFilter

from laa_rl.online import OnlineEstimator
from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices

MODEL = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"


def time_pairs(online: OnlineEstimator, calls: int, streams: int) -> list[float]:
    """Seconds of each ``receive`` + ``estimate`` pair (a packet a slot, ``streams``)."""
    dt = online.dt
    ids = torch.arange(streams)
    payload = torch.randn(streams, online.measurement_dim)
    online.receive(payload, torch.zeros(streams), ids, received_at=0.0)
    online.estimate(0.0, ids)
    out = []
    for k in range(1, calls + 1):
        sent = torch.full((streams,), (k - 3) * dt, dtype=torch.float64)  # age 3 on arrival
        start = time.perf_counter()
        online.receive(payload, sent, ids, received_at=k * dt)
        online.estimate(k * dt, ids)
        out.append(time.perf_counter() - start)
    return out


def time_single(online: OnlineEstimator, calls: int, first: int = 0) -> list[float]:
    """The single-stream pair with the plain-int stream (the one-stream call form), slots
    ``first + 1 ..`` (a first call starts the stream at slot 0)."""
    dt = online.dt
    payload = torch.randn(online.measurement_dim)
    if first == 0:
        online.receive(payload, 0.0, received_at=0.0)
    out = []
    for k in range(first + 1, first + calls + 1):
        start = time.perf_counter()
        online.receive(payload, (k - 3) * dt, received_at=k * dt)
        online.estimate(k * dt)
        out.append(time.perf_counter() - start)
    return out


def time_filterpy(calls: int) -> list[float]:
    """Seconds of each filterpy ``predict() + update()`` of the vehicle's KF."""
    f, b = transition_matrices(0.1, dtype=torch.float64)
    kf = KalmanFilter(dim_x=4, dim_z=4)
    kf.F, kf.H = f.numpy(), np.eye(4)
    kf.Q, kf.R = process_noise_cov(0.2, dtype=torch.float64).numpy(), 1e-9 * np.eye(4)
    z = np.zeros(4)
    out = []
    for _ in range(calls):
        start = time.perf_counter()
        kf.predict()
        kf.update(z)
        out.append(time.perf_counter() - start)
    return out


def time_laa_step(online: OnlineEstimator, calls: int, streams: int) -> list[float]:
    """Seconds of the LAA's own step (``LAA.step``, no wrapper) on ``streams`` rows: the
    floor under a receive + estimate pair."""
    laa = online.estimator
    prev, y = torch.zeros(streams, laa.target_dim), torch.randn(streams, laa.measurement_dim)
    age, h, c = torch.ones(streams, 2), torch.zeros(streams, 64), torch.zeros(streams, 64)
    out = []
    with torch.no_grad():
        for _ in range(calls):
            start = time.perf_counter()
            prev, h, c = laa.step(prev, y, age, h, c)
            out.append(time.perf_counter() - start)
    return out


def memory(calls: int) -> dict:
    """State bytes per stream after 10 and ``5 calls`` slots; the Python allocations'
    growth over the first ``calls`` slots and over the ``4 calls`` after them (a history
    kept per slot would grow four times as much in the second)."""
    online = OnlineEstimator.from_name(MODEL)
    time_single(online, 10)
    early = sum(v.numel() * v.element_size() for v in online.state_dict().values())
    tracemalloc.start()
    start = tracemalloc.get_traced_memory()[0]
    time_single(online, calls, first=10)
    middle = tracemalloc.get_traced_memory()[0]
    time_single(online, 4 * calls, first=10 + calls)
    end = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    late = sum(v.numel() * v.element_size() for v in online.state_dict().values())
    return {
        "state_bytes_after_10": early,
        f"state_bytes_after_{5 * calls + 10}": late,
        f"python_alloc_growth_first_{calls}_bytes": middle - start,
        f"python_alloc_growth_next_{4 * calls}_bytes": end - middle,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--streams", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    single = time_single(OnlineEstimator.from_name(MODEL), args.calls)
    reference = time_filterpy(args.calls)
    batch_calls = max(args.calls // 10, 20)
    batched = time_pairs(
        OnlineEstimator.from_name(MODEL, num_streams=args.streams), batch_calls, args.streams
    )
    med = {
        "single_ms": 1e3 * statistics.median(single),
        "filterpy_kf_step_ms": 1e3 * statistics.median(reference),
        f"batch_{args.streams}_ms": 1e3 * statistics.median(batched),
    }
    model = OnlineEstimator.from_name(MODEL)
    med["laa_step_alone_ms"] = 1e3 * statistics.median(time_laa_step(model, args.calls, 1))
    med[f"laa_step_alone_{args.streams}_ms"] = 1e3 * statistics.median(
        time_laa_step(model, batch_calls, args.streams)
    )
    med["single_over_filterpy"] = med["single_ms"] / med["filterpy_kf_step_ms"]
    med["single_over_laa_step"] = med["single_ms"] / med["laa_step_alone_ms"]
    med[f"batch_{args.streams}_per_stream_us"] = (
        1e3 * med[f"batch_{args.streams}_ms"] / args.streams
    )
    result = {
        "machine": platform.processor() or platform.machine(),
        "threads": args.threads,
        "torch": torch.__version__,
        "calls": args.calls,
        **med,
        **memory(args.calls),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
