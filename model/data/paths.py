"""Working files under $URBANLIGHT_HOME (SPEC §6): datasets, runs, caches — never in the repository."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["home", "data_dir", "runs_dir"]


def home() -> Path:
    """$URBANLIGHT_HOME, default ~/.cache/urbanlight (created on first use)."""
    p = Path(os.environ.get("URBANLIGHT_HOME") or Path.home() / ".cache" / "urbanlight").expanduser()
    p.mkdir(parents=True, exist_ok=True)
    return p


def data_dir(name: str) -> Path:
    return home() / "data" / name


def runs_dir(name: str) -> Path:
    p = home() / "runs" / name
    p.mkdir(parents=True, exist_ok=True)
    return p
