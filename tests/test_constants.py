"""The grid constants of SPEC §1-2 are defined once, in model/config.py; other modules import them."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"PANO_H", "PANO_W", "DOME_H", "DOME_W", "SUN_ROWS", "SUN_COLS", "N_CELLS", "N_SUN_CELLS", "NO_SUN",
         "N_CLASSES", "N_SUN_CLASSES", "NET_W", "NET_H", "IMAGE_W", "IMAGE_H", "Z_SKY", "Z_SUN", "Z_LOCAL"}
MODULES = ("model/lighting/panorama.py", "model/lighting/sun.py", "model/imaging.py", "model/lighting/__init__.py",
           "model/facade.py")


def assigned(path: Path) -> set[str]:
    """Module-level names a file assigns (not imports)."""
    out = set()
    for node in ast.parse(path.read_text()).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        for t in targets:
            for n in ast.walk(t):
                if isinstance(n, ast.Name):
                    out.add(n.id)
    return out


def test_defined_only_in_config():
    assert {"PANO_H", "SUN_ROWS", "IMAGE_W", "NO_SUN"} <= assigned(ROOT / "model/config.py")  # the scan sees them
    again = {m: sorted(assigned(ROOT / m) & NAMES) for m in MODULES}
    assert not any(again.values()), f"redefined outside model/config.py: {again}"


def test_the_names_agree():
    from model import config, imaging
    from model.lighting import panorama, sun

    assert (panorama.PANO_H, panorama.PANO_W, panorama.DOME_H) == (config.PANO_H, config.PANO_W, config.DOME_H)
    assert (sun.N_CELLS, sun.N_CLASSES, sun.NO_SUN) == (config.N_SUN_CELLS, config.N_SUN_CLASSES, config.NO_SUN)
    assert (imaging.NET_H, imaging.NET_W) == (config.IMAGE_H, config.IMAGE_W)
