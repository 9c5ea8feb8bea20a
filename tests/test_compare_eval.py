"""scripts/compare_eval.py: two evaluation JSONs agree to 4 decimals or the differing keys are printed (exit 1)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_eval.py"


@pytest.fixture(scope="module")
def ce():
    spec = importlib.util.spec_from_file_location("urbanlight_compare_eval", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


DOC = {"model": {"sha256": "ab"}, "metrics": {"model": {"sun": {"E_ang": {"mean": 29.14311, "n": 29}},
                                                     "hist": [0.1, 0.2]}},
       "created": "2026-01-01T00:00:00Z", "timing": {"wall_s": 200.0}}


def _write(tmp_path, name, doc):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return str(p)


def test_same_figures_pass(ce, tmp_path, capsys):
    other = json.loads(json.dumps(DOC))
    other["metrics"]["model"]["sun"]["E_ang"]["mean"] = 29.143114  # same to 4 decimals
    other["created"], other["timing"]["wall_s"] = "2027-01-01T00:00:00Z", 300.0  # the run, not its figures
    assert ce.main([_write(tmp_path, "a.json", DOC), _write(tmp_path, "b.json", other)]) == 0
    assert "0 differ" in capsys.readouterr().out


def test_differences_are_named(ce, tmp_path, capsys):
    other = json.loads(json.dumps(DOC))
    other["metrics"]["model"]["sun"]["E_ang"]["mean"] = 29.1433
    other["metrics"]["model"]["hist"] = [0.1]
    other["model"]["sha256"] = "cd"
    assert ce.main([_write(tmp_path, "a.json", DOC), _write(tmp_path, "b.json", other)]) == 1
    out = capsys.readouterr().out
    assert "metrics.model.sun.E_ang.mean: 29.14311 != 29.1433" in out
    assert "metrics.model.hist[1]: only in the first file" in out and "model.sha256" in out and "3 differ" in out


def test_unreadable_file(ce, tmp_path):
    assert ce.main([str(tmp_path / "missing.json"), _write(tmp_path, "a.json", DOC)]) == 2
