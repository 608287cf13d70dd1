"""K LAA runs trained as one batched run (the engine of ``hydra/launcher=ensemble``).

* :mod:`laa_rl.ensemble.stacked`: K LAAs' parameters stacked, one batched step;
* :mod:`laa_rl.ensemble.stacked_loss`: the K models' transition losses in one call;
* :mod:`laa_rl.ensemble.replay`: one replay memory with a row per model;
* :mod:`laa_rl.ensemble.grouping`: which jobs batch, on which clock (:class:`Plan`);
* :mod:`laa_rl.ensemble.trainer`: Algorithm 1 for the K models in lockstep
  (:func:`train_ensemble`), each model's run directory as its lone run writes it;
* :mod:`laa_rl.ensemble.steps`: one chunk's collection and one batched update;
* :mod:`laa_rl.ensemble.checkpoints`: each model's checkpoint in the lone format, and back;
* :mod:`laa_rl.ensemble.workers`: the jobs' evaluations in forked processes side by side;
* :mod:`laa_rl.ensemble.launching`: what the Hydra launcher
  (``hydra_plugins/laa_rl_ensemble_launcher``) groups, refuses and runs.

See ``docs/ensemble.md``.
"""

from laa_rl.ensemble.grouping import (
    COLLECT_MODES,
    MEMBER_SETTINGS,
    batch_key,
    check_batchable,
    unbatchable_reason,
)
from laa_rl.ensemble.stacked import PythonCellLAA, StackedLAA, StackedOnlineLAA
from laa_rl.ensemble.trainer import train_ensemble

__all__ = [
    "COLLECT_MODES",
    "MEMBER_SETTINGS",
    "PythonCellLAA",
    "StackedLAA",
    "StackedOnlineLAA",
    "batch_key",
    "check_batchable",
    "train_ensemble",
    "unbatchable_reason",
]
