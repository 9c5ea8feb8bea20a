"""The `urbanlight` command line: help, estimate (in-process and --url), shards, resume, render, info, serve, errors."""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.exr import read_exr
from service import cli
from service.cli import main

ROOT = Path(__file__).resolve().parents[2]
RW = ["--random-weights"]
PIXELS = ["--pixels", "10,20", "100.5,80"]
FILES = {"sky_dome.exr", "local_10_20.exr", "local_100.5_80.exr", "sh.json", "sun.json", "visibility.png",
         "preview.png", "manifest.json"}


def _env():
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TestHelp:
    @pytest.mark.parametrize("cmd", [[], ["serve"], ["estimate"], ["render"], ["info"]])
    def test_help_everywhere(self, cmd, capsys):
        assert main([*cmd, "--help"]) == 0
        out = capsys.readouterr().out
        assert "usage: urbanlight" in out and "exit codes" in out

    def test_entry_point_and_light_import(self):
        scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
        assert scripts["urbanlight"] == "service.cli:main"
        code = "import sys, service.cli; assert 'torch' not in sys.modules; sys.exit(service.cli.main(['--help']))"
        p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                           timeout=120, check=False)
        assert p.returncode == 0, p.stderr
        assert "estimate" in p.stdout and "render" in p.stdout

    def test_no_command_is_a_usage_error(self, capsys):
        assert main([]) == 2
        assert "usage" in capsys.readouterr().err


class TestHelpers:
    def test_parse_shard(self):
        assert cli.parse_shard("0/4") == (0, 4) and cli.parse_shard("3/4") == (3, 4)
        for bad in ("4/4", "1/0", "-1/2", "a/b", "1"):
            with pytest.raises(argparse.ArgumentTypeError):
                cli.parse_shard(bad)

    def test_shards_partition_the_photos(self):
        items = list(range(11))
        parts = [cli.shard_items(items, (k, 3)) for k in range(3)]
        assert sorted(itertools.chain(*parts)) == items and all(parts)

    def test_output_names_are_unique(self):
        names = cli.output_names([Path("x/a.jpg"), Path("x/a.png"), Path("y/a.png"), Path("x/b c.png"),
                                  Path(".hidden.png")])
        assert len(set(names)) == 5 and names[3] == "b_c" and not names[4].startswith(".")

    def test_num_name(self):
        assert [cli.num_name(v) for v in (10.0, 10.5, -0.5, 3.25)] == ["10", "10.5", "-0.5", "3.25"]


@pytest.fixture(scope="module")
def out_inproc(tmp_path_factory):
    return tmp_path_factory.mktemp("out")


class TestEstimate:
    def test_shards_resume_and_a_bad_photo(self, photos, out_inproc, capsys):
        out = out_inproc
        # shard 0/2 of the sorted [a.png, b.png, d_bad.jpg]: a and the unreadable d_bad.jpg -> exit 1 naming it
        assert main(["estimate", str(photos), *PIXELS, "--out", str(out), "--shard", "0/2", *RW]) == 1
        err = capsys.readouterr().err
        assert "d_bad.jpg" in err and "not a recognised image format" in err and "1 done" in err and "1 failed" in err
        assert sorted(p.name for p in out.iterdir()) == ["a"]
        # shard 1/2: b
        assert main(["estimate", str(photos), *PIXELS, "--out", str(out), "--shard", "1/2", *RW]) == 0
        assert sorted(p.name for p in out.iterdir()) == ["a", "b"]
        for name in ("a", "b"):
            assert {p.name for p in (out / name).iterdir()} == FILES
        # resume: complete photos are skipped, an interrupted one (no manifest) is redone
        mtime = (out / "a" / "sky_dome.exr").stat().st_mtime_ns
        (out / "b" / "manifest.json").unlink()
        assert main(["estimate", str(photos / "a.png"), str(photos / "b.png"), *PIXELS, "--out", str(out), *RW]) == 0
        assert "1 done, 1 already complete, 0 failed" in capsys.readouterr().err
        assert (out / "a" / "sky_dome.exr").stat().st_mtime_ns == mtime
        assert not list(out.glob(".*partial*"))
        # other points are other work: not skipped
        assert not cli.is_complete(out / "a", {**json.loads((out / "a" / "manifest.json").read_text())["key"],
                                               "pixels": [[1.0, 2.0]]})

    def test_files(self, out_inproc):
        d = out_inproc / "a"
        assert read_exr(d / "sky_dome.exr").shape == (32, 128, 3)
        pano = read_exr(d / "local_100.5_80.exr")
        assert pano.shape == (64, 128, 3) and pano.dtype == np.float32 and np.isfinite(pano).all()
        sh = json.loads((d / "sh.json").read_text())
        assert [(p["x"], p["y"]) for p in sh["pixels"]] == [(10, 20), (100.5, 80)]
        assert np.asarray(sh["pixels"][0]["coefficients"]).shape == (9, 3) and len(sh["pixels"][0]["threejs"]) == 27
        sun = json.loads((d / "sun.json").read_text())
        assert len(sun["global"]["sky_code"]) == 16 and "sky_dome_exr" not in sun["global"]
        assert sun["pixels"][1]["visibility_class"] in {"lit", "shadowed", "uncertain"}
        assert "no_sun_probability" in sun["global"] and sun["model"]["random_weights"] is True
        with Image.open(d / "visibility.png") as im:
            assert im.size == (320, 240) and im.mode == "L"
        with Image.open(d / "preview.png") as im:
            assert im.width >= 512 and im.height > 240

    def test_url_gives_the_same_files(self, photos, out_inproc, server_url, tmp_path, capsys):
        assert main(["estimate", str(photos / "a.png"), *PIXELS, "--out", str(tmp_path), "--url", server_url]) == 0
        assert {p.name for p in (tmp_path / "a").iterdir()} == FILES
        for f in ("sky_dome.exr", "local_10_20.exr"):
            np.testing.assert_allclose(read_exr(tmp_path / "a" / f), read_exr(out_inproc / "a" / f),
                                       rtol=1e-4, atol=1e-4)
        a = json.loads((tmp_path / "a" / "sun.json").read_text())["global"]
        b = json.loads((out_inproc / "a" / "sun.json").read_text())["global"]
        np.testing.assert_allclose(a["sky_code"], b["sky_code"], atol=1e-5)

    def test_point_outside_the_photo(self, photos, tmp_path, capsys):
        assert main(["estimate", str(photos / "a.png"), "--pixels", "320,5", "--out", str(tmp_path), *RW]) == 1
        err = capsys.readouterr().err
        assert "pixels[0] = [320, 5]: outside the 320x240 image" in err


class TestRender:
    def test_render_in_process(self, out_inproc, tmp_path, capsys):
        assert main(["render", "--codes", str(out_inproc / "a"), "--sun", "-90,10", "--out", str(tmp_path), *RW]) == 0
        names = {p.name for p in tmp_path.iterdir()}
        assert names == {"sky_dome.exr", "local_10_20.exr", "local_100.5_80.exr", "sh.json", "sun.json",
                         "preview.png"}
        s = json.loads((tmp_path / "sun.json").read_text())
        assert s["sun"]["azimuth_deg"] == pytest.approx(-90) and s["sun"]["elevation_deg"] == pytest.approx(10)
        assert read_exr(tmp_path / "local_10_20.exr").shape == (64, 128, 3)

    def test_render_sun_irradiance(self, out_inproc, tmp_path, capsys):
        """--sun-irradiance sets the decoded sun's brightness (sun.json's sun_light integrates P_sun - P_sky)."""
        codes = str(out_inproc / "a" / "sun.json")
        assert main(["render", "--codes", codes, "--sun", "30,40", "--sun-irradiance", "3000", "--out",
                     str(tmp_path / "e"), *RW]) == 0
        light = json.loads((tmp_path / "e" / "sun.json").read_text())["sun_light"]["irradiance_rgb"]
        assert 2900 < sum(light) / 3 <= 3000.01
        assert main(["render", "--codes", codes, "--sun", "30,40", "--sun-irradiance=-1", "--out", str(tmp_path),
                     *RW]) == 2
        assert "sun_irradiance" in capsys.readouterr().err

    def test_render_url_no_sun_and_datetime(self, out_inproc, server_url, tmp_path):
        codes = str(out_inproc / "a" / "sun.json")
        assert main(["render", "--codes", codes, "--no-sun", "--out", str(tmp_path / "n"), "--url", server_url]) == 0
        assert json.loads((tmp_path / "n" / "sun.json").read_text())["sun"] is None
        assert main(["render", "--codes", codes, "--datetime", "2024-06-21T12:00:00+02:00", "--lat", "48.85",
                     "--lon", "2.35", "--heading", "180", "--out", str(tmp_path / "d"), "--url", server_url]) == 0
        s = json.loads((tmp_path / "d" / "sun.json").read_text())["sun"]
        assert s["source"] == "datetime" and s["elevation_deg"] > 50

    def test_render_errors(self, out_inproc, tmp_path, capsys):
        codes = str(out_inproc / "a" / "sun.json")
        assert main(["render", "--codes", codes, "--datetime", "2024-06-21T12:00+02:00", "--out", str(tmp_path)]) == 2
        assert "--lat --lon --heading" in capsys.readouterr().err
        bad = tmp_path / "bad.json"
        bad.write_text('{"hello": 1}')
        assert main(["render", "--codes", str(bad), "--sun", "0,30", "--out", str(tmp_path)]) == 2
        assert "no lighting codes" in capsys.readouterr().err
        assert main(["render", "--codes", codes, "--sun", "0,120", "--out", str(tmp_path), *RW]) == 2
        assert "elevation_deg" in capsys.readouterr().err
        assert main(["render", "--codes", codes, "--out", str(tmp_path)]) == 2  # no sun option


class TestInfo:
    def test_info_in_process_and_url(self, server_url, capsys):
        assert main(["info", *RW]) == 0
        local = json.loads(capsys.readouterr().out)
        assert local["model"]["preset"] == "tiny" and local["parameters"] > 0 and local["qualities"] == ["fast", "balanced", "best"]
        assert main(["info", "--url", server_url]) == 0
        remote = json.loads(capsys.readouterr().out)
        assert remote["parameters"] == local["parameters"] and remote["card"]["config"] == local["card"]["config"]

    def test_info_reports_the_service_limits(self, monkeypatch, capsys):
        """In-process, info reports the limits `urbanlight serve` would enforce, not the in-process ones."""
        from service.settings import Settings

        monkeypatch.setenv("URBANLIGHT_MAX_PIXELS_PER_REQUEST", "77")
        assert main(["info", *RW]) == 0
        limits = json.loads(capsys.readouterr().out)["limits"]
        assert limits["max_pixels_per_request"] == 77
        monkeypatch.delenv("URBANLIGHT_MAX_PIXELS_PER_REQUEST")
        assert main(["info", *RW]) == 0
        limits = json.loads(capsys.readouterr().out)["limits"]
        assert limits["max_pixels_per_request"] == Settings().max_pixels_per_request
        assert limits["queue_size"] == Settings().queue_size


class TestErrors:
    def test_bad_arguments_exit_2(self, photos, tmp_path, capsys):
        cases = [
            (["estimate", str(tmp_path / "missing.jpg"), "--out", str(tmp_path)], "no such file or folder"),
            (["estimate", str(photos), "--out", str(tmp_path), "--shard", "2/2"], "0 <= K < N"),
            (["estimate", str(photos), "--out", str(tmp_path), "--pixels", "1,a"], "expected two numbers"),
            (["estimate", str(photos), "--out", str(tmp_path), "--quality", "nope", *RW], "offers ['fast', 'balanced', 'best']"),
            (["estimate", str(photos), "--out", str(tmp_path), "--url", "http://x", *RW], "--random-weights"),
            (["estimate", str(tmp_path), "--out", str(tmp_path / "o")], "no photos"),
            (["estimate", str(photos)], "--out"),
        ]
        for argv, msg in cases:
            assert main(argv) == 2, argv
            assert msg in capsys.readouterr().err, argv

    def test_unavailable_exit_3(self, photos, tmp_path, capsys):
        port = _free_port()
        argv = ["estimate", str(photos / "a.png"), "--out", str(tmp_path), "--url", f"http://127.0.0.1:{port}",
                "--retries", "0"]
        assert main(argv) == 3
        assert f"cannot reach the urbanlight service at http://127.0.0.1:{port}" in capsys.readouterr().err
        assert main(["info", "--weights", str(tmp_path / "none.pt")]) == 3
        err = capsys.readouterr().err
        assert "no such checkpoint file" in err and "--random-weights" in err


class TestServe:
    def test_serve_runs_one_worker(self, monkeypatch):
        import uvicorn

        seen = {}
        monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(app=app, **kw))
        assert main(["serve", "--random-weights", "--port", "8123", "--host", "0.0.0.0"]) == 0
        assert seen["port"] == 8123 and seen["host"] == "0.0.0.0" and seen["workers"] == 1
        assert seen["app"].state.settings.random_weights is True

    def test_serve_without_weights_exit_3(self, tmp_path, capsys):
        assert main(["serve", "--weights", str(tmp_path / "none.pt")]) == 3
        assert "no such checkpoint file" in capsys.readouterr().err
