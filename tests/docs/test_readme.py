"""The README's commands run as written: quick start, HTTP API, CLI, Python API; the long ones are checked by --help.

Every ``bash`` and ``python`` block of README.md is taken as written. The fast tests check that each command is one
this file knows how to run (a new kind of command must be added to :data:`RULES`), that every flag a documented
command uses (README.md and docs/training.md) is one its ``--help`` lists, the links, the line budget, the example
photos and the model cards. The slow test runs the blocks in order in a fresh-clone layout (a temporary folder with
the repository's top-level entries linked in and ``examples/`` copied) against a service on the shipped weights
that it starts on a free loopback port (``127.0.0.1:8000`` in the README becomes that port): the CLI writes its
files, ``curl`` gets JSON and EXR answers, the Python blocks print shapes that must equal the shapes their
comments state; then the Python of docs/engines.md that needs no engine. Commands that install, build images or
run the whole suite are replaced by a syntax check of their script.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import runpy
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
VENV_BIN = Path(sys.executable).parent

FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(path: Path, lang: str) -> list[str]:
    return [body for kind, body in FENCE.findall(path.read_text()) if kind == lang]


def commands(block: str) -> list[str]:
    """Logical command lines of a bash block: comment lines dropped; backslash continuations and lines inside an
    open quote kept with the line they continue."""
    out, cur = [], ""
    for line in block.splitlines():
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        cur = f"{cur}\n{line}" if cur else line
        if cur.endswith("\\"):  # a continuation line: kept as written, bash joins it
            continue
        try:
            shlex.split(cur, comments=True)
        except ValueError:  # an open quote: the command goes on
            continue
        out.append(cur.strip())
        cur = ""
    assert not cur, f"unterminated command: {cur!r}"
    return out


# How each README command runs in the slow test. "run": as written (the port rewritten); "check": a replacement
# that checks without installing, building or running the whole suite; "skip-server": the test's own server
# stands in for it.
RULES: list[tuple[re.Pattern, str, str | None]] = [
    (re.compile(r"^bash scripts/setup\.sh && \.venv/bin/urbanlight serve$"), "check",
     "bash -n scripts/setup.sh && .venv/bin/urbanlight serve --help >/dev/null"),
    (re.compile(r"^bash \.ci/run$"), "check", "bash -n .ci/run"),
    (re.compile(r"^docker build -t urbanlight \. && docker run "), "check",
     "test -f Dockerfile && grep -q '^HEALTHCHECK' Dockerfile"),
    (re.compile(r"^bash tests/docker/build_and_smoke\.sh$"), "check", "bash -n tests/docker/build_and_smoke.sh"),
    (re.compile(r"^urbanlight serve( &)?$"), "skip-server", None),
    (re.compile(r"^urbanlight serve --port 8000$"), "skip-server", None),
    (re.compile(r"^\. \.venv/bin/activate$"), "run", None),
    (re.compile(r"^urbanlight (estimate|render|info)\b"), "run", None),
    (re.compile(r"^python examples/compare\.py "), "run", None),
    (re.compile(r"^curl "), "run", None),
    (re.compile(r"^python -c "), "run", None),
]


def rule(cmd: str):
    bare = re.sub(r"\s+#[^'\"]*$", "", cmd)  # a trailing comment
    for pat, kind, repl in RULES:
        if pat.search(bare):
            return kind, repl
    return None, None


def readme_commands() -> list[str]:
    return [c for b in blocks(README, "bash") for c in commands(b)]


# ---------------------------------------------------------------------------------------------------- fast checks
def test_readme_is_short():
    n = len(README.read_text().splitlines())
    assert n <= 200, f"README.md has {n} lines (at most 200): move detail to docs/"


def test_every_readme_command_has_a_rule():
    unknown = [c for c in readme_commands() if rule(c)[0] is None]
    assert not unknown, f"README commands this test does not know how to run: {unknown}"


def test_links_resolve():
    """Every relative link of the user-facing documents names a file of the repository."""
    docs = [README, ROOT / "MODEL_CARD.md", ROOT / "CHANGELOG.md", ROOT / "docs/training.md",
            ROOT / "docs/engines.md", ROOT / "docs/benchmarks-earlier.md", ROOT / "model/weights/README.md"]
    missing = []
    for doc in docs:
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            if not (doc.parent / target.split("#")[0]).exists():
                missing.append(f"{doc.relative_to(ROOT)} -> {target}")
    assert not missing, f"links to missing files: {missing}"


def _help_text(prog: str, sub: str | None) -> str:
    """``--help`` of a documented command, in this process (runpy for ``python -m``)."""
    argv = ([sub] if sub else []) + ["--help"]
    buf = io.StringIO()
    old = sys.argv
    code = None
    with contextlib.redirect_stdout(buf):
        try:
            if prog == "urbanlight":
                from service.cli import main

                code = main(argv)
            else:
                sys.argv = [prog, *argv]
                runpy.run_module(prog, run_name="__main__", alter_sys=False)
        except SystemExit as e:
            code = e.code
        finally:
            sys.argv = old
    assert code in (0, None), f"{prog} {' '.join(argv)} exited {code}"
    assert "usage:" in buf.getvalue(), f"{prog} {' '.join(argv)} printed no help"
    return buf.getvalue()


def _documented_invocations() -> list[tuple[str, str | None, list[str], str]]:
    """(prog, subcommand, flags, command) of each `python -m ...` / `urbanlight ...` command of the README and the
    training guide."""
    cmds = readme_commands() + [c for b in blocks(ROOT / "docs/training.md", "bash") for c in commands(b)]
    found = []
    for cmd in cmds:
        for part in re.split(r"\s*(?:&&|\|)\s*", cmd.replace("\\\n", " ")):
            toks = shlex.split(part, comments=True)
            if toks[:1] in (["python"], [".venv/bin/python"]) and toks[1:2] == ["-m"] and \
                    toks[2].split(".")[0] in ("model", "service"):
                prog, rest = toks[2], toks[3:]
            elif toks[:1] in (["urbanlight"], [".venv/bin/urbanlight"]):
                prog, rest = "urbanlight", toks[1:]
            else:
                continue
            sub = rest[0] if rest and re.fullmatch(r"[a-z][a-z0-9-]*", rest[0]) else None
            flags = sorted({t.split("=")[0] for t in rest if t.startswith("--") and t != "--help"})
            found.append((prog, sub, flags, part))
    return found


def test_documented_flags_exist():
    """Each flag of a documented command is listed by that command's --help (a renamed flag fails here)."""
    inv = _documented_invocations()
    progs = {p for p, *_ in inv}
    assert {"urbanlight", "model.train", "model.synth", "model.eval"} <= progs, progs
    helps: dict[tuple, str] = {}
    bad = []
    for prog, sub, flags, cmd in inv:
        key = (prog, sub)
        if key not in helps:
            helps[key] = _help_text(prog, sub)
        bad += [f"{cmd!r}: {f}" for f in flags if not re.search(re.escape(f) + r"\b", helps[key])]
    assert not bad, f"flags not in the command's --help: {bad}"


def test_examples_match_the_readme():
    from PIL import Image

    names = ("sunny_street", "low_sun_square", "overcast_square")
    for n in names:
        img = Image.open(ROOT / "examples" / f"{n}.png")
        truth = json.loads((ROOT / "examples" / f"{n}.json").read_text())
        vis = Image.open(ROOT / "examples" / "visibility" / f"{n}.png")
        assert img.size == vis.size == (320, 240) == tuple(truth["image_size"])
        assert truth["generator_version"] == "0.4.0" and truth["denoised"] is True
        assert (truth["sun"] is None) == (not truth["sunny"])
        for p in truth["probes"]:
            lit = vis.getpixel(tuple(p["pixel"])) > 127
            assert lit == p["sun_visible"], (n, p)
        assert (ROOT / "examples" / f"{n}.png").stat().st_size < 150_000
    # the points of the README's commands lie inside every example photo
    for cmd in readme_commands():
        if "--pixels" in cmd:
            pts = re.search(r"--pixels ((?:\d+,\d+ ?)+)", cmd).group(1).split()
            assert all(0 <= int(x) < 320 and 0 <= int(y) < 240 for x, y in (p.split(",") for p in pts)), cmd
    sunny = json.loads((ROOT / "examples/sunny_street.json").read_text())
    by_px = {tuple(p["pixel"]): p["sun_visible"] for p in sunny["probes"]}
    assert by_px[(170, 143)] is True and by_px[(272, 89)] is False  # as the README says


def test_model_cards():
    card = ROOT / "model/weights/urbanlight-small.json"
    assert card.stat().st_size <= 30_000, f"{card.name}: {card.stat().st_size} bytes (at most 30 KB)"
    data = json.loads(card.read_text())
    for key in ("heldout_metrics", "heldout_baseline_mean_lighting", "validation_metrics", "stages", "limitations"):
        assert key in data, key
    assert not [k for k in data if "_study" in k or re.search(r"_v\d+$", k)], "studies and old versions moved out"
    text = (ROOT / "MODEL_CARD.md").read_text()
    for section in ("## Model details", "## Intended use", "## Training data", "## Training procedure",
                    "## Evaluation", "## Limitations and biases", "## Licence"):
        assert section in text, section


# ---------------------------------------------------------------------------------------------------- as written
def shapes(text: str) -> list[tuple[int, ...]]:
    text = re.sub(r"torch\.Size\(\[([\d, ]*)\]\)", lambda m: "(" + m.group(1) + ("," if "," not in m.group(1)
                                                                                  else "") + ")", text)
    return [tuple(int(v) for v in m.split(",") if v.strip()) for m in re.findall(r"\((\d+(?:, ?\d+)*,?)\)", text)]


def fresh_clone(tmp: Path) -> Path:
    """A folder laid out like a fresh clone after setup: the repository's top-level entries linked in (the venv
    too), examples/ copied (the commands write beside it)."""
    work = tmp / "clone"
    work.mkdir()
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    tops = {line.split("/")[0] for line in tracked.splitlines()} | {".venv", "examples"}
    for name in sorted(tops):
        if (ROOT / name).exists():
            if name == "examples":
                shutil.copytree(ROOT / name, work / name)
            else:
                (work / name).symlink_to(ROOT / name)
    return work


@pytest.mark.slow
def test_readme_runs_as_written(tmp_path):
    from service.settings import Settings
    from tests.client.helpers import live_server

    work = fresh_clone(tmp_path)
    env = {**os.environ, "PATH": f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}",
           "URBANLIGHT_HOME": str(tmp_path / "home")}
    env.pop("URBANLIGHT_URL", None)
    settings = Settings()  # the shipped weights, the default limits

    def sh(script: str, timeout: int = 600) -> str:
        # -e: a failing command fails the block (as a user would notice); no pipefail: `... | head` is as written
        r = subprocess.run(["bash", "-c", "set -eu\n" + script], cwd=work, env=env, capture_output=True,
                           text=True, timeout=timeout)
        assert r.returncode == 0, f"{script}\nexit {r.returncode}\nstdout: {r.stdout[-2000:]}\nstderr: {r.stderr[-3000:]}"
        return r.stdout

    with live_server(settings, timeout_s=300) as url:
        port = url.rsplit(":", 1)[1]
        for block in blocks(README, "bash"):
            lines = []
            for cmd in commands(block):
                kind, repl = rule(cmd)
                if kind == "run":
                    lines.append(cmd.replace("127.0.0.1:8000", f"127.0.0.1:{port}"))
                elif kind == "check":
                    lines.append(repl)
            out = sh("\n".join(lines))
            if "/v1/estimate" in block:
                est = json.loads((work / "est.json").read_text())
                assert est["global"]["sky_dome_exr"] and all(p["panorama_exr"] for p in est["pixels"])
                assert (work / "local.exr").read_bytes()[:4] == b"\x76\x2f\x31\x01", "local.exr is no EXR file"
                assert '"sun_light"' in out and '"irradiance_rgb"' in out  # the render answer
            if "visibility_class" in block:
                assert "'azimuth_deg'" in out and "'top_k'" in out and re.search(r"\['(lit|shadowed|uncertain)', '", out), out
            if "compare.py" in block:
                assert "sunny_street" in out and "angle" in out and "verdict" in out
        # the CLI's files: one folder per example photo (the truth files beside them are no photos)
        assert sorted(p.name for p in (work / "out").iterdir()) == ["low_sun_square", "overcast_square", "sunny_street"]
        d = work / "out" / "sunny_street"
        for f in ("sky_dome.exr", "local_170_143.exr", "local_272_89.exr", "sh.json", "sun.json", "manifest.json"):
            assert (d / f).is_file(), f
        assert (work / "edit" / "sky_dome.exr").is_file() and (work / "nosun" / "sky_dome.exr").is_file()
        assert (work / "out_url" / "sunny_street" / "sun.json").is_file()

        # the Python blocks: each print's shapes are those its comment states
        for code in blocks(README, "python"):
            code = code.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
            r = subprocess.run([sys.executable, "-"], input=code, cwd=work, env=env, capture_output=True, text=True,
                               timeout=600)
            assert r.returncode == 0, f"{code}\n{r.stderr[-3000:]}"
            said = [shapes(line.split("#", 1)[1]) for line in code.splitlines()
                    if line.startswith("print(") and "#" in line]
            printed = [shapes(line) for line in r.stdout.splitlines()]
            assert len(said) == len(printed), (said, r.stdout)
            for want, got in zip(said, printed):
                assert want == got[-len(want):] if want else True, f"comment says {want}, printed {got}"

        # the engine guide's Python that needs no engine: the sun-free panorama, the dome as a full sphere
        from model.exr import read_exr

        snippets = [c for c in blocks(ROOT / "docs/engines.md", "python") if "bpy" not in c]
        assert len(snippets) == 2, snippets
        for code in snippets:
            code = code.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
            r = subprocess.run([sys.executable, "-"], input=code, cwd=work, env=env, capture_output=True, text=True,
                               timeout=600)
            assert r.returncode == 0, f"{code}\n{r.stderr[-3000:]}"
        assert read_exr(work / "world.exr").shape == (64, 128, 3)
        nosun = read_exr(work / "local_170_143_nosun.exr")
        with_sun = read_exr(work / "out" / "sunny_street" / "local_170_143.exr")
        assert nosun.max() < 0.01 * with_sun.max(), (nosun.max(), with_sun.max())  # the sun left the panorama
