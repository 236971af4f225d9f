"""The data layer imports in one direction: views (and bop_io) at the bottom, the BOP reader, then pairs.

Every import statement counts, also those inside functions and under ``if TYPE_CHECKING``: the modules are
parsed with :mod:`ast`, not imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1] / "src" / "cogpose" / "data"
#: module -> level; a module may import only modules of the data layer with a lower level
LEVELS = {"bop_io": 0, "views": 0, "bop": 1, "pairs": 2}


def data_imports(module: str) -> set[str]:
    """The ``cogpose.data`` submodules that ``module`` imports anywhere in its source."""
    tree = ast.parse((DATA / f"{module}.py").read_text(encoding="utf-8"))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x / from .x import y
                base = "cogpose.data" + ("." + node.module if node.module else "")
            else:
                base = node.module or ""
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[:2] == ["cogpose", "data"] and len(parts) > 2 and parts[2] in LEVELS:
                found.add(parts[2])
    found.discard(module)
    return found


@pytest.mark.parametrize("module", sorted(LEVELS))
def test_data_layer_imports_point_down(module):
    upward = {m for m in data_imports(module) if LEVELS[m] >= LEVELS[module]}
    assert not upward, f"cogpose.data.{module} imports {sorted(upward)} (allowed: lower levels of {LEVELS})"


def test_import_parser_sees_function_level_imports(tmp_path, monkeypatch):
    src = "def f():\n    from cogpose.data.pairs import Pair\n    from cogpose.data import bop\n"
    (tmp_path / "probe.py").write_text(src)
    monkeypatch.setattr(f"{__name__}.DATA", tmp_path)
    assert data_imports("probe") == {"pairs", "bop"}


def test_instance_ref_lives_in_the_reader_and_pairs_reexports_it():
    from cogpose.data import bop, pairs

    assert pairs.InstanceRef is bop.InstanceRef and bop.InstanceRef.__module__ == "cogpose.data.bop"
