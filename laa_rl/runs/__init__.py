"""The run machinery above Algorithm 1: one job of ``scripts/run.py`` and a sweep of them.

* :mod:`laa_rl.runs.validate`: the whole config checked before any work;
* :mod:`laa_rl.runs.jobs`: one job (train and/or evaluate into its run directory);
* :mod:`laa_rl.runs.sweep`: a multirun's outcomes and the ``hydra/launcher=local`` launcher.

They use :mod:`laa_rl.train` and :mod:`laa_rl.evaluate`; nothing below imports them.
"""
