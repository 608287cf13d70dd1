"""make_figures: run directories -> the paper's figure panels (PNG) and the table behind them."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import pytest
import yaml
from _images import assert_png_figure
from hydra import compose, initialize_config_dir

from laa_rl.figures.report import (
    collect,
    figure_file_stem,
    figure_groups,
    find_runs,
    load_run,
    markdown_table,
    t_quantile_975,
)

ROOT = Path(__file__).resolve().parents[1]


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
        "rmse_components": {"a": 0.5 * rmse},  # one component, not the total
        "rmse_components_ci95": {"a": [0.45 * rmse, 0.55 * rmse]},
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
    noisy_age_model: str | None = "per_packet",
    with_run_entry: bool = True,
    seed: int | None = None,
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
            setting = {"network": {"mode": "fixed", "p": p, "q": q}, "age_key": age_key}
            if age_key == "noisy_age" and noisy_age_model is not None:
                setting["noisy_age_model"] = noisy_age_model
            settings.append({**setting, "estimators": est})
    metrics = {"system": system, "settings": settings}
    if with_run_entry:
        metrics["run"] = {
            "system": system,
            "train_network": train,
            "use_age": use_age,
            "known_control": known,
        }
        if seed is not None:
            metrics["run"]["seed"] = seed
    (run / "metrics.json").write_text(json.dumps(metrics))
    config = {
        "system": {"name": system},
        "network": train,
        "estimator": {"use_age": use_age},
        "age": {"known_control": known},
    }
    if seed is not None:
        config["seed"] = seed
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
        # the same model tested with the per-slot noisy age only (+experiment=evaluate)
        fake_run(
            root,
            f"age_{p}_per_slot",
            train={"mode": "fixed", "p": p, "q": 0.3},
            scores={"laa": r, "hold": 10 * r, "kalman_held": 2 * r},
            age_keys=("noisy_age",),
            noisy_factor=3.0,
            noisy_age_model="per_slot",
        )
        # the no-age run
        fake_run(
            root,
            f"noage_{p}",
            train={"mode": "fixed", "p": p, "q": 0.3},
            use_age=False,
            scores={"laa": 1.5 * r, "hold": 10 * r, "kalman_held": 2 * r},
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
    assert fig5.groups[0.01]["LAA, noisy age (per packet)"].rmse == 6.0
    assert fig5.groups[0.01]["LAA, noisy age (per slot)"].rmse == 9.0
    assert fig5.groups[0.01]["LAA, true age"].rmse == 3.0
    assert fig5.counts[(0.01, "LAA, true age")] == 1  # the per-slot run adds no true-age bar
    assert not any("no age" in s for s in fig5.series)
    assert fig5.series == [  # LAA first; each estimator's variants side by side
        "LAA, true age",
        "LAA, noisy age (per packet)",
        "LAA, noisy age (per slot)",
        "hold",  # it reads no age: one bar
        "TVKF (held control), true age",
        "TVKF (held control), noisy age (per packet)",
        "TVKF (held control), noisy age (per slot)",
    ]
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
    series = {figure_file_stem(f): f.series for f in figure_groups(collect([fake_runs])).figures}
    for png in pngs:  # every series of the panel is drawn, in its cycle colour
        colours = [f"C{i}" for i in range(len(series[png.stem]))]
        assert_png_figure(png, series_colors=colours)
    assert "fig4_age_vs_noage" in (out / "results.md").read_text()
    rows = (out / "records.csv").read_text().splitlines()
    assert rows[0].startswith("run,system,estimator") and len(rows) > 30
    assert make_figures.main([str(tmp_path / "nothing_here"), "--out", str(out)]) == 2
    assert "no run directory" in capsys.readouterr().err


def test_records_csv_holds_every_score_of_every_run(fake_runs, tmp_path):
    """Each row of records.csv against the metrics.json it came from (read here) and what
    its run was trained on (metrics.json's run entry, else .hydra/config.yaml)."""
    out = tmp_path / "figs"
    assert make_figures.main([str(fake_runs / "*"), "--out", str(out)]) == 0
    with (out / "records.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    # 2 p x (known 3 + age 3 x 2 age keys + per-slot 3 + no-age 3) + varying 3 x 3
    # + fixed q=0.007 3 x 2
    assert len(rows) == 2 * (3 + 6 + 3 + 3) + 9 + 6
    labels = {
        ("known", "laa"): "LAA (known control)",
        ("age", "laa"): "LAA",
        ("noage", "laa"): "LAA (no age)",
        ("varying", "laa"): "LAA (time-varying)",
        ("fixed", "laa"): "LAA",
    }
    seen = set()
    for row in rows:
        run = Path(row["run"])
        metrics = json.loads((run / "metrics.json").read_text())
        setting = next(
            s
            for s in metrics["settings"]
            if math.isclose(s["network"]["p"], float(row["test_p"]))
            and math.isclose(s["network"]["q"], float(row["test_q"]))
            and s["age_key"] == row["age_key"]
        )
        score = setting["estimators"][row["estimator"]]
        assert float(row["rmse"]) == score["rmse_total"]
        assert [float(row["ci_low"]), float(row["ci_high"])] == score["rmse_total_ci95"]
        assert float(row["rmse_a"]) == score["rmse_components"]["a"]
        assert int(row["num_episodes"]) == 4 and int(row["num_slots"]) == 10
        kind = run.name.split("_")[0]
        assert row["system"] == "linear_vehicle"
        assert row["use_age"] == str(kind != "noage")
        assert row["known_control"] == str(kind == "known")
        assert row["train_mode"] == ("varying" if kind == "varying" else "fixed")
        if kind == "varying":
            assert row["train_p"] == row["train_q"] == ""
        else:
            assert float(row["train_q"]) == (0.007 if kind == "fixed" else 0.3)
        display = {"hold": "hold", "kalman_held": "TVKF (held control)"}
        display["kalman_known"] = "TVKF (known control)"
        expected_label = labels.get((kind, row["estimator"])) or display[row["estimator"]]
        assert row["label"] == expected_label
        expected_model = {"age": "", "noisy_age": setting.get("noisy_age_model")}
        assert row["noisy_age_model"] == expected_model[row["age_key"]]
        seen.add((run.name, row["estimator"], row["age_key"], row["test_p"]))
    assert len(seen) == len(rows)  # one row per (run, estimator, age key, tested p)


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
    for png in out.glob("*.png"):
        assert_png_figure(png, series_colors=["C0", "C1", "C2"])
    table = (out / "results.md").read_text()
    metrics = json.loads((tmp_path / "multirun" / "p0.297" / "metrics.json").read_text())
    laa = metrics["settings"][0]["estimators"]["laa"]["rmse_total"]
    assert f"| 0.297 | {laa:.4g} [" in table
    assert "TVKF (held control), noisy age" in table and "KF (noise control)" in table


def test_runs_that_differ_in_seed_aggregate_into_a_mean_with_an_interval_over_seeds(tmp_path):
    """Three seeds at p = 0.1 (LAA 1.0, 1.2, 1.4; hold 10, 12, 14): mean 1.2, s = 0.2,
    t(0.975, 2) = 4.303, half width 4.303 * 0.2 / sqrt(3) = 0.49688; the interval over
    episodes is the mean of the runs' own ([0.9 r, 1.1 r]): [1.08, 1.32]."""
    root = tmp_path / "runs"
    train = {"mode": "fixed", "p": 0.1, "q": 0.3}
    for seed, r in enumerate((1.0, 1.2, 1.4)):
        fake_run(root, f"s{seed}", train=train, seed=seed, scores={"laa": r, "hold": 10 * r})
        # the no-age run of the same seed scores hold on the same episodes: one value a seed
        fake_run(root, f"s{seed}_noage", train=train, seed=seed, use_age=False,
                 scores={"laa": 2 * r, "hold": 10 * r})  # fmt: skip
    report = figure_groups(collect([root]))
    assert report.conflicts == []
    (fig,) = [f for f in report.figures if f.name == "fig4_age_vs_noage"]
    laa, hold = fig.groups[0.1]["LAA"], fig.groups[0.1]["hold"]
    assert laa.num_seeds == hold.num_seeds == 3
    assert laa.rmse == pytest.approx(1.2)
    half = 4.303 * 0.2 / math.sqrt(3)
    assert laa.interval == pytest.approx((1.2 - half, 1.2 + half))
    assert (laa.ci_low, laa.ci_high) == pytest.approx((1.08, 1.32))
    assert laa.components == pytest.approx({"a": 0.6})
    assert hold.rmse == pytest.approx(12.0)
    assert hold.interval == pytest.approx((12.0 - 10 * half, 12.0 + 10 * half))
    assert fig.groups[0.1]["LAA (no age)"].rmse == pytest.approx(2.4)
    table = markdown_table(report)
    assert f"1.2 [{1.2 - half:.3g}, {1.2 + half:.3g}] over 3 seeds; episodes [1.08, 1.32]" in table
    out = tmp_path / "figures"
    assert make_figures.main([str(root), "--out", str(out)]) == 0
    assert (out / "fig4_age_vs_noage_linear_vehicle_q0p3.png").is_file()


def test_two_seeds_floor_the_interval_at_zero_and_same_seed_values_still_conflict(tmp_path):
    root = tmp_path / "runs"
    train = {"mode": "fixed", "p": 0.1, "q": 0.3}
    fake_run(root, "a", train=train, seed=0, scores={"laa": 1.0, "hold": 5.0})
    fake_run(root, "b", train=train, seed=1, scores={"laa": 3.0, "hold": 5.0})
    fake_run(root, "c", train=train, seed=1, scores={"laa": 3.5, "hold": 5.0})
    report = figure_groups(collect([root]))
    (fig,) = [f for f in report.figures if f.name == "fig4_age_vs_noage"]
    laa = fig.groups[0.1]["LAA"]  # seeds 0 and 1 (c: same seed as b, first by path used)
    assert laa.num_seeds == 2 and laa.rmse == pytest.approx(2.0)
    half = 12.706 * math.sqrt(2.0) / math.sqrt(2)  # s = sqrt(2), t(0.975, 1) = 12.706
    assert laa.interval == pytest.approx((0.0, 2.0 + half))
    assert len(report.conflicts) == 1 and "3 (" in report.conflicts[0]
    assert fig.groups[0.1]["hold"].interval == pytest.approx((5.0, 5.0))  # no spread


def test_a_metrics_file_missing_what_the_figures_read_is_refused(tmp_path):
    """The figures read metrics.json only: no ``run`` entry, or a noisy-age setting that
    names no noisy-age model, is refused naming the run (not guessed from its config)."""
    train = {"mode": "fixed", "p": 0.1, "q": 0.3}
    scores = {"laa": 1.0, "hold": 2.0}
    ok = fake_run(tmp_path, "ok", train=train, scores=scores, age_keys=("age", "noisy_age"))
    assert {r.noisy_age_model for r in load_run(ok)} == {None, "per_packet"}
    no_run = fake_run(tmp_path, "no_run", train=train, scores=scores, with_run_entry=False)
    with pytest.raises(ValueError, match=r"no_run: metrics.json has no 'run' entry"):
        load_run(no_run)
    unnamed = fake_run(
        tmp_path,
        "unnamed",
        train=train,
        scores=scores,
        age_keys=("noisy_age",),
        noisy_age_model=None,
    )
    with pytest.raises(ValueError, match=r"unnamed: .*names no noisy_age_model"):
        load_run(unnamed)


def test_t_quantiles_against_tabulated_values():
    assert t_quantile_975(1) == 12.706 and t_quantile_975(30) == 2.042
    assert t_quantile_975(40) == pytest.approx(2.0211, abs=1e-3)
    assert t_quantile_975(120) == pytest.approx(1.9799, abs=1e-3)
    with pytest.raises(ValueError, match="degrees of freedom"):
        t_quantile_975(0)
