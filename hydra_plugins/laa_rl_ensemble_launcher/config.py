"""The ensemble launcher's config (``hydra/launcher=ensemble``), in Hydra's ConfigStore."""

# no `from __future__ import annotations`: Hydra execs plugin modules outside sys.modules,
# where dataclasses cannot resolve string annotations
from dataclasses import dataclass
from typing import Optional

from hydra.core.config_store import ConfigStore


@dataclass
class EnsembleLauncherConf:
    """Options of ``hydra/launcher=ensemble`` (``hydra.launcher.<option>=...``)."""

    _target_: str = "hydra_plugins.laa_rl_ensemble_launcher.ensemble_launcher.EnsembleLauncher"
    #: shared: one env batch for the group (per-env p, q); separate: each model its own env
    #: stack, seeded as its lone run (same experiences as a lone run)
    collect: str = "shared"
    #: the most models one ensemble holds (a larger group is split), >= 1
    max_models: int = 32
    #: processes that evaluate the ensembles' jobs side by side, >= 1; null: one per core
    eval_workers: Optional[int] = None  # noqa: UP045 (OmegaConf reads Optional)


ConfigStore.instance().store(
    group="hydra/launcher", name="ensemble", node=EnsembleLauncherConf, provider="laa_rl"
)
