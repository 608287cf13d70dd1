"""K LAA runs trained as one batched run (the engine of ``hydra/launcher=ensemble``).

* :mod:`laa_rl.ensemble.stacked`: K LAAs' parameters stacked, one ``vmap``-ed step and loss;
* :mod:`laa_rl.ensemble.replay`: one replay memory with a row per model;
* :mod:`laa_rl.ensemble.trainer`: Algorithm 1 for the K models in lockstep
  (:func:`train_ensemble`), each model's run directory as its lone run writes it;
* :mod:`laa_rl.ensemble.launching`: what the Hydra launcher
  (``hydra_plugins/laa_rl_ensemble_launcher``) groups, refuses and runs.

See ``docs/ensemble.md``.
"""

from laa_rl.ensemble.stacked import PythonCellLAA, StackedLAA, StackedOnlineLAA
from laa_rl.ensemble.trainer import (
    COLLECT_MODES,
    MEMBER_SETTINGS,
    batch_key,
    check_batchable,
    train_ensemble,
    unbatchable_reason,
)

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
