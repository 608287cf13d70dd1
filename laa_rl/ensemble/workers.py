"""The evaluations of an ensemble's jobs spread over worker processes.

Once an ensemble has trained, each of its K jobs is finished as its lone run would be
(:func:`laa_rl.runs.jobs.run`: evaluation, ``metrics.json``, ``error_by_age.json``). Those
evaluations are independent, each on its own held-out episodes (its seed and training
network: two jobs of a Fig. 4 sweep never share them), and one costs a few seconds of
per-slot Python work that one process cannot batch across jobs without changing the
episodes. So they run in ``workers`` processes side by side: forked from the launching
process, they inherit the trained models and Hydra's state without pickling them; each
returns its job's result (which must pickle: a ``JobReturn``, a metrics dict).

A forked child must not enter the OpenMP thread pool its parent started (GNU OpenMP then
hangs): each worker runs its calls with one torch thread (a job's ``num_threads`` set
anew by its run still applies; the evaluations are per-slot work, not wide kernels).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import torch

#: the calls the forked workers run (set before the pool forks: a closure is inherited,
#: never pickled)
_PENDING: list[Callable[[], Any]] = []


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def check_eval_workers(value: int | None) -> int | None:
    """``hydra.launcher.eval_workers`` checked: ``None`` (one per core) or an integer >= 1."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(
            f"hydra.launcher.eval_workers={value!r} must be an integer >= 1, or null "
            "(one worker per CPU core)"
        )
    return value


def worker_count(requested: int | None, jobs: int, threads: Sequence[int | None] = ()) -> int:
    """How many processes evaluate ``jobs`` jobs: ``requested`` (``None``: one per
    available core), at most one per job; 1 when a job asks for more than one torch thread
    (``threads``: the jobs' ``num_threads``), which a forked child cannot start safely."""
    if any(t is not None and int(t) > 1 for t in threads):
        return 1
    wanted = available_cores() if requested is None else requested
    return max(1, min(wanted, jobs))


def run_calls(calls: Sequence[Callable[[], Any]], workers: int) -> list[Any]:
    """``[call() for call in calls]``, in ``workers`` forked processes when ``workers > 1``
    and fork is available (else here, one after another), in order. A call that raises
    re-raises here; a worker that dies raises ``BrokenProcessPool``."""
    if workers <= 1 or len(calls) <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [call() for call in calls]
    _PENDING[:] = list(calls)
    try:
        context = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=torch.set_num_threads,
            initargs=(1,),
        )  # fmt: skip
        with pool:
            return list(pool.map(_run_pending, range(len(calls))))
    finally:
        _PENDING.clear()


def _run_pending(index: int) -> Any:
    return _PENDING[index]()
