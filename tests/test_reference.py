"""The committed reference: the pretrained varying-network LAA loads and evaluates with no
training, and the committed table agrees with the run's own metrics.json."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.mark.parametrize("system", sorted(VARYING))
def test_reference_table_matches_the_run_metrics(system):
    metrics = json.loads((VARYING[system] / "metrics.json").read_text())
    first = metrics["settings"][0]
    laa = first["estimators"]["laa"]["rmse_total"]
    table = (REFERENCE / "results.md").read_text()
    assert f"{laa:.4g}" in table or f"{laa:.3g}" in table, (laa, first["label"])


@pytest.mark.parametrize("png", sorted(REFERENCE.glob("*.png")), ids=lambda p: p.name)
def test_reference_figures_are_png(png):
    assert png.read_bytes().startswith(b"\x89PNG")


def test_readme_shows_only_figures_that_exist():
    import re

    readme = (ROOT / "README.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert len(images) >= 16  # Fig. 2 and Figs. 3-7 for both systems
    missing = [path for path in images if not (ROOT / path).is_file()]
    assert not missing, missing
