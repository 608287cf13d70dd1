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
"""

from __future__ import annotations

import atexit
import json
import logging
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from hydra.core.utils import JobReturn, JobStatus
from hydra.experimental.callback import Callback
from omegaconf import DictConfig

STATUS_DIR = ".jobs"

log = logging.getLogger(__name__)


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
        self._write(config, {"status": "running"})

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if job_return.status == JobStatus.COMPLETED:
            self._write(config, {"status": "completed"})
            return
        error = job_return._return_value  # the exception; .return_value would re-raise it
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
