"""laa-rl's Hydra launcher, where Hydra looks for plugins (``hydra_plugins``).

``hydra/launcher=local`` (conf/hydra/launcher/local.yaml) names :class:`ProcessJoblibLauncher`;
the implementation is :class:`laa_rl.runs.sweep.ProcessPerJobLauncher`.
"""

from laa_rl.runs import sweep


class ProcessJoblibLauncher(sweep.ProcessPerJobLauncher):
    """hydra-joblib-launcher's settings, each job in a process of its own: a killed job
    fails alone (see :mod:`laa_rl.runs.sweep`)."""
