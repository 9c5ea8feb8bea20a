"""Nothing the server says names a path of its machine, its user or its hardware (issue 27).

The shipped cards (model/weights/*.json) and every answer of ``GET /v1/model`` -- for the shipped weights, for a
checkpoint whose meta is full of machine details, and with an extra quality configured by absolute path -- are
scanned for absolute paths, home folders, the user's name in a path, this machine's host name and CPU model.
"""

from __future__ import annotations

import getpass
import json
import re
import socket
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from model import LightingModel
from model.redact import redact_meta, redact_text, relative_name
from service.main import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
ABSOLUTE = re.compile(r"(?:^|[\s\"'=(,\[])(?:~|[A-Za-z]:)?[/\\](?!v1/|static/|healthz|docs)[\w.-]+[/\\]")
"""An absolute path (two parts or more) starting a string or a word; API routes are not paths."""


def strings(obj):
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield str(k)
            yield from strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from strings(v)


def cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def leaks(obj, this_machine: bool = True) -> list[str]:
    """The strings of ``obj`` that locate or identify a machine."""
    home = str(Path.home())
    words = [home] + ([w for w in (socket.gethostname(), cpu_model()) if w and len(w) >= 6] if this_machine else [])
    out = []
    for s in strings(obj):
        if ABSOLUTE.search(s) or any(w in s for w in words) or re.search(r"/home/|/root\b|/Users/", s):
            out.append(s[:160])
    return out


@pytest.mark.parametrize("card", sorted((ROOT / "model" / "weights").glob("*.json")), ids=lambda p: p.name)
def test_shipped_cards_hold_relative_names_only(card):
    j = json.loads(card.read_text())
    assert "machine" not in j
    assert leaks(j, this_machine=False) == []


def test_the_scan_finds_what_it_looks_for():
    """The scan itself: every kind of leak is found (a scan that finds nothing would pass any card)."""
    for bad in ["/root/.cache/urbanlight/data/train_s10", "see /home/ann/x.pt", "C:\\Users\\ann\\w.pt",
                "~/.cache/urbanlight/runs/a", str(Path.home() / "w.pt"), "--weights /tmp/x/model.pt"]:
        assert leaks({"k": bad}), bad
    for ok in ["/v1/model", "see /static/app.js", "km/s", "1/2", "ln(1+16H)/ln(17)", "data/train_s10"]:
        assert not leaks({"k": ok}), ok


@pytest.mark.parametrize("text, want", [
    ("/root/.cache/urbanlight/data/train_s10", "data/train_s10"),
    ("/home/ann/.cache/urbanlight/data/train/.packed/trunk_1/fused.npy", "data/train/.packed/trunk_1/fused.npy"),
    ("python -m model.eval --weights /root/.cache/urbanlight/runs/s12/model.pt --out x",
     "python -m model.eval --weights runs/s12/model.pt --out x"),
    ("/opt/models/other/w.pt", "w.pt"),
    ("C:\\Users\\ann\\w.pt", "w.pt"),
    ("~/.cache/urbanlight/eval/v11.json", "eval/v11.json"),
    (str(ROOT / "model" / "weights" / "urbanlight-small.pt"), "model/weights/urbanlight-small.pt"),
    ("/home/ann", "~"),
    ("GET /v1/model and /static/app.js", "GET /v1/model and /static/app.js"),
    ("x_net = (x + 0.5 - offset_x) * scale_x; T = ln(1+16H)/ln(17); 3 km/s; 1/2", None),
])
def test_redaction_rule(text, want):
    assert redact_text(text) == (text if want is None else want)


def test_relative_name_of_urbanlight_home(monkeypatch, tmp_path):
    monkeypatch.setenv("URBANLIGHT_HOME", str(tmp_path / "uh"))
    assert relative_name(str(tmp_path / "uh" / "runs" / "a" / "model.pt")) == "runs/a/model.pt"


def test_redact_meta_drops_machine_keys_at_the_top_only():
    meta = {"machine": "Intel Xeon", "cpu": "x", "study": {"machine": "AMD EPYC, 2 cores; how it was measured"},
            "stages": [{"dir": "/home/bob/d/e"}]}
    assert redact_meta(meta) == {"study": {"machine": "AMD EPYC, 2 cores; how it was measured"},
                                 "stages": [{"dir": "e"}]}


def test_shipped_weights_card_served_clean():
    """GET /v1/model over the shipped weights (their meta holds training-machine paths and its CPU)."""
    with TestClient(create_app(Settings())) as c:
        j = c.get("/v1/model").json()
    assert j["card"]["meta"]["stages"], "the card lost its stages"
    assert "machine" not in j["card"]["meta"]
    assert leaks(j) == []
    dirs = [st["data"]["dir"] for st in j["card"]["meta"]["stages"].values() if (st.get("data") or {}).get("dir")]
    assert dirs and all(d.startswith("data/") for d in dirs), dirs


@pytest.fixture(scope="module")
def leaky_app(tmp_path_factory):
    """A checkpoint whose meta names folders, the user and the CPU; an extra quality configured by absolute path."""
    d = tmp_path_factory.mktemp("where") / "deep" / "folder"
    d.mkdir(parents=True)
    ck = d / "leaky.pt"
    home = Path.home()
    meta = {"name": "leaky", "machine": cpu_model() or "Some CPU 9000", "hostname": socket.gethostname(),
            "user": getpass.getuser(), "started_from": str(home / "runs" / "x" / "model.pt"),
            "stages": {"s": {"data": {"dir": str(home / ".cache" / "urbanlight" / "data" / "train")},
                             "trunk_cache": "/root/.cache/urbanlight/data/train/.packed/t.npy",
                             "note": f"ran on {socket.gethostname()} from {d}/run.log; win C:\\Users\\me\\x.txt"}}}
    LightingModel.build("tiny", seed=0).save(ck, meta)
    extra = d / "other-model.pt"
    LightingModel.build("tiny", seed=1).save(extra, {"name": "other"})
    s = Settings(weights=ck, extra_qualities={"mine": str(extra)})
    with TestClient(create_app(s)) as c:
        yield c, d


def test_leaky_meta_is_redacted_when_served(leaky_app):
    c, folder = leaky_app
    j = c.get("/v1/model").json()
    assert leaks(j) == [], leaks(j)
    assert str(folder) not in json.dumps(j)
    meta = j["card"]["meta"]
    assert not {"machine", "hostname", "user"} & set(meta)
    assert meta["stages"]["s"]["data"]["dir"] == "data/train"
    assert meta["stages"]["s"]["trunk_cache"] == "data/train/.packed/t.npy"
    assert meta["started_from"] == "model.pt"


def test_extra_quality_is_named_not_located(leaky_app):
    c, folder = leaky_app
    mode = next(m for m in c.get("/v1/model").json()["modes"] if m["name"] == "mine")
    assert mode["source"] == "other-model.pt" and "other-model.pt" in mode["description"]
    assert "/" not in mode["source"] + mode["description"]
    r = c.post("/v1/estimate", files={"image": ("p.png", _png(), "image/png")}, data={"quality": "mine"})
    assert r.status_code == 200 and leaks(r.json()) == []


def test_errors_name_no_path(leaky_app):
    """Error answers quote at most a short excerpt of what the client sent, and nothing of the server's files."""
    c, folder = leaky_app
    for r in (c.get("/static/" + "../" * 8 + "etc/passwd"), c.get("/static/%2e%2e/%2e%2e/main.py"),
              c.post("/v1/estimate", data={"quality": "x"})):
        assert 400 <= r.status_code < 500 and leaks(r.json()) == [], r.text
    r = c.post("/v1/render", json={"sky_code": [0.0] * 16, "sun_code": [0.0] * 45, "sun": None,
                                   "quality": str(folder / ("x" * 300))})
    assert r.status_code == 422 and len(r.text) < 600 and str(folder / "x") not in r.text, r.text


def _png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (40, 30), (100, 120, 140)).save(buf, "PNG")
    return buf.getvalue()


def test_export_writes_redacted_card_and_meta(tmp_path):
    """``python -m model.train export``: the card and the exported file's meta hold relative names only and no
    machine key; the run's own model.pt is left as it was (its records stay usable on the machine)."""
    import torch

    from model.train.cli import main as train_main

    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    home = Path.home()
    meta = {"name": "urbanlight-tiny", "preset": "tiny", "machine": "Some CPU 9000",
            "stages": {"stage2": {"steps": 2, "data": {"dir": str(home / ".cache" / "urbanlight" / "data" / "t")},
                                  "trunk_cache": f"{tmp_path}/cache/trunk_1/fused.npy"}}}
    LightingModel.build("tiny", seed=0).save(run / "model.pt", meta)
    out = tmp_path / "w" / "urbanlight-x.pt"
    out.parent.mkdir()
    assert train_main(["export", "--run", str(run), "--out", str(out)]) == 0
    card = json.loads(out.with_suffix(".json").read_text())
    exported = torch.load(out, weights_only=True)["meta"]
    for obj in (card, exported):
        assert "machine" not in obj and leaks(obj, this_machine=False) == [], leaks(obj, this_machine=False)
        assert obj["stages"]["stage2"]["data"]["dir"] == "data/t"
        assert obj["stages"]["stage2"]["trunk_cache"] == "fused.npy"
    assert card["data_seeds"]["stage2"]["dir"] == "data/t" and card["stages"]["stage2"]["steps"] == 2
    assert LightingModel.load(run / "model.pt").meta["machine"] == "Some CPU 9000"
