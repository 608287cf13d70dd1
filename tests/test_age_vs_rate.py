"""Figure 2 end to end at a tiny budget: the run directory, the numbers, the PNG."""

import json
import sys
from pathlib import Path

import pytest

from laa_rl.age_vs_rate import rate_grid, simulate_mean_age
from laa_rl.network import average_age

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import age_vs_rate as script  # noqa: E402


def test_rate_grid_stays_inside_the_stable_region():
    grid = rate_grid(0.3, 12)
    assert len(grid) == 12
    assert all(0 < p < 0.3 for p in grid)
    assert grid == sorted(grid)


def test_simulated_mean_age_is_near_the_closed_form_at_low_load():
    # q = 1: no queueing, the age cycles 0..Y-1 with Y ~ Geometric(p): mean (1 - p) / p.
    mean, ci95 = simulate_mean_age([0.5], [1.0], replicas=8, slots=2_000, warmup=100)
    assert mean.item() == pytest.approx(average_age(0.5, 1.0), rel=0.05)
    assert 0 < ci95.item() < 0.2


def test_script_writes_metrics_and_figure(tmp_path):
    script.main(
        [
            "--out",
            str(tmp_path),
            "--points",
            "3",
            "--replicas",
            "2",
            "--slots",
            "300",
            "--warmup",
            "50",
        ]
    )
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["results"]) == {"0.3", "0.5"}
    row = metrics["results"]["0.3"]
    assert len(row["p"]) == len(row["mean_age"]) == 3
    assert row["closed_form"] == pytest.approx([average_age(p, 0.3) for p in row["p"]])
    png = (tmp_path / "figures" / "fig2_age_vs_rate.png").read_bytes()
    assert png.startswith(b"\x89PNG")
