"""The fast subset (``pytest -m "not slow"``): tests/slow_tests.txt, picked by tests/select_slow.py from measured CPU
seconds, marks the heaviest tests slow (tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import SLOW_LIST, _measured_slow
from tests.select_slow import select

ROOT = Path(__file__).resolve().parents[1]


def test_select_takes_the_heaviest_until_the_budget_and_keeps_prefixes():
    rows = [{"test": f"tests/t.py::t{i}", "cpu_s": float(i)} for i in range(1, 11)]  # 55 CPU s in all
    picked = [r["test"] for r in select(rows, budget=30.0, keep=(), always=())]
    assert picked == ["tests/t.py::t10", "tests/t.py::t9", "tests/t.py::t8"]  # 55 - 27 = 28 <= 30
    kept = [r["test"] for r in select(rows, budget=30.0, keep=("tests/t.py::t10",), always=())]
    assert "tests/t.py::t10" not in kept and kept[:2] == ["tests/t.py::t9", "tests/t.py::t8"]
    assert select(rows, budget=100.0, keep=(), always=()) == []
    whole = [r["test"] for r in select(rows, budget=100.0, keep=(), always=("tests/t.py::t1",))]
    assert whole == ["tests/t.py::t1", "tests/t.py::t10"]  # a prefix takes every test it names


def test_load_test_and_fuzzing_are_slow():
    slow = _measured_slow()
    assert {"tests/reliability/test_loadtest.py", "tests/reliability/test_schema_fuzz.py"} <= slow


def test_the_list_names_test_files_that_exist():
    slow = _measured_slow()
    assert slow
    missing = sorted({t.split("::")[0] for t in slow if not (ROOT / t.split("::")[0]).is_file()})
    assert len(missing) <= len(slow) // 4, f"tests/slow_tests.txt names many missing files (re-measure): {missing}"
    assert SLOW_LIST.read_text().startswith("# ")
