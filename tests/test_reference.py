"""The committed reference: the pretrained varying-network LAA loads and evaluates with no
training, the committed table is the runs' own metrics.json, the figures are drawn, and the
committed Fig. 2 agrees with the exact mean age."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from _aoi_chain import exact_mean_age
from _images import assert_png_figure

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "outputs" / "reference"
VARYING = {
    system: REFERENCE / "runs" / "fig67_varying" / f"{system}_default"
    for system in ("linear_vehicle", "cartpole")
}


def test_reference_is_small():
    size = sum(f.stat().st_size for f in REFERENCE.rglob("*") if f.is_file())
    assert size < 20 * 2**20, f"outputs/reference/ is {size / 2**20:.1f} MiB (limit 20)"


@pytest.mark.parametrize("system", sorted(VARYING))
def test_pretrained_varying_laa_evaluates_without_training(tmp_path, system):
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "run.py"),
        "+experiment=evaluate",
        f"checkpoint={VARYING[system] / 'checkpoint.pt'}",
        "eval=tiny",
        f"hydra.run.dir={tmp_path}",
    ]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, timeout=300)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    scores = metrics["settings"][0]["estimators"]
    assert metrics["train"]["checkpoint"].endswith("checkpoint.pt")
    assert metrics["run"]["system"] == system
    # a trained model is far better than hold on the varying network it was trained on
    assert scores["laa"]["rmse_total"] < 0.8 * scores["hold"]["rmse_total"]


def _tables(markdown: str) -> dict[str, dict[str, dict[str, str]]]:
    """``{section: {p: {series: cell}}}`` of every ``## section`` table of results.md."""
    tables: dict[str, dict[str, dict[str, str]]] = {}
    section, header = None, None
    for line in markdown.splitlines():
        if line.startswith("## "):
            section, header = line[3:].strip(), None
            tables[section] = {}
        elif section and line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if header is None:
                header = cells[1:]
            else:
                tables[section][cells[0]] = dict(zip(header, cells[1:], strict=True))
    return tables


def _cell(score: dict) -> str:
    lo, hi = score["rmse_total_ci95"]
    return f"{score['rmse_total']:.4g} [{lo:.3g}, {hi:.3g}]"


def _stem(figure: str, system: str, q: float) -> str:
    return f"{figure}_{system}_q{q:g}".replace(".", "p")


def _seeds_cell(scores: list[dict]) -> str:
    """The cell of one value from runs of several seeds: the mean, Student's t 95%
    interval over the seeds (floored at 0), the mean of their intervals over episodes."""
    t975 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776}
    n = len(scores)
    values = [s["rmse_total"] for s in scores]
    mean = sum(values) / n
    half = t975[n] * math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)
    lo = sum(s["rmse_total_ci95"][0] for s in scores) / n
    hi = sum(s["rmse_total_ci95"][1] for s in scores) / n
    return (
        f"{mean:.4g} [{max(mean - half, 0.0):.3g}, {mean + half:.3g}] over {n} seeds; "
        f"episodes [{lo:.3g}, {hi:.3g}]"
    )


def _expected_laa_cells() -> dict[tuple[str, str, str], str]:
    """Every LAA cell of the paper's figures, rebuilt from each committed run's metrics.json
    by the figures' definitions: Fig. 3 the known-control LAA, Fig. 4 the LAA with / without
    age, Fig. 5 with the true / noisy age (each on its training network), Figs. 6-7 the
    time-varying LAA on every tested network and the fixed ones on their own; a cell that
    runs of several seeds give (``runs_seeds/``) is their mean over seeds."""
    by_seed: dict[tuple[str, str, str], dict[int, dict]] = {}
    per_slot = sorted((REFERENCE / "runs_noisy_per_slot").glob("*/metrics.json"))
    seeds = sorted((REFERENCE / "runs_seeds").glob("*/*/metrics.json"))
    for path in sorted((REFERENCE / "runs").glob("*/*/metrics.json")) + per_slot + seeds:
        metrics = json.loads(path.read_text())
        run, system = metrics["run"], metrics["run"]["system"]
        train_net = run["train_network"]
        for setting in metrics["settings"]:
            net, age_key = setting["network"], setting["age_key"]
            p, q = f"{net['p']:g}", float(net["q"])
            seed, score = int(run.get("seed", 0)), setting["estimators"]["laa"]

            def add(key: tuple[str, str, str], seed: int = seed, score: dict = score) -> None:
                by_seed.setdefault(key, {}).setdefault(seed, score)  # a seed counts once

            slow = math.isclose(q, 0.007)
            if train_net["mode"] != "fixed":
                if age_key == "age":
                    fig = "fig7_varying_vs_fixed" if slow else "fig6_varying_vs_fixed"
                    add((_stem(fig, system, q), p, "LAA (time-varying)"))
                continue
            if (train_net["p"], train_net["q"]) != (net["p"], net["q"]):
                continue
            if run["known_control"]:
                add((_stem("fig3_known_control", system, q), p, "LAA (known control)"))
            elif slow:
                add((_stem("fig7_varying_vs_fixed", system, q), p, "LAA (fixed network)"))
            elif age_key == "age":
                series = "LAA" if run["use_age"] else "LAA (no age)"
                add((_stem("fig4_age_vs_noage", system, q), p, series))
                if run["use_age"]:
                    fig6 = _stem("fig6_varying_vs_fixed", system, q)
                    add((fig6, p, "LAA (fixed network)"))
            if run["use_age"] and not run["known_control"] and not slow:
                if age_key == "age":
                    series = "LAA, true age"
                else:
                    series = f"LAA, noisy age ({setting['noisy_age_model'].replace('_', ' ')})"
                add((_stem("fig5_noisy_age", system, q), p, series))
    return {
        key: _cell(*runs.values()) if len(runs) == 1 else _seeds_cell(list(runs.values()))
        for key, runs in by_seed.items()
    }


def test_reference_table_is_the_runs_metrics():
    """Every LAA cell of results.md equals the one rebuilt from the runs' metrics.json, and
    every LAA cell of the table is accounted for (no stale or foreign number)."""
    tables = _tables((REFERENCE / "results.md").read_text())
    expected = _expected_laa_cells()
    assert len(expected) >= 80  # 2 systems x Figs. 3-7
    found = {
        (section, p, series): cell
        for section, rows in tables.items()
        for p, row in rows.items()
        for series, cell in row.items()
        if series.startswith("LAA") and cell != "-"
    }
    assert found == expected


ABLATION = "## Ablation: Algorithm 1's unweighted loss"
FILTER = {"linear_vehicle": "kalman_noise", "cartpole": "ukf_held"}


def _paper_setting_scores(runs: Path) -> dict[tuple[str, str, float], dict[float, dict]]:
    """``{(system, train mode, q): {p: estimators}}`` of the with-age, network-control runs
    under ``runs``, true age, q = 0.3 and 0.5; a fixed model on its own setting only."""
    out: dict[tuple[str, str, float], dict[float, dict]] = {}
    for path in sorted(runs.glob("*/*/metrics.json")):
        metrics = json.loads(path.read_text())
        run = metrics["run"]
        train_net = run["train_network"]
        if not run["use_age"] or run["known_control"]:
            continue
        for setting in metrics["settings"]:
            net = setting["network"]
            if setting["age_key"] != "age" or net["q"] not in (0.3, 0.5):
                continue
            if train_net["mode"] == "fixed" and (train_net["p"], train_net["q"]) != (
                net["p"],
                net["q"],
            ):
                continue
            key = (run["system"], train_net["mode"], net["q"])
            out.setdefault(key, {})[net["p"]] = setting["estimators"]
    return out


def test_reference_readme_ablation_table_is_the_runs_metrics():
    """The reference README's unweighted-loss table: one row per (system, model, q) of
    ``runs_unweighted/``, each triple (p ascending) the runs' own RMSEs, the default-loss
    column the committed reference runs'."""
    section = (REFERENCE / "README.md").read_text().split(ABLATION, 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("| ")]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines[1:]]
    unweighted = _paper_setting_scores(REFERENCE / "runs_unweighted")
    balanced = _paper_setting_scores(REFERENCE / "runs")
    assert len(unweighted) >= 4  # the linear vehicle's varying and fixed models, q = 0.3, 0.5
    assert {(r[0], r[1], float(r[2])) for r in rows} == set(unweighted)

    def triple(scores: dict[float, dict], estimator: str) -> str:
        assert len(scores) == 3, scores
        return " / ".join(f"{scores[p][estimator]['rmse_total']:.4g}" for p in sorted(scores))

    for system, mode, q, *cells in rows:
        key = (system, mode, float(q))
        want = [
            triple(unweighted[key], "laa"),
            triple(balanced[key], "laa"),
            triple(balanced[key], FILTER[system]),
            triple(balanced[key], "hold"),
        ]
        assert cells == want, key


@pytest.mark.parametrize("png", sorted(REFERENCE.glob("*.png")), ids=lambda p: p.name)
def test_reference_figures_are_drawn(png):
    # 3.8 in high at 150 dpi; every panel has at least LAA, hold and a filter / other LAA
    pixels = assert_png_figure(png, series_colors=["C0", "C1", "C2"])
    assert pixels.shape[0] == 570


def test_reference_readme_shows_only_figures_that_exist():
    import re

    readme = (REFERENCE / "README.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert len(images) >= 16  # Fig. 2 and Figs. 3-7 for both systems
    missing = [path for path in images if not (REFERENCE / path).is_file()]
    assert not missing, missing


def test_reference_fig2_simulation_matches_the_exact_mean_age():
    """The committed Fig. 2: its closed-form column is the exact Markov-chain mean age, and
    its simulated points lie within K standard errors of it up to a load p / q of 0.9 (above,
    the 2000-slot warm-up is short of the queue's relaxation time; those points are drawn)."""
    run = REFERENCE / "fig2_age_vs_rate"
    assert_png_figure(run / "figures" / "fig2_age_vs_rate.png", size=(750, 540))
    results = json.loads((run / "metrics.json").read_text())["results"]
    checked = 0
    for q, row in results.items():
        for p, simulated, ci95, closed in zip(
            row["p"], row["mean_age"], row["ci95"], row["closed_form"], strict=True
        ):
            exact = exact_mean_age(p, float(q))
            assert closed == pytest.approx(exact, rel=1e-9)
            if p / float(q) <= 0.9:
                checked += 1
                assert abs(simulated - exact) < 4.5 * ci95 / 1.96, (q, p, simulated, exact)
    assert checked >= 16
