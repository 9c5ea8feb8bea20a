"""The import graph: the data module imports neither training nor evaluation, and evaluation and the bench never
import training (training may import evaluation's metrics), so there is no training <-> evaluation cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):  # function-level (lazy) imports count too
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def _package_imports(pkg: str) -> dict[str, set[str]]:
    return {str(p.relative_to(ROOT)): _imports(p) for p in (ROOT / pkg.replace(".", "/")).rglob("*.py")}


@pytest.mark.parametrize("pkg,forbidden", [("model.data", ("model.train", "model.eval", "model.bench")),
                                           ("model.eval", ("model.train",)),
                                           ("model.bench", ("model.train",))])
def test_no_forbidden_imports(pkg, forbidden):
    bad = {f: sorted(m for m in mods if m.split(".")[:2] in [x.split(".") for x in forbidden])
           for f, mods in _package_imports(pkg).items()}
    bad = {f: m for f, m in bad.items() if m}
    assert not bad, f"{pkg} must not import {forbidden}: {bad}"


def test_the_scan_sees_lazy_imports(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from model.train.stages import x\n    import model.eval.run\n")
    assert {"model.train.stages", "model.eval.run"} <= _imports(p)
