"""The layers of docs/architecture.md: no laa_rl module imports one of a layer above it.

Read from the source (every ``import``, at module level or inside a function), so a lazy
import that points upward is caught as well as a top-level one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "laa_rl"

#: the picture of docs/architecture.md, bottom first: a module may import its own layer
#: and the layers below it
LAYERS = [
    {"keys", "checks", "ring_buffer", "checkpoint", "rundir"},
    {"network"},
    {"transforms"},
    {"systems"},
    {"envs"},
    {"estimators"},
    {"factories", "rng", "losses", "scoring", "metrics_table"},
    {"online"},
    {"episodes"},
    {"train", "evaluate", "error_by_age"},
    {"validate", "jobs", "sweep"},
    {"ensemble"},
    {"report", "plots", "age_vs_rate"},
]
RANK = {name: rank for rank, layer in enumerate(LAYERS) for name in layer}


def _part(module: str) -> str:
    """The top-level part of ``laa_rl``: ``laa_rl.estimators.laa`` -> ``estimators``."""
    return module.split(".")[1]


def _imports(path: Path) -> set[str]:
    """The ``laa_rl`` parts a source file imports (``from laa_rl import x`` counts as x)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("laa_rl"):
            names = [f"laa_rl.{a.name}" for a in node.names] if node.module == "laa_rl" else []
            found.update(_part(m) for m in names or [node.module])
        elif isinstance(node, ast.Import):
            found.update(_part(a.name) for a in node.names if a.name.startswith("laa_rl."))
    return found


MODULES = sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


def test_every_module_has_a_layer():
    parts = {p.relative_to(PACKAGE).with_suffix("").parts[0] for p in MODULES}
    assert parts - set(RANK) == set()


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_imports_a_layer_above_its_own(path):
    own = path.relative_to(PACKAGE).with_suffix("").parts[0]
    above = {part for part in _imports(path) if RANK[part] > RANK[own]}
    assert not above, f"{path.relative_to(PACKAGE)} ({own}) imports {sorted(above)} from above"


def test_the_check_finds_an_upward_import(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from laa_rl.train import train\n    from laa_rl import keys\n")
    assert _imports(source) == {"train", "keys"}
