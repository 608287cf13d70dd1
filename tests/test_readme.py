"""Every ```python block of the README runs as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index):
    exec(compile(BLOCKS[index], f"README.md block {index}", "exec"), {})


def test_readme_filter_example_beats_hold_on_its_own_rollout():
    """The whole-sequence KF example asserts ``error < 10.0``; on its rollout the KF scores
    ~4 and holding y~ ~12, so check it discriminates: well below hold on the same slots."""
    (block,) = [b for b in BLOCKS if "KalmanFilterEstimator" in b and "filter_sequence" in b]
    namespace: dict = {}
    exec(compile(block, "README.md filter block", "exec"), namespace)
    rollout, error = namespace["rollout"], float(namespace["error"])
    held = rollout["received_measurement"][..., :4].double()
    hold_error = float((held - rollout["measurement"][..., :4]).pow(2).sum(-1).mean().sqrt())
    assert error < 0.5 * hold_error, (error, hold_error)
