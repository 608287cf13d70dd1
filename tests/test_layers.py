"""The layers of docs/architecture.md: no laa_rl module imports one of a layer above it.

Read from the source (every ``import``, at module level or inside a function), so a lazy
import that points upward is caught as well as a top-level one.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "laa_rl"
ARCHITECTURE = PACKAGE.parent / "docs" / "architecture.md"


def picture_layers(text: str) -> list[set[str]]:
    """The layers of the picture under "## The layers", bottom first.

    Each line's left column (up to a run of two spaces) holds comma-separated parts of
    ``laa_rl``; a line opening with ``<-`` starts the layer above, any other line adds to
    the layer it follows.
    """
    section = text.split("## The layers", 1)[1]
    block = section.split("```", 2)[1]
    layers: list[set[str]] = []
    for line in block.strip("\n").splitlines():
        left = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0]
        names = {name.strip() for name in left.removeprefix("<-").split(",") if name.strip()}
        if left.startswith("<-") or not layers:
            layers.append(names)
        else:
            layers[-1] |= names
    return layers


#: the picture of docs/architecture.md, bottom first: a module may import its own layer
#: and the layers below it
LAYERS = picture_layers(ARCHITECTURE.read_text())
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


def test_the_picture_names_every_part_of_the_package_and_nothing_else():
    parts = {p.relative_to(PACKAGE).with_suffix("").parts[0] for p in MODULES}
    assert parts - set(RANK) == set(), "parts of laa_rl missing from docs/architecture.md"
    assert set(RANK) - parts == set(), "docs/architecture.md names parts laa_rl does not have"
    assert sum(len(layer) for layer in LAYERS) == len(RANK), "a part in two layers"


def test_the_picture_reads_as_layers():
    picture = """## The layers
```
keys, checks,        bottom
rundir               more of it
  <- network, envs   above
     online          the same layer
  <- train           the top
```
"""
    assert picture_layers(picture) == [
        {"keys", "checks", "rundir"},
        {"network", "envs", "online"},
        {"train"},
    ]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_module_imports_a_layer_above_its_own(path):
    own = path.relative_to(PACKAGE).with_suffix("").parts[0]
    above = {part for part in _imports(path) if RANK[part] > RANK[own]}
    assert not above, f"{path.relative_to(PACKAGE)} ({own}) imports {sorted(above)} from above"


def test_the_check_finds_an_upward_import(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from laa_rl.train import train\n    from laa_rl import keys\n")
    assert _imports(source) == {"train", "keys"}
