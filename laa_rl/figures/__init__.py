"""The paper's tables and figures, drawn from run directories (Fig. 2 from the network).

* :mod:`laa_rl.figures.report`: run directories -> tables (means over episodes and seeds);
* :mod:`laa_rl.figures.plots`: the matplotlib figures;
* :mod:`laa_rl.figures.age_vs_rate`: Fig. 2, the simulated mean age against the closed form;
* :mod:`laa_rl.figures.metrics_table`: the printed table of a ``metrics.json``.

They read what runs wrote and never train, so the evaluation may print with them.
"""
