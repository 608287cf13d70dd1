"""The paper's figures, drawn with matplotlib (Agg backend, PNG files).

Every function takes plain numbers (lists or dicts of floats, as written to
``metrics.json``), draws one figure and saves it; none runs a simulation, so figures can
be redrawn from stored runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from laa_rl.network import average_age  # noqa: E402


def plot_age_vs_rate(
    simulated: Mapping[float, Mapping[str, Sequence[float]]],
    path: str | Path,
    n_curve_points: int = 200,
) -> Path:
    """Figure 2: mean age of information vs arrival rate ``p``, one curve per ``q``.

    Args:
        simulated: ``{q: {"p": [...], "mean_age": [...], "ci95": [...]}}``, the simulated
            long-run mean true age (slots) at each ``p``; ``ci95`` (optional) is the
            half-width of a 95% confidence interval drawn as error bars.
        path: PNG file to write (parent folders are created).
        n_curve_points: resolution of the closed-form curves.

    Returns:
        The path written.
    """
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for i, (q, points) in enumerate(sorted(simulated.items())):
        color = f"C{i}"
        grid = [q * (k + 0.5) / n_curve_points for k in range(n_curve_points)]
        ax.plot(
            grid,
            [float(average_age(p, q)) for p in grid],
            color=color,
            label=f"closed form, q = {q:g}",
        )
        _simulated_points(ax, points, color, label=f"simulation, q = {q:g}")
    ax.set_xlabel("arrival probability p (packets / slot)")
    ax.set_ylabel("mean age (slots)")
    ax.set_yscale("log")
    ax.set_title("Average age of FCFS Geo/Geo/1 updates")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_age_by_discipline(
    simulated: Mapping[str, Mapping[str, Sequence[float]]],
    q: float,
    path: str | Path,
    n_curve_points: int = 200,
) -> Path:
    """Figure 2 per discipline: mean age vs ``p`` at one ``q``, closed form and simulation.

    Args:
        simulated: ``{discipline: {"p": [...], "mean_age": [...], "ci95": [...]}}`` for
            disciplines of :data:`laa_rl.network.DISCIPLINES` (``fcfs`` drawn for ``p < q``,
            the others up to ``p = 1``).
        q: the service probability of every curve.
        path: PNG file to write.
        n_curve_points: resolution of the closed-form curves.
    """
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for i, (discipline, points) in enumerate(simulated.items()):
        color = f"C{i}"
        top = q if discipline == "fcfs" else 1.0
        grid = [top * (k + 0.5) / n_curve_points for k in range(n_curve_points)]
        ages = [float(average_age(p, q, discipline)) for p in grid]
        ax.plot(grid, ages, color=color, label=f"{discipline} (closed form)")
        _simulated_points(ax, points, color)
    ax.set_xlabel("arrival probability p (packets / slot)")
    ax.set_ylabel("mean age (slots)")
    ax.set_yscale("log")
    ax.set_title(f"Average age by discipline, q = {q:g} (points: simulated)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_rmse_bars(
    groups: Mapping[str, Mapping[str, tuple[float, float, float]]],
    path: str | Path,
    *,
    title: str = "",
    xlabel: str = "arrival probability p",
    ylabel: str = "RMSE",
    series: Sequence[str] | None = None,
    log_y: bool = True,
) -> Path:
    """Figures 3-7: grouped bars of RMSE per estimator (series) at each network setting.

    Args:
        groups: ``{x label (e.g. "0.01"): {series: (rmse, ci_low, ci_high)}}``, in the units of
            the estimated components; the 95% interval is drawn as an error bar. A series
            missing at some x leaves a gap.
        path: PNG file to write (parent folders are created).
        title, xlabel, ylabel: axis texts.
        series: order of the bars in a group (default: order of first appearance).
        log_y: logarithmic RMSE axis (the estimators differ by orders of magnitude).

    Returns:
        The path written.
    """
    if not groups:
        raise ValueError("groups is empty: nothing to plot")
    if series is None:
        series = []
        for group in groups.values():
            series += [s for s in group if s not in series]
    n = max(len(series), 1)
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 + 0.45 * n * len(groups)), 3.8))
    for i, name in enumerate(series):
        xs, ys, lo, hi = [], [], [], []
        for j, group in enumerate(groups.values()):
            if name in group:
                value, low, high = group[name]
                xs.append(j - 0.4 + width * (i + 0.5))
                ys.append(value)
                lo.append(max(value - low, 0.0))
                hi.append(max(high - value, 0.0))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, color=f"C{i % 10}", label=name)
    ax.set_xticks(range(len(groups)), list(groups))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log_y:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    """Write ``fig`` as a 150-dpi PNG at ``path`` (parents created) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def _simulated_points(ax, points: dict, color, label: str | None = None) -> None:
    """The simulated mean ages of ``points`` (``p``, ``mean_age``, ``ci95``) as dots with
    their 95% intervals."""
    ax.errorbar(
        points["p"],
        points["mean_age"],
        yerr=points.get("ci95"),
        fmt="o",
        color=color,
        markersize=4,
        capsize=2,
        label=label,
    )
