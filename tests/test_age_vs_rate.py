"""Figure 2 end to end at a tiny budget: the closed form against an exact Markov chain, the
simulated mean ages against the closed form within their standard errors, the PNG."""

import json
import sys
from pathlib import Path

import pytest
from _aoi_chain import exact_mean_age
from _images import assert_png_figure

from laa_rl.figures.age_vs_rate import rate_grid, simulate_mean_age
from laa_rl.network import average_age

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import age_vs_rate as script  # noqa: E402

#: standard errors a simulated mean may lie from the truth (normal tail ~7e-6; the se is
#: itself estimated from 24-32 replicas, which widens the tail a little)
K_SE = 4.5


def test_rate_grid_stays_inside_the_stable_region():
    grid = rate_grid(0.3, 12)
    assert len(grid) == 12
    assert all(0 < p < 0.3 for p in grid)
    assert grid == sorted(grid)


@pytest.mark.parametrize(
    ("p", "q"),
    [(0.01, 0.3), (0.1, 0.3), (0.25, 0.3), (0.05, 0.5), (0.45, 0.5), (0.5, 1.0), (0.6, 0.7)],
)
def test_closed_form_equals_the_exact_markov_chain(p, q):
    """average_age (renewal-reward) against sums over the queue-length chain (tests/_aoi_chain)."""
    assert average_age(p, q) == pytest.approx(exact_mean_age(p, q), rel=1e-9)


def test_simulated_mean_age_matches_the_closed_form_within_its_standard_error():
    # q = 1: no queueing, the age cycles 0..Y-1 with Y ~ Geometric(p): mean (1 - p) / p
    mean, ci95 = simulate_mean_age([0.5, 0.2], [1.0, 0.6], replicas=32, slots=1000, warmup=100)
    for i, (p, q) in enumerate([(0.5, 1.0), (0.2, 0.6)]):
        se = ci95[i].item() / 1.96  # ci95 is 1.96 standard errors over the replicas
        assert abs(mean[i].item() - exact_mean_age(p, q)) < K_SE * se, (p, q)
        assert K_SE * se < 0.1 * average_age(p, q)  # the check has power: a 10% shift fails


def test_script_writes_metrics_and_figure(tmp_path):
    """One p per q at half the load (p = 0.505 q), 24 replicas of 2000 slots."""
    script.main(
        [
            *("--out", str(tmp_path), "--q", "0.3", "0.5", "--points", "1"),
            *("--replicas", "24", "--slots", "2000", "--warmup", "300"),
            "--disciplines",  # none: the per-discipline panel has its own test
        ]
    )
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["results"]) == {"0.3", "0.5"}
    for q, row in metrics["results"].items():
        assert len(row["p"]) == len(row["mean_age"]) == len(row["ci95"]) == 1
        p, simulated, ci95 = row["p"][0], row["mean_age"][0], row["ci95"][0]
        assert p == pytest.approx(0.505 * float(q))  # rate_grid's single point
        exact = exact_mean_age(p, float(q))
        assert row["closed_form"][0] == pytest.approx(exact, rel=1e-9)
        se = ci95 / 1.96
        assert abs(simulated - exact) < K_SE * se, (q, simulated, exact, se)
        assert K_SE * se < 1.0, (q, se)  # a +1-slot age offset would fail (measured 0.65, 0.22)
    # the figure: 5 x 3.6 in at 150 dpi, both q's closed-form curve and points drawn
    png = tmp_path / "figures" / "fig2_age_vs_rate.png"
    assert_png_figure(png, size=(750, 540), series_colors=["C0", "C1"])


def test_the_discipline_panel_agrees_with_each_closed_form(tmp_path):
    """One rate per discipline at q = 0.5 (FCFS at p = 0.25, the others at p = 0.505)."""
    script.main(
        [
            *("--out", str(tmp_path), "--q", "0.5", "--points", "1"),
            *("--replicas", "32", "--slots", "1000", "--warmup", "150"),
        ]
    )
    panel = json.loads((tmp_path / "metrics.json").read_text())["disciplines"]
    assert panel["q"] == 0.5
    assert set(panel["results"]) == {"fcfs", "lcfs_preemptive", "blocking", "replace"}
    for name, row in panel["results"].items():
        assert max(row["p"]) > 0.5 or name == "fcfs"  # the others run past p = q
        for p, simulated, ci95 in zip(row["p"], row["mean_age"], row["ci95"], strict=True):
            truth = average_age(p, 0.5, name)
            assert abs(simulated - truth) < K_SE * ci95 / 1.96, (name, p, simulated, truth)
    assert_png_figure(
        tmp_path / "figures" / "fig2_disciplines.png",
        size=(750, 540),
        series_colors=["C0", "C1", "C2", "C3"],
    )
