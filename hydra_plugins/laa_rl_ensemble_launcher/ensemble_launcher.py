"""The ensemble launcher: groups a sweep's jobs that one batched training can hold, trains
each group as one run (:func:`laa_rl.ensemble.train_ensemble`), then finishes every job as
a lone run of it would (evaluation, ``metrics.json``), through Hydra's ``run_job``.

    python scripts/run.py -m +pq='glob(*)' seed=0,1,2 hydra/launcher=ensemble

Jobs join a group when their configs differ only in ``network.p``, ``network.q`` and
``seed`` (the ``eval`` section may differ too: each job is evaluated alone) and their
episode plans fit one clock (:func:`laa_rl.ensemble.batch_key`); see ``docs/ensemble.md``.
Every other job runs as the basic launcher runs it, after a line saying why. A grouped job
runs ``laa_rl.runs.jobs.run`` (the job of ``scripts/run.py``) with its model's ensemble result in
place of its training; those evaluations run in ``eval_workers`` forked processes side by
side (:mod:`laa_rl.ensemble.workers`), the jobs that run alone after them, one by one.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, configure_log, filter_overrides, run_job, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from laa_rl.ensemble.launching import (
    check_devices,
    check_launcher_options,
    ensemble_task,
    plan_groups,
    prepare_group,
)
from laa_rl.ensemble.workers import check_eval_workers, run_calls, worker_count

log = logging.getLogger(__name__)


class EnsembleLauncher(Launcher):
    """Hydra launcher that trains a sweep's compatible jobs together (module docstring).

    Args:
        collect: ``"shared"`` or ``"separate"`` (:func:`laa_rl.ensemble.train_ensemble`).
        max_models: the most models in one ensemble (>= 1; 1 runs every job alone).
        eval_workers: processes that evaluate the ensembles' jobs side by side (>= 1;
            ``None``: one per CPU core).
    """

    def __init__(
        self, collect: str = "shared", max_models: int = 32, eval_workers: int | None = None
    ) -> None:
        super().__init__()
        self.collect, self.max_models = check_launcher_options(collect, max_models)
        self.eval_workers = check_eval_workers(eval_workers)
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        self.config = config
        self.hydra_context = hydra_context
        self.task_function = task_function

    def launch(
        self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
    ) -> Sequence[JobReturn]:
        setup_globals()
        assert self.config is not None and self.hydra_context is not None
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        Path(str(self.config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
        jobs = [self._sweep_config(initial_job_idx + i, o) for i, o in enumerate(job_overrides)]
        task_cfgs = [_task_config(c) for c in jobs]
        check_devices(task_cfgs)  # an unavailable device: refused before any work
        log.info(f"Launching {len(jobs)} jobs locally (ensemble launcher)")
        groups, alone = plan_groups(task_cfgs, self.max_models)
        results: dict[int, object] = {}
        for members in groups:
            nums = [int(jobs[i].hydra.job.num) for i in members]
            trained = self._train_group([jobs[i] for i in members], [task_cfgs[i] for i in members])
            if isinstance(trained, str):  # the group could not start: its jobs run alone
                for i in members:
                    alone[i] = trained
                continue
            log.info("[ensemble] jobs %s trained as one ensemble", ", ".join(f"#{n}" for n in nums))
            results.update(zip(members, trained, strict=True))
        finished = self._finish_trained(jobs, job_overrides, results)
        runs = []
        for i, config in enumerate(jobs):
            if i in finished:
                runs.append(finished[i])
                continue
            num, lst = int(config.hydra.job.num), " ".join(filter_overrides(job_overrides[i]))
            log.info(f"\t#{num} : {lst}")
            log.info("[ensemble] job #%s runs alone: %s", num, alone[i])
            runs.append(self._run_job(config, self.task_function))
        return runs

    def _finish_trained(self, jobs, job_overrides, results: dict) -> dict[int, JobReturn]:
        """Each job trained in an ensemble finished as its lone run (evaluation, files),
        in ``eval_workers`` processes side by side."""
        positions = sorted(results)
        for i in positions:
            num, lst = int(jobs[i].hydra.job.num), " ".join(filter_overrides(job_overrides[i]))
            log.info(f"\t#{num} : {lst} (trained in an ensemble)")
        calls = [lambda i=i: self._run_job(jobs[i], ensemble_task(results[i])) for i in positions]
        threads = [jobs[i].get("num_threads") for i in positions]
        workers = worker_count(self.eval_workers, len(calls), threads)
        if workers > 1:
            log.info("[ensemble] %d jobs evaluated in %d processes", len(calls), workers)
        return dict(zip(positions, run_calls(calls, workers), strict=True))

    def _run_job(self, config: DictConfig, task: TaskFunction) -> JobReturn:
        out = run_job(
            hydra_context=self.hydra_context,
            task_function=task,
            config=config,
            job_dir_key="hydra.sweep.dir",
            job_subdir_key="hydra.sweep.subdir",
        )
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        return out

    def _sweep_config(self, idx: int, overrides: Sequence[str]) -> DictConfig:
        config = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
        with open_dict(config):
            config.hydra.job.id = idx
            config.hydra.job.num = idx
        return config

    def _train_group(self, configs: list[DictConfig], task_cfgs: list[DictConfig]):
        """Own, record and train a group; the per-job results, or why it could not start."""
        run_dirs = [_output_dir(c) for c in configs]
        original = HydraConfig.instance().cfg
        with ExitStack() as locks:
            try:
                for config, cfg, run_dir in zip(configs, task_cfgs, run_dirs, strict=True):
                    HydraConfig.instance().set_config(config)
                    prepare_group(cfg, run_dir, locks)
            except Exception as err:  # a busy directory, a changed config: each job says it
                return f"{type(err).__name__}: {err}"
            finally:
                if original is not None:
                    HydraConfig.instance().set_config(original)
            try:
                return train_group(task_cfgs, run_dirs, self.collect)
            except Exception as err:
                log.warning("[ensemble] the ensemble of %s could not train: %s", run_dirs, err)
                return f"its ensemble could not train ({type(err).__name__}: {err})"


def train_group(task_cfgs, run_dirs, collect):
    from laa_rl.ensemble import train_ensemble

    return train_ensemble(task_cfgs, run_dirs, collect=collect)


def _task_config(config: DictConfig) -> DictConfig:
    """The job's config as its task function receives it (without ``hydra``)."""
    HydraConfig.instance().set_config(config)
    task_cfg = copy.deepcopy(config)
    with read_write(task_cfg), open_dict(task_cfg):
        del task_cfg["hydra"]
    return task_cfg


def _output_dir(config: DictConfig) -> Path:
    """The job's run directory, as ``run_job`` computes it (and set in the config)."""
    HydraConfig.instance().set_config(config)
    out = Path(str(OmegaConf.select(config, "hydra.sweep.dir")))
    out = out / str(OmegaConf.select(config, "hydra.sweep.subdir"))
    with read_write(config.hydra.runtime), open_dict(config.hydra.runtime):
        config.hydra.runtime.output_dir = str(out.absolute())
    return out.absolute()
