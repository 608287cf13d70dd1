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
        ax.errorbar(
            points["p"],
            points["mean_age"],
            yerr=points.get("ci95"),
            fmt="o",
            color=color,
            markersize=4,
            capsize=2,
            label=f"simulation, q = {q:g}",
        )
    ax.set_xlabel("arrival probability p (packets / slot)")
    ax.set_ylabel("mean age (slots)")
    ax.set_yscale("log")
    ax.set_title("Average age of FCFS Geo/Geo/1 updates")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
