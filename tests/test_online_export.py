"""The LAA's step exported to a torch-only file: equal to the eager model within 1e-6,
loadable without laa-rl, and what ``OnlineEstimator.from_export`` runs from."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch
from _online_replay import replay, rollout

from laa_rl.online import OnlineEstimator
from laa_rl.online.export import export_laa_step, load_exported_step

CP = "fig4_age_vs_noage/cartpole_pq-q03_p01_estimator.use_age-True"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    online = OnlineEstimator.from_name(CP)
    path = tmp_path_factory.mktemp("export") / "step.pt2"
    export_laa_step(online.estimator, path, dt=online.dt, system="cartpole", known_control=False)
    return online, path


def test_the_exported_step_equals_the_eager_one(exported):
    online, path = exported
    laa, step = online.estimator, load_exported_step(path)
    gen = torch.Generator().manual_seed(0)
    for streams in (1, 7, 1024):  # any batch size
        args = [
            torch.randn(streams, 3, generator=gen),
            torch.randn(streams, 4, generator=gen) * 3,
            torch.rand(streams, 2, generator=gen) * 200,
            torch.randn(streams, 64, generator=gen),
            torch.randn(streams, 64, generator=gen),
        ]
        with torch.no_grad():
            eager = laa.step(*args)
        for a, b in zip(step.cell_step(*args), eager, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_online_from_the_file_equals_the_checkpoint(exported):
    online, path = exported
    td = rollout("cartpole", 0.2, 0.3, known_control=False, envs=2, slots=200, seed=8)
    from_file = OnlineEstimator.from_export(path, num_streams=2)
    assert from_file.dt == online.dt and from_file.measurement_dim == 4
    from_checkpoint = OnlineEstimator.from_name(CP, num_streams=2)
    torch.testing.assert_close(
        replay(from_file, td), replay(from_checkpoint, td), rtol=0, atol=1e-6
    )


def test_the_file_loads_with_torch_alone(exported):
    _, path = exported
    code = textwrap.dedent(
        f"""
        import json, sys, torch
        extra = {{"laa_rl.json": ""}}
        step = torch.export.load({str(path)!r}, extra_files=extra).module()
        meta = json.loads(extra["laa_rl.json"])
        k = 2
        prev, y = torch.zeros(k, meta["target_dim"]), torch.zeros(k, meta["measurement_dim"])
        h = c = torch.zeros(k, meta["hidden_size"])
        estimate, h, c = step(prev, y, torch.ones(k, 2), h, c)
        assert estimate.shape == (k, meta["target_dim"]) and meta["dt"] == 0.01
        assert not [m for m in sys.modules if m.startswith(("laa_rl", "torchrl", "tensordict"))]
        print("ok")
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
