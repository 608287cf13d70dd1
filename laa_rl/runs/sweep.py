"""Hydra callback for multiruns: every job's outcome, and a summary of the failures at the end.

A failing job fails alone: ``scripts/run.py`` raises (it never calls ``sys.exit``), Hydra
records the job as failed and the launcher goes on with the other jobs (the basic launcher in
turn, joblib's workers side by side); once all have ended Hydra exits non-zero with the
first failure. :class:`SweepReport` (configured in ``conf/config.yaml`` under
``hydra.callbacks``) adds what Hydra leaves out:

* each job, where it runs (a joblib or Slurm worker too), writes its outcome to
  ``<sweep dir>/.jobs/<sweep id>.<job number>.json`` (``running``, then ``completed`` or
  ``failed`` with the error), and a failure is logged at once, to the console and the job's
  log;
* at the end of the multirun, failed or not, the launching process prints a summary: how
  many jobs completed, and which failed (or never finished: a worker killed) and why.

A job whose process is killed (``kill -9``, the kernel's out-of-memory killer) takes only
itself down under :class:`ProcessPerJobLauncher` (``hydra/launcher=local``): each job runs in a
process of its own, started afresh (``spawn``), and ``n_jobs`` threads of the launching
process only wait for them; a killed job is reported failed ("killed by signal 9") to the
callbacks, so the summary names it, and the others finish. The plugin's own launcher
(``hydra/launcher=joblib``) runs the jobs in loky workers, and one killed worker breaks the
whole pool: every unfinished job of the batch is lost with it.

Each job's directory is ``<sweep dir>/<job number>_<its overrides>``, flat: the resolver
``flat_dirname`` (:func:`flat_dirname`, registered when this module is imported, which
Hydra does when it loads the project's launcher plugin and the callback) turns every ``/``
of ``hydra.job.override_dirname`` (a config group, ``network/model=blocking``, or a path in
a value) into ``.``, so no job nests in a subdirectory.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import json
import logging
import multiprocessing
import os
import pickle
import signal
import socket
import sys
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    configure_log,
    filter_overrides,
    run_job,
    setup_globals,
)
from hydra.experimental.callback import Callback
from hydra.types import HydraContext, TaskFunction
from hydra_plugins.hydra_joblib_launcher.joblib_launcher import (
    JoblibLauncher as PluginJoblibLauncher,
)
from joblib import Parallel, delayed, wrap_non_picklable_objects
from omegaconf import DictConfig, OmegaConf, open_dict

STATUS_DIR = ".jobs"

log = logging.getLogger(__name__)


def flat_dirname(override_dirname: str) -> str:
    """``override_dirname`` with every ``/`` turned into ``.``: one directory name, so a sweep
    over a config group (``network/model=blocking``) or a path-valued setting gives each job
    a directory of its own directly under the sweep directory (``conf/config.yaml``,
    ``hydra.sweep.subdir``)."""
    return str(override_dirname).replace("/", ".")


OmegaConf.register_new_resolver("flat_dirname", flat_dirname, replace=True)


class SweepReport(Callback):
    """Record each multirun job's outcome; summarise the failures when the multirun ends."""

    def __init__(self) -> None:
        self.sweep_id: str | None = None
        self.sweep_dir: Path | None = None

    # ------------------------------------------------------------------ launching process
    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self.sweep_id = uuid.uuid4().hex[:12]
        self.sweep_dir = Path(str(config.hydra.sweep.dir))
        # Hydra skips on_multirun_end when a job failed: the summary then runs at exit
        atexit.register(self.report)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        atexit.unregister(self.report)
        self.report()

    def report(self) -> None:
        """Print the summary of this multirun's jobs (to stderr)."""
        if self.sweep_dir is None:
            return
        print(summarise(self.statuses()), file=sys.stderr, flush=True)

    def statuses(self) -> list[dict]:
        """The recorded outcomes of this multirun's jobs, by job number."""
        folder = self.sweep_dir / STATUS_DIR if self.sweep_dir is not None else None
        if folder is None or not folder.is_dir():
            return []
        records = [json.loads(p.read_text()) for p in folder.glob(f"{self.sweep_id}.*.json")]
        return sorted(records, key=lambda r: r["num"])

    # ------------------------------------------------------------------ each job
    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        self._write(config, {"status": "running", "pid": os.getpid(), "host": socket.gethostname()})

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if job_return.status == JobStatus.COMPLETED:
            self._write(config, {"status": "completed"})
            return
        error = job_error(job_return)
        message = f"{type(error).__name__}: {error}"
        self._write(config, {"status": "failed", "error": message})
        if self.sweep_id is not None:
            log.error("job #%s failed: %s", config.hydra.job.num, message)

    def _write(self, config: DictConfig, outcome: dict) -> None:
        if self.sweep_id is None:  # not a multirun
            return
        job = config.hydra.job
        record = {
            "num": int(job.num),
            "overrides": list(config.hydra.overrides.task),
            "dir": str(config.hydra.runtime.output_dir),
            "time": time.time(),
            **outcome,
        }
        folder = Path(str(config.hydra.sweep.dir)) / STATUS_DIR
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.sweep_id}.{int(job.num)}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record) + "\n")
        tmp.replace(path)


def job_error(job_return: JobReturn) -> BaseException:
    """The exception of a failed job (``return_value`` re-raises it, and says so on stderr:
    that line is dropped)."""
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            job_return.return_value  # noqa: B018 (read for the exception it raises)
    except Exception as err:  # the job's own error, of any type
        return err
    return RuntimeError(f"job ended with status {job_return.status.name}")


def summarise(records: list[dict]) -> str:
    """The summary of a multirun: a count line, then one line per job that did not complete
    (with the overrides that tell the jobs apart) and its directory."""
    failed = [r for r in records if r["status"] != "completed"]
    head = f"[sweep] {len(records)} job(s): {len(records) - len(failed)} completed"
    if not failed:
        return head
    common = set.intersection(*(set(r["overrides"]) for r in records))
    lines = [f"{head}, {len(failed)} failed or unfinished:"]
    for r in failed:
        own = " ".join(o for o in r["overrides"] if o not in common) or "(no overrides)"
        why = r.get("error", "did not finish (its process was killed?)")
        lines += [f"  #{r['num']} {own}: {why}", f"      in {r['dir']}"]
    return "\n".join(lines)


# --------------------------------------------------------------------------- the launcher
class JobKilledError(RuntimeError):
    """A job whose process ended without reporting (killed by a signal, or crashed)."""


class ProcessPerJobLauncher(PluginJoblibLauncher):
    """hydra-joblib-launcher's launcher (same settings), each job in a process of its own.

    ``n_jobs`` jobs run at a time; each is a fresh ``spawn`` process that runs the Hydra
    job (callbacks included) and sends its result back. A job whose process dies without
    a result (``kill -9``, the out-of-memory killer, a crash) fails alone, as a
    :class:`JobKilledError` naming the signal, and the other jobs go on. The joblib
    threads that wait for the processes run nothing of Hydra's, so ``backend``, ``prefer``
    and ``require`` do not apply; ``n_jobs``, ``verbose`` and ``pre_dispatch`` do.
    """

    def launch(
        self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
    ) -> Sequence[JobReturn]:
        """Run every job (list of overrides) and return their ``JobReturn``, in order."""
        setup_globals()
        assert self.config is not None and self.hydra_context is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        n_jobs = int(self.joblib.get("n_jobs") or 1)
        if n_jobs < 0:  # joblib's meaning: -1 all CPUs, -2 all but one, ...
            n_jobs = max((os.cpu_count() or 1) + 1 + n_jobs, 1)
        log.info(
            "Launching %d jobs, %d at a time, each in its own process", len(job_overrides), n_jobs
        )
        log.info("Launching jobs, sweep output dir : %s", sweep_dir)
        for idx, overrides in enumerate(job_overrides):
            log.info("\t#%d : %s", initial_job_idx + idx, " ".join(filter_overrides(overrides)))
        shared = by_value(
            (self.hydra_context, self.config, self.task_function, Singleton.get_state())
        )
        parallel = Parallel(
            n_jobs=n_jobs,
            backend="threading",
            verbose=int(self.joblib.get("verbose") or 0),
            pre_dispatch=str(self.joblib.get("pre_dispatch") or "2*n_jobs"),
        )
        return parallel(
            delayed(self._run_in_process)(shared, initial_job_idx + idx, list(overrides))
            for idx, overrides in enumerate(job_overrides)
        )

    def _run_in_process(self, shared: bytes, idx: int, overrides: list[str]) -> JobReturn:
        """One job in a fresh process; a :class:`JobKilledError` return when it dies."""
        context = multiprocessing.get_context("spawn")
        receiver, sender = context.Pipe(duplex=False)
        process = context.Process(
            target=job_process, args=(shared, idx, overrides, sender), name=f"hydra job #{idx}"
        )
        process.start()
        sender.close()  # the child holds the only writer: its death ends recv()
        try:
            result = receiver.recv_bytes()
        except EOFError:
            result = None
        finally:
            receiver.close()
        process.join()
        if result is not None:
            return pickle.loads(result)
        return self._killed(idx, overrides, process.exitcode)

    def _killed(self, idx: int, overrides: list[str], exitcode: int | None) -> JobReturn:
        """The ``JobReturn`` of a job whose process died; the callbacks hear of its end."""
        config = job_config(self.hydra_context, self.config, idx, overrides)
        error = JobKilledError(describe_exit(exitcode))
        ret = JobReturn(overrides=overrides, cfg=config, hydra_cfg=config, status=JobStatus.FAILED)
        ret.return_value = error
        ret.working_dir = str(config.hydra.runtime.output_dir)
        self.hydra_context.callbacks.on_job_end(config=config, job_return=ret)
        log.error("job #%d: %s", idx, error)
        return ret


def by_value(obj: Any) -> bytes:
    """``obj`` pickled for a ``spawn`` process, with cloudpickle through joblib's wrapper:
    the task function of a ``__main__`` script and Hydra's resolvers go by value. Read it
    back with ``pickle.loads``."""
    return pickle.dumps(wrap_non_picklable_objects(obj, keep_wrapper=False))


def describe_exit(exitcode: int | None) -> str:
    """Why a job process ended without a result, in words."""
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name if -exitcode in signal.valid_signals() else "?"
        why = " (kill -9, or the kernel's out-of-memory killer)" if -exitcode == 9 else ""
        return f"its process was killed by signal {-exitcode} ({name}){why}"
    return f"its process exited with code {exitcode} before reporting a result"


def job_config(
    hydra_context: HydraContext, config: DictConfig, idx: int, overrides: list[str]
) -> DictConfig:
    """A sweep job's config, as the job itself composes it (``hydra.job.num``, ``id`` and
    ``runtime.output_dir`` set)."""
    sweep_config = hydra_context.config_loader.load_sweep_config(config, list(overrides))
    with open_dict(sweep_config):
        sweep_config.hydra.job.id = f"{sweep_config.hydra.job.name}_{idx}"
        sweep_config.hydra.job.num = idx
    output = Path(str(sweep_config.hydra.sweep.dir)) / str(sweep_config.hydra.sweep.subdir)
    with open_dict(sweep_config):  # what run_job sets (a killed job never got there)
        sweep_config.hydra.runtime.output_dir = str(output.absolute())
    return sweep_config


def job_process(shared: bytes, idx: int, overrides: list[str], sender: Any) -> None:
    """The body of a job's process: run the Hydra job and send back its ``JobReturn``."""
    hydra_context, config, task_function, singleton_state = pickle.loads(shared)
    ret = execute_job(idx, overrides, hydra_context, config, task_function, singleton_state)
    try:
        data = by_value(ret)
    except Exception:  # an error or result that does not pickle: send it as words
        if ret.status == JobStatus.FAILED:
            error = job_error(ret)
            ret.return_value = RuntimeError(f"{type(error).__name__}: {error}")
        else:
            ret.return_value = repr(ret.return_value)
        data = by_value(ret)
    sender.send_bytes(data)
    sender.close()


def execute_job(
    idx: int,
    overrides: Sequence[str],
    hydra_context: HydraContext,
    config: DictConfig,
    task_function: TaskFunction,
    singleton_state: dict,
) -> JobReturn:
    """Run one sweep job in this process, as hydra-joblib-launcher's workers do."""
    setup_globals()
    Singleton.set_state(singleton_state)
    sweep_config = job_config(hydra_context, config, idx, list(overrides))
    HydraConfig.instance().set_config(sweep_config)
    return run_job(
        hydra_context=hydra_context,
        config=sweep_config,
        task_function=task_function,
        job_dir_key="hydra.sweep.dir",
        job_subdir_key="hydra.sweep.subdir",
    )
