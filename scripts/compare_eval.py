"""Compare two ``python -m model.eval`` JSON files number by number: the "same figures before and after" check.

Every leaf of the two files is compared, numbers rounded to ``--decimals`` places (4 by default), everything else
exactly; the run's circumstances (``created``, ``timing``, ``command`` by default) are left out. Prints each
differing key path with both values and exits 1 if any differ (2 if a file cannot be read), else prints how many
leaves agree and exits 0.

Example:
    python scripts/compare_eval.py /tmp/before.json /tmp/after.json
    python scripts/compare_eval.py a.json b.json --decimals 6 --ignore created,timing,command,data.dir
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterator
from typing import Any

IGNORED = ("created", "timing", "command")
"""Keys (dotted paths) that describe the run, not its figures."""


def leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted path, value) of every leaf; list items are indexed ``path[i]``."""
    if isinstance(obj, dict):
        if not obj:
            yield prefix, {}
        for k, v in obj.items():
            yield from leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list):
        if not obj:
            yield prefix, []
        for i, v in enumerate(obj):
            yield from leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def _same(a: Any, b: Any, decimals: int) -> bool:
    num = (int, float)
    if isinstance(a, num) and isinstance(b, num) and not isinstance(a, bool) and not isinstance(b, bool):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return round(float(a), decimals) == round(float(b), decimals)
    return a == b


def compare(a: dict, b: dict, decimals: int = 4, ignore: tuple[str, ...] = IGNORED) -> tuple[list[str], int]:
    """(lines describing each differing leaf, number of leaves compared)."""
    def kept(path: str) -> bool:
        return not any(path == p or path.startswith(p + ".") or path.startswith(p + "[") for p in ignore)

    la = {p: v for p, v in leaves(a) if kept(p)}
    lb = {p: v for p, v in leaves(b) if kept(p)}
    out = []
    for p in sorted(set(la) | set(lb)):
        if p not in la or p not in lb:
            out.append(f"{p}: only in {'the first' if p in la else 'the second'} file")
        elif not _same(la[p], lb[p], decimals):
            out.append(f"{p}: {la[p]!r} != {lb[p]!r}")
    return out, len(set(la) | set(lb))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/compare_eval.py", description=__doc__.splitlines()[0])
    p.add_argument("before")
    p.add_argument("after")
    p.add_argument("--decimals", type=int, default=4, help="places numbers are rounded to (default 4)")
    p.add_argument("--ignore", default=",".join(IGNORED), help="comma-separated dotted keys left out "
                                                                 f"(default {','.join(IGNORED)})")
    a = p.parse_args(argv)
    try:
        docs = [json.loads(open(f).read()) for f in (a.before, a.after)]
    except (OSError, ValueError) as e:
        print(f"cannot read: {e}", file=sys.stderr)
        return 2
    diffs, n = compare(*docs, decimals=a.decimals, ignore=tuple(k for k in a.ignore.split(",") if k))
    for line in diffs:
        print(line)
    print(f"{n - len(diffs)} of {n} leaves agree to {a.decimals} decimals; {len(diffs)} differ")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
