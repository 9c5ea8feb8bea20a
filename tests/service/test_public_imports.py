"""The service imports only the model's public API (issue 25): ``model`` itself and a few public packages."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SERVICE = Path(__file__).resolve().parents[2] / "service"
ALLOWED = ("model", "model.lighting", "model.exr", "model.imaging", "model.errors", "model.config", "model.redact")
"""Modules the service may import from the model package (``model.lighting``'s submodules count as it)."""


def allowed(module: str) -> bool:
    return module in ALLOWED or module.startswith("model.lighting.")


def model_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of a ``model`` module in a file, at any depth (lazy imports too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "model"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] == "model":
                out.append((node.lineno, node.module))
                if node.module == "model":  # `from model import facade` names a module, not the public API
                    out += [(node.lineno, f"model.{a.name}") for a in node.names
                            if (Path(__file__).resolve().parents[2] / "model" / a.name).with_suffix(".py").exists()
                            or (Path(__file__).resolve().parents[2] / "model" / a.name).is_dir()]
    return out


def test_scan_finds_forbidden_imports(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("import model.nets\ndef f():\n    from model.modes import MODES\n    from model import facade, LightingModel\n"
                 "from model.lighting.sh import project_sh\nfrom model import LightingModel\n")
    bad = [m for _, m in model_imports(f) if not allowed(m)]
    assert bad == ["model.nets", "model.modes", "model.facade"]


@pytest.mark.parametrize("path", sorted(SERVICE.rglob("*.py")), ids=lambda p: str(p.relative_to(SERVICE)))
def test_service_imports_only_the_public_api(path):
    bad = [f"{path.name}:{line} imports {mod}" for line, mod in model_imports(path) if not allowed(mod)]
    assert not bad, "; ".join(bad) + f" (the service may import only {ALLOWED}; export what it needs from model)"
