"""``scripts/estimate.py`` on a recorded packet log and ``examples/online_estimation.py``:
one row per requested time with the estimate, its age and error bar; the plot; bad logs."""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from pathlib import Path

import pytest
from _images import assert_png_figure

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "examples" / "data" / "packets_linear_vehicle.csv"
LV = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"


def load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_hold_on_the_example_log_is_the_freshest_packet_at_each_time(tmp_path):
    out = tmp_path / "estimates.csv"
    load(ROOT / "scripts" / "estimate.py").main(
        [
            "--model",
            LV,
            "--estimator",
            "hold",
            "--packets",
            str(LOG),
            "--out",
            str(out),
            "--period",
            "0.5",
            "--no-progress",
        ]
    )
    packets = sorted(_rows(LOG), key=lambda r: float(r["received_at"]))
    first = float(packets[0]["received_at"])
    rows = _rows(out)
    last = float(packets[-1]["received_at"])
    assert len(rows) == math.ceil((last - first) / 0.5) + 1  # a grid past the last packet
    for row in rows:  # by hand: the latest sent of the packets received by then
        now = float(row["time"])
        seen = [p for p in packets if float(p["received_at"]) <= now]
        freshest = max(seen, key=lambda p: float(p["sent_at"]))
        assert float(row["estimate_p_x"]) == pytest.approx(float(freshest["y0"]))
        assert float(row["estimate_v_y"]) == pytest.approx(float(freshest["y3"]))
        slots = round((now - first) / 0.1) - round((float(freshest["sent_at"]) - first) / 0.1)
        assert float(row["age_s"]) == pytest.approx(0.1 * slots)


def test_the_laa_on_every_packet_with_a_plot(tmp_path):
    out, image = tmp_path / "estimates.csv", tmp_path / "estimates.png"
    load(ROOT / "scripts" / "estimate.py").main(
        [
            "--model",
            LV,
            "--packets",
            str(LOG),
            "--out",
            str(out),
            "--plot",
            str(image),
            "--no-progress",
        ]
    )
    rows = _rows(out)
    assert len(rows) == len(_rows(LOG))  # one row per packet, duplicates included
    assert {"time", "slot", "age_s", "estimate_p_x", "error_p_x"} <= set(rows[0])
    assert_png_figure(image, series_colors=["C0", "g"])


def test_a_bad_log_is_refused_naming_the_problem(tmp_path):
    from laa_rl.online.packet_log import read_packet_log

    (tmp_path / "a.csv").write_text("sent_at,y0\n0.0,1.0\n")
    with pytest.raises(ValueError, match=r"no column\(s\) \['received_at'\]"):
        read_packet_log(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("received_at,sent_at,y0\n0.0,0.0,1.0\n0.1,0.1,abc\n")
    with pytest.raises(ValueError, match="line 3: y0='abc' is not a number"):
        read_packet_log(tmp_path / "b.csv")
    estimate = load(ROOT / "scripts" / "estimate.py")
    (tmp_path / "c.csv").write_text("received_at,sent_at,y0,y1\n0.0,0.0,1.0,2.0\n")
    with pytest.raises(ValueError, match=r"2 measurement columns.*measurement_dim=6"):
        estimate.main(
            [
                "--model",
                LV,
                "--packets",
                str(tmp_path / "c.csv"),
                "--out",
                str(tmp_path / "o.csv"),
                "--no-progress",
            ]
        )


def test_the_online_example_beats_hold_and_counts_its_packets(capsys):
    example = load(ROOT / "examples" / "online_estimation.py")
    rmse = example.run(LV, 0.1, 0.3, streams=4, slots=300, seed=1)
    assert set(rmse) == {"laa", "hold", "kalman_noise"}
    assert rmse["laa"] < 0.7 * rmse["hold"]
    out = capsys.readouterr().out
    assert "refused 1" in out and "duplicates 0" not in out
