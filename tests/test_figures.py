"""make_figures: run directories -> the paper's figure panels (PNG) and the table behind them."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

from laa_rl.report import collect, figure_file_stem, figure_groups, find_runs, markdown_table

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_figures = _load("laa_make_figures", ROOT / "scripts" / "make_figures.py")


def _score(rmse: float) -> dict:
    return {
        "rmse_total": rmse,
        "rmse_total_ci95": [0.9 * rmse, 1.1 * rmse],
        "rmse_components": {"a": rmse},
        "rmse_components_ci95": {"a": [0.9 * rmse, 1.1 * rmse]},
        "num_episodes": 4,
        "num_slots": 10,
    }


def fake_run(
    root: Path,
    name: str,
    *,
    system: str = "linear_vehicle",
    train: dict,
    tests: list[tuple[float, float]] | None = None,
    use_age: bool = True,
    known: bool = False,
    scores: dict[str, float],
    age_keys: tuple[str, ...] = ("age",),
    noisy_factor: float = 2.0,
    with_run_entry: bool = True,
) -> Path:
    """A run directory with a hand-written metrics.json (and .hydra/config.yaml)."""
    run = root / name
    (run / ".hydra").mkdir(parents=True)
    tests = tests or [(train["p"], train["q"])]
    settings = []
    for p, q in tests:
        for age_key in age_keys:
            factor = noisy_factor if age_key == "noisy_age" else 1.0
            est = {k: _score(v * (factor if k != "hold" else 1.0)) for k, v in scores.items()}
            settings.append(
                {
                    "network": {"mode": "fixed", "p": p, "q": q},
                    "age_key": age_key,
                    "estimators": est,
                }
            )
    metrics = {"system": system, "settings": settings}
    if with_run_entry:
        metrics["run"] = {
            "system": system,
            "train_network": train,
            "use_age": use_age,
            "known_control": known,
        }
    (run / "metrics.json").write_text(json.dumps(metrics))
    config = {
        "system": {"name": system},
        "network": train,
        "estimator": {"use_age": use_age},
        "age": {"known_control": known},
    }
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    return run


@pytest.fixture
def fake_runs(tmp_path) -> Path:
    root = tmp_path / "runs"
    for p, r in ((0.01, 3.0), (0.1, 2.0)):
        fake_run(
            root,
            f"known_{p}",
            train={"mode": "fixed", "p": p, "q": 0.3},
            known=True,
            scores={"laa": r, "hold": 10 * r, "kalman_known": r / 2},
        )
        fake_run(
            root,
            f"age_{p}",
            train={"mode": "fixed", "p": p, "q": 0.3},
            scores={"laa": r, "hold": 10 * r, "kalman_held": 2 * r},
            age_keys=("age", "noisy_age"),
        )
        # the no-age run: read back from .hydra/config.yaml only (no "run" entry)
        fake_run(
            root,
            f"noage_{p}",
            train={"mode": "fixed", "p": p, "q": 0.3},
            use_age=False,
            scores={"laa": 1.5 * r, "hold": 10 * r, "kalman_held": 2 * r},
            with_run_entry=False,
        )
    fake_run(
        root,
        "varying",
        train={"mode": "varying", "q_range": [0.01, 1.0]},
        tests=[(0.01, 0.3), (0.1, 0.3), (0.0007, 0.007)],
        scores={"laa": 2.5, "hold": 20.0, "kalman_held": 4.0},
    )
    # a fixed model of Fig. 7 (q = 0.007): in Fig. 7, not a Fig. 4 / 5 panel of its own
    fake_run(
        root,
        "fixed_q0007",
        train={"mode": "fixed", "p": 0.0007, "q": 0.007},
        scores={"laa": 7.0, "hold": 20.0, "kalman_held": 4.0},
        age_keys=("age", "noisy_age"),
    )
    return root


def test_runs_become_the_paper_figures_with_the_right_series(fake_runs):
    report = figure_groups(collect([fake_runs]))
    figs = {figure_file_stem(f): f for f in report.figures}
    assert set(figs) == {
        "fig3_known_control_linear_vehicle_q0p3",
        "fig4_age_vs_noage_linear_vehicle_q0p3",
        "fig5_noisy_age_linear_vehicle_q0p3",
        "fig6_varying_vs_fixed_linear_vehicle_q0p3",
        "fig7_varying_vs_fixed_linear_vehicle_q0p007",
    }
    fig3 = figs["fig3_known_control_linear_vehicle_q0p3"]
    assert fig3.series == ["LAA (known control)", "hold", "TVKF (known control)"]
    assert fig3.groups[0.01]["TVKF (known control)"].rmse == 1.5
    fig4 = figs["fig4_age_vs_noage_linear_vehicle_q0p3"]
    assert set(fig4.series) == {"LAA", "LAA (no age)", "hold", "TVKF (held control)"}
    assert fig4.groups[0.1]["LAA (no age)"].rmse == 3.0
    assert fig4.counts[(0.1, "hold")] == 2  # from the age and the no-age run, equal values
    fig5 = figs["fig5_noisy_age_linear_vehicle_q0p3"]
    assert fig5.groups[0.01]["LAA, noisy age"].rmse == 6.0
    assert fig5.groups[0.01]["LAA, true age"].rmse == 3.0
    assert not any("no age" in s for s in fig5.series)
    fig6 = figs["fig6_varying_vs_fixed_linear_vehicle_q0p3"]
    assert fig6.groups[0.1]["LAA (time-varying)"].rmse == 2.5
    assert fig6.groups[0.1]["LAA (fixed network)"].rmse == 2.0
    fig7 = figs["fig7_varying_vs_fixed_linear_vehicle_q0p007"]
    assert list(fig7.groups) == [0.0007]
    assert fig7.groups[0.0007]["LAA (fixed network)"].rmse == 7.0
    # the baselines differ between the varying run and the fixed runs: reported, first kept
    assert any("fig6_varying_vs_fixed" in c and "hold" in c for c in report.conflicts)
    table = markdown_table(report)
    assert "## fig3_known_control_linear_vehicle_q0p3" in table
    assert "| 0.01 | 3 [2.7, 3.3] | 30 [27, 33] | 1.5 [1.35, 1.65] |" in table


def test_make_figures_writes_pngs_table_and_csv(fake_runs, tmp_path, capsys):
    out = tmp_path / "figs"
    assert make_figures.main([str(fake_runs / "*"), "--out", str(out)]) == 0
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 5
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in pngs)
    assert "fig4_age_vs_noage" in (out / "results.md").read_text()
    rows = (out / "records.csv").read_text().splitlines()
    assert rows[0].startswith("run,system,estimator") and len(rows) > 30
    assert make_figures.main([str(tmp_path / "nothing_here"), "--out", str(out)]) == 2
    assert "no run directory" in capsys.readouterr().err


def test_make_figures_on_tiny_real_runs(tmp_path):
    run_script = _load("laa_run_script_fig", ROOT / "scripts" / "run.py")
    tiny = [
        "train=tiny",
        "eval=tiny",
        "logger.backend=none",
        "train.progress=false",
        "train.episodes=8",
        "train.episode_len=50",
        "train.scaling_warmup=20",
        "eval.num_episodes=4",
        "eval.episode_len=60",
    ]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for p in (0.01, 0.297):
            cfg = compose(
                config_name="config",
                overrides=[*tiny, "+experiment=fig5_noisy_age", f"network.p={p}"],
            )
            run_script.run(cfg, tmp_path / "multirun" / f"p{p}")
    assert len(find_runs([tmp_path / "multirun"])) == 2
    out = tmp_path / "figs"
    assert make_figures.main([str(tmp_path / "multirun"), "--out", str(out)]) == 0
    names = {p.stem for p in out.glob("*.png")}
    assert names == {"fig4_age_vs_noage_linear_vehicle_q0p3", "fig5_noisy_age_linear_vehicle_q0p3"}
    table = (out / "results.md").read_text()
    metrics = json.loads((tmp_path / "multirun" / "p0.297" / "metrics.json").read_text())
    laa = metrics["settings"][0]["estimators"]["laa"]["rmse_total"]
    assert f"| 0.297 | {laa:.4g} [" in table
    assert "TVKF (held control), noisy age" in table and "KF (noise control)" in table
