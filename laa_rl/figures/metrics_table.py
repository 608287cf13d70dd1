"""A ``metrics.json`` dict as a plain-text table (what ``scripts/run.py`` prints).

One row per (setting, estimator): the total RMSE, its 95% interval and the RMSE of each
component, in the units of the components (:mod:`laa_rl.scoring` defines them).
"""

from __future__ import annotations

from collections.abc import Mapping


def table_from_metrics(metrics: Mapping) -> str:
    """A plain-text table of a ``metrics.json`` dict: RMSE total, its 95% CI, components."""
    lines = []
    for setting in metrics["settings"]:
        estimators = setting["estimators"]
        components = list(next(iter(estimators.values()))["rmse_components"])
        if not lines:
            header = f"{'setting':<26} {'estimator':<14} {'RMSE':>9} {'95% CI':>20}"
            header += "".join(f" {name:>9}" for name in components)
            lines += [header, "-" * len(header)]
        for name, scores in estimators.items():
            low, high = scores["rmse_total_ci95"]
            row = f"{setting['label']:<26} {name:<14} {scores['rmse_total']:>9.4g}"
            row += f" {f'[{low:.4g}, {high:.4g}]':>20}"
            row += "".join(f" {rmse:>9.4g}" for rmse in scores["rmse_components"].values())
            lines.append(row)
    return "\n".join(lines)
