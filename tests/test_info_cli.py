"""``python -m model info --preset NAME`` prints parameter counts and GFLOPs as JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from model.__main__ import main
from model.info import PARAM_NAMES, param_counts

ROOT = Path(__file__).resolve().parents[1]


class TestInfoCli:
    def test_smoke_subprocess(self):
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        proc = subprocess.run(
            [sys.executable, "-m", "model", "info", "--preset", "tiny"],
            check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        d = json.loads(proc.stdout)
        assert d["preset"] == "tiny"
        assert list(d["params"]) == list(PARAM_NAMES)
        assert d["params"] == param_counts("tiny")
        assert d["total"] == sum(d["params"].values())
        assert 0 < d["total_inference"] < d["total"]
        assert set(d["gflops"]) == {"global", "per_pixel"}
        assert all(v > 0 for v in d["gflops"].values())

    def test_exception_unknown_preset(self, capsys):
        with pytest.raises(SystemExit) as e:
            main(["info", "--preset", "huge"])
        assert e.value.code == 2
        assert "tiny" in capsys.readouterr().err

    def test_exception_no_subcommand(self):
        with pytest.raises(SystemExit):
            main([])

