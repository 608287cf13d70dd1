"""The online estimator's cost per call, against filterpy's KF step timed in the same run.

``python benchmarks/online.py [--calls 2000] [--streams 1024] [--threads 1]``

* ``single``: one ``receive`` (a packet every slot) + one ``estimate`` (one slot later) of
  one stream, the LAA of a reference checkpoint: the median of ``--calls`` pairs, and its
  ratio to filterpy's ``KalmanFilter.predict() + update()`` on the vehicle's 4-state model
  (median per step), the cost of the lightest model-based step in Python;
* ``batch``: the same pair for ``--streams`` streams at once (one batched call each);
* ``eager``: the same pairs with the LAA's eager step (``LAA.step`` through
  :class:`~laa_rl.online.cores.CellCore`) in place of the fused cell, in the same wrapper;
* ``laa_step_alone``: the LAA's own step (``LAA.step``, no wrapper) on 1 and ``--streams``
  rows; ``fused_cell_alone``: the fused cell (:mod:`laa_rl.online.fused`) alone; and the
  floor under it at ``--streams``: its gate product (one ``addmm``) and one ``sigmoid`` over
  the gates, the two largest ops of any LSTM step at that size;
* ``memory``: the bytes of the online state (``state_dict``) per stream after 10 and after
  ``5 --calls`` slots, and the growth of the process's allocated Python memory
  (``tracemalloc``) over ``--calls`` slots and over the ``4 --calls`` after them, which a
  history growing with the stream would show.

Every figure is a median per call, in wall time (``time.perf_counter``) and in the
process's CPU time (``time.thread_time``): on a shared machine a call of a few ms is often
preempted, which inflates its wall time but not its CPU time. The figures go to
``benchmarks/README.md`` (the machine, threads and load average printed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
import torch
from filterpy.kalman import KalmanFilter

from laa_rl.online import OnlineEstimator
from laa_rl.online.cores import CellCore, laa_cell
from laa_rl.online.fused import FusedLAACell
from laa_rl.systems.linear_vehicle import process_noise_cov, transition_matrices

#: a timer's reading per call: (wall seconds, CPU seconds)
Times = list[tuple[float, float]]

MODEL = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"


def timed(run: Callable[[], object]) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of one call of ``run``."""
    wall, cpu = time.perf_counter(), time.thread_time()
    run()
    return time.perf_counter() - wall, time.thread_time() - cpu


def time_pairs(online: OnlineEstimator, calls: int, streams: int) -> Times:
    """Seconds of each ``receive`` + ``estimate`` pair (a packet a slot, ``streams``)."""
    dt = online.dt
    ids = torch.arange(streams)
    payload = torch.randn(streams, online.measurement_dim)
    online.receive(payload, torch.zeros(streams), ids, received_at=0.0)
    online.estimate(0.0, ids)
    out = []
    for k in range(1, calls + 1):
        sent = torch.full((streams,), (k - 3) * dt, dtype=torch.float64)  # age 3 on arrival

        def pair(k=k, sent=sent):
            online.receive(payload, sent, ids, received_at=k * dt)
            online.estimate(k * dt, ids)

        out.append(timed(pair))
    return out


def time_single(online: OnlineEstimator, calls: int, first: int = 0) -> Times:
    """The single-stream pair with the plain-int stream (the one-stream call form), slots
    ``first + 1 ..`` (a first call starts the stream at slot 0)."""
    dt = online.dt
    payload = torch.randn(online.measurement_dim)
    if first == 0:
        online.receive(payload, 0.0, received_at=0.0)
    out = []
    for k in range(first + 1, first + calls + 1):

        def pair(k=k):
            online.receive(payload, (k - 3) * dt, received_at=k * dt)
            online.estimate(k * dt)

        out.append(timed(pair))
    return out


def time_filterpy(calls: int) -> Times:
    """Seconds of each filterpy ``predict() + update()`` of the vehicle's KF."""
    f, b = transition_matrices(0.1, dtype=torch.float64)
    kf = KalmanFilter(dim_x=4, dim_z=4)
    kf.F, kf.H = f.numpy(), np.eye(4)
    kf.Q, kf.R = process_noise_cov(0.2, dtype=torch.float64).numpy(), 1e-9 * np.eye(4)
    z = np.zeros(4)

    def step():
        kf.predict()
        kf.update(z)

    return [timed(step) for _ in range(calls)]


def time_laa_step(online: OnlineEstimator, calls: int, streams: int) -> Times:
    """The LAA's own eager step (``LAA.step``, no wrapper) on ``streams`` rows."""
    laa = online.estimator
    prev, y = torch.zeros(streams, laa.target_dim), torch.randn(streams, laa.measurement_dim)
    age, h, c = torch.ones(streams, 2), torch.zeros(streams, 64), torch.zeros(streams, 64)
    with torch.no_grad():
        return [timed(lambda: laa.step(prev, y, age, h, c)) for _ in range(calls)]


def time_fused_cell(online: OnlineEstimator, calls: int, streams: int) -> Times:
    """The fused cell alone (:class:`~laa_rl.online.fused.FusedLAACell`) on ``streams``."""
    cell = FusedLAACell(online.estimator, num_streams=streams)
    y = np.random.default_rng(0).normal(size=(streams, online.measurement_dim))
    age, no = np.full((streams, 2), 3.0), np.zeros(streams, dtype=bool)
    return [timed(lambda: cell.step(None, y, age, no, no, False)) for _ in range(calls)]


def time_floor(online: OnlineEstimator, calls: int, streams: int) -> dict[str, Times]:
    """The two largest ops of the fused cell at ``streams`` rows, alone: the gate product
    (one ``addmm`` of its sizes) and one ``sigmoid`` over the gates."""
    cell = FusedLAACell(online.estimator, num_streams=streams)
    w, bias = torch.from_numpy(cell.w_t), torch.from_numpy(cell.bias_t)
    u = torch.randn(streams, w.shape[0])
    gates = torch.empty(streams, w.shape[1])
    pre = torch.addmm(bias, u, w)
    return {
        "gates_addmm": [timed(lambda: torch.addmm(bias, u, w, out=gates)) for _ in range(calls)],
        "gates_sigmoid": [timed(lambda: torch.sigmoid(pre, out=gates)) for _ in range(calls)],
    }


def eager(online: OnlineEstimator) -> OnlineEstimator:
    """``online`` running the LAA's eager step (``LAA.step``) instead of the fused cell."""
    laa = online.estimator
    online.core = CellCore(
        laa_cell(laa),
        num_streams=online.num_streams,
        target_dim=online.target_dim,
        hidden_size=int(laa.hidden_size),
        carry_lstm_state=bool(laa.carry_lstm_state),
        dtype=laa.fc1.weight.dtype,
    )
    return online


def medians(name: str, times: Times) -> dict[str, float]:
    """``{name}_ms`` (wall) and ``{name}_cpu_ms``: the medians of ``times``."""
    return {
        f"{name}_ms": 1e3 * statistics.median(t[0] for t in times),
        f"{name}_cpu_ms": 1e3 * statistics.median(t[1] for t in times),
    }


def feed(online: OnlineEstimator, slots: int, first: int) -> None:
    """The single-stream pairs of :func:`time_single` for slots ``first + 1 ..``, nothing
    recorded (what :func:`memory` watches)."""
    dt = online.dt
    payload = torch.randn(online.measurement_dim)
    for k in range(first + 1, first + slots + 1):
        online.receive(payload, (k - 3) * dt, received_at=k * dt)
        online.estimate(k * dt)


def memory(calls: int) -> dict:
    """State bytes per stream after 10 and ``6 calls`` slots; the Python allocations'
    growth over ``calls`` slots and over the ``4 calls`` after them (after ``calls`` slots
    that fill the caches; a history kept per slot would grow four times as much in the
    second)."""
    online = OnlineEstimator.from_name(MODEL)
    online.receive(torch.zeros(online.measurement_dim), 0.0, received_at=0.0)
    feed(online, 10, 0)
    early = sum(v.numel() * v.element_size() for v in online.state_dict().values())
    feed(online, calls, 10)  # caches filled before the first reading
    tracemalloc.start()
    start = tracemalloc.get_traced_memory()[0]
    feed(online, calls, 10 + calls)
    middle = tracemalloc.get_traced_memory()[0]
    feed(online, 4 * calls, 10 + 2 * calls)
    end = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    late = sum(v.numel() * v.element_size() for v in online.state_dict().values())
    return {
        "state_bytes_after_10": early,
        f"state_bytes_after_{6 * calls + 10}": late,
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
    n, calls, batch_calls = args.streams, args.calls, max(args.calls // 10, 20)
    single = OnlineEstimator.from_name(MODEL)
    med = {}
    med.update(medians("single", time_single(single, calls)))
    med.update(medians("filterpy_kf_step", time_filterpy(calls)))
    med.update(medians("single_eager", time_single(eager(OnlineEstimator.from_name(MODEL)), calls)))
    batched = OnlineEstimator.from_name(MODEL, num_streams=n)
    med.update(medians(f"batch_{n}", time_pairs(batched, batch_calls, n)))
    eager_batch = eager(OnlineEstimator.from_name(MODEL, num_streams=n))
    med.update(medians(f"batch_{n}_eager", time_pairs(eager_batch, batch_calls, n)))
    med.update(medians("laa_step_alone", time_laa_step(single, calls, 1)))
    med.update(medians(f"laa_step_alone_{n}", time_laa_step(single, batch_calls, n)))
    med.update(medians("fused_cell_alone", time_fused_cell(single, calls, 1)))
    med.update(medians(f"fused_cell_alone_{n}", time_fused_cell(single, batch_calls, n)))
    for name, times in time_floor(single, batch_calls, n).items():
        med.update(medians(f"{name}_{n}", times))
    for clock in ("", "_cpu"):
        kf = med[f"filterpy_kf_step{clock}_ms"]
        med[f"single{clock}_over_filterpy"] = med[f"single{clock}_ms"] / kf
        med[f"single_eager{clock}_over_filterpy"] = med[f"single_eager{clock}_ms"] / kf
        med[f"batch_{n}{clock}_over_filterpy"] = med[f"batch_{n}{clock}_ms"] / kf
        med[f"batch_{n}{clock}_per_stream_us"] = 1e3 * med[f"batch_{n}{clock}_ms"] / n
    result = {
        "machine": platform.processor() or platform.machine(),
        "threads": args.threads,
        "load_average": os.getloadavg(),
        "torch": torch.__version__,
        "calls": args.calls,
        **med,
        **memory(args.calls),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
