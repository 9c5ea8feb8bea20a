"""The checkpoint format of SPEC §6: save_checkpoint, load_checkpoint, and loading files into the facade."""

from __future__ import annotations

import io
import os
import pickle

import numpy as np
import pytest
import torch

from model.checkpoint import FORMAT, FORMAT_VERSION, file_sha256, load_checkpoint, save_checkpoint
from model.errors import CheckpointError

NETWORK_NAMES = ["sky_encoder", "sun_encoder", "local_encoder", "sky_decoder", "sun_decoder", "silhouette_decoder",
                 "appearance_renderer", "backbone", "visibility_head", "sky_code_head", "sun_code_head",
                 "sun_position_head", "local_feature", "local_code_head"]
"""SPEC §6: state_dicts by the names of `python -m model info`."""


def _toy(path, **over):
    """A small valid checkpoint (no networks needed)."""
    sd = {"net_a": {"w": torch.arange(6.0).view(2, 3), "b": torch.zeros(2)}, "net_b": {"w": torch.ones(1)}}
    args = {"config": {"preset": "toy", "width": 0.125, "n_res": [1, 1]}, "state_dicts": sd,
            "meta": {"data_seeds": [0, 100], "steps": 7, "metrics": {"mae": 0.25}, "note": None}}
    args.update(over)
    save_checkpoint(path, **args)
    return args


def _raw(path, obj):
    torch.save(obj, path)
    return path


def _valid_obj():
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "config": {"preset": "toy"},
            "state_dicts": {"net_a": {"w": torch.zeros(1)}}, "meta": {}}


class TestSaveCheckpoint:
    def test_smoke(self, tmp_path):
        _toy(tmp_path / "c.pt")
        assert (tmp_path / "c.pt").is_file()

    def test_convention_format(self, tmp_path):
        """A dict with format, format_version, config, state_dicts, meta that weights_only torch.load reads."""
        args = _toy(tmp_path / "c.pt")
        obj = torch.load(tmp_path / "c.pt", weights_only=True)
        assert set(obj) == {"format", "format_version", "config", "state_dicts", "meta"}
        assert obj["format"] == "urbanlight-checkpoint" and obj["format_version"] == FORMAT_VERSION == 1
        assert obj["config"] == args["config"] and obj["meta"] == args["meta"]
        assert torch.equal(obj["state_dicts"]["net_a"]["w"], args["state_dicts"]["net_a"]["w"])

    def test_atomic_no_tmp_left(self, tmp_path):
        _toy(tmp_path / "sub" / "c.pt")
        assert [p.name for p in (tmp_path / "sub").iterdir()] == ["c.pt"]

    def test_overwrite(self, tmp_path):
        _toy(tmp_path / "c.pt")
        _toy(tmp_path / "c.pt", meta={"steps": 8})
        assert load_checkpoint(tmp_path / "c.pt")["meta"] == {"steps": 8}

    def test_tensors_detached_contiguous_cpu(self, tmp_path):
        w = torch.randn(4, 3, requires_grad=True)
        save_checkpoint(tmp_path / "c.pt", {}, {"n": {"w": w.t()}}, {})
        t = torch.load(tmp_path / "c.pt", weights_only=True)["state_dicts"]["n"]["w"]
        assert not t.requires_grad and t.is_contiguous() and torch.equal(t, w.detach().t())

    @pytest.mark.parametrize("bad", [np.float32(0.5), np.float64(0.5), np.int64(3), np.arange(3), object(),
                                     os.path.join])
    @pytest.mark.parametrize("field", ["config", "meta"])
    def test_exception_not_plain(self, tmp_path, field, bad):
        """Values that weights_only loading would refuse are rejected at save time, naming the key."""
        with pytest.raises(TypeError, match=r"metrics.*mae"):
            _toy(tmp_path / "c.pt", **{field: {"metrics": {"mae": bad}}})
        assert not (tmp_path / "c.pt").exists()


class TestLoadCheckpoint:
    def test_smoke(self, tmp_path):
        args = _toy(tmp_path / "c.pt")
        obj = load_checkpoint(tmp_path / "c.pt")
        assert obj["config"] == args["config"] and obj["meta"] == args["meta"]
        for k, sd in args["state_dicts"].items():
            assert obj["state_dicts"][k].keys() == sd.keys()
            assert all(torch.equal(obj["state_dicts"][k][n], sd[n]) for n in sd)

    def test_required(self, tmp_path):
        _toy(tmp_path / "c.pt")
        load_checkpoint(tmp_path / "c.pt", required=("net_a", "net_b"))
        with pytest.raises(CheckpointError, match="net_c"):
            load_checkpoint(tmp_path / "c.pt", required=("net_a", "net_c"))

    def test_exception_missing_file(self, tmp_path):
        with pytest.raises(CheckpointError, match="no such"):
            load_checkpoint(tmp_path / "nope.pt")
        with pytest.raises(CheckpointError, match="no such"):
            load_checkpoint(tmp_path)  # a directory

    @pytest.mark.parametrize("n", [0, 1, 100, 10_000])
    def test_exception_random_bytes(self, tmp_path, n):
        (tmp_path / "c.pt").write_bytes(np.random.default_rng(n).bytes(n))
        with pytest.raises(CheckpointError, match="c.pt"):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("frac", [0.1, 0.5, 0.9, 0.999])
    def test_exception_truncated(self, tmp_path, frac):
        _toy(tmp_path / "c.pt")
        data = (tmp_path / "c.pt").read_bytes()
        (tmp_path / "t.pt").write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(CheckpointError, match="t.pt"):
            load_checkpoint(tmp_path / "t.pt")

    def test_exception_flipped_bytes(self, tmp_path):
        _toy(tmp_path / "c.pt")
        data = bytearray((tmp_path / "c.pt").read_bytes())
        data[:64] = bytes(64)
        (tmp_path / "c.pt").write_bytes(bytes(data))
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / "c.pt")

    def test_exception_pickled_object(self, tmp_path):
        """Arbitrary pickled objects are never unpickled (weights_only)."""
        obj = _valid_obj()
        obj["meta"] = {"evil": io.BytesIO(b"x")}
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="not a readable"):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.filterwarnings("ignore:Detected pickle protocol")
    def test_exception_plain_pickle(self, tmp_path):
        (tmp_path / "c.pt").write_bytes(pickle.dumps(_valid_obj()))
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("fmt", [None, "", "urbanlight", "urbanlight-checkpoint ", 1])
    def test_exception_wrong_format(self, tmp_path, fmt):
        obj = _valid_obj()
        if fmt is None:
            del obj["format"]
        else:
            obj["format"] = fmt
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="format"):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("obj", [[1, 2, 3], torch.zeros(3), "urbanlight-checkpoint", {"state_dict": {}}])
    def test_exception_not_a_dict(self, tmp_path, obj):
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="not an urbanlight checkpoint"):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("version", [None, 0, 2, "1"])
    def test_exception_wrong_version(self, tmp_path, version):
        obj = _valid_obj()
        obj["format_version"] = version
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="format_version"):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("field", ["config", "state_dicts", "meta"])
    @pytest.mark.parametrize("how", ["missing", "list", "none"])
    def test_exception_missing_field(self, tmp_path, field, how):
        obj = _valid_obj()
        if how == "missing":
            del obj[field]
        else:
            obj[field] = [] if how == "list" else None
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match=field):
            load_checkpoint(tmp_path / "c.pt")

    @pytest.mark.parametrize("sd", [None, [1, 2], torch.zeros(2), {"w": [1.0]}, {"w": "x"}])
    def test_exception_state_dict_not_tensors(self, tmp_path, sd):
        obj = _valid_obj()
        obj["state_dicts"]["net_a"] = sd
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="net_a"):
            load_checkpoint(tmp_path / "c.pt")


class TestFileSha256:
    def test_smoke(self, tmp_path):
        (tmp_path / "f").write_bytes(b"abc")
        assert file_sha256(tmp_path / "f") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"

    def test_large(self, tmp_path):
        import hashlib

        data = np.random.default_rng(0).bytes(3 << 20)
        (tmp_path / "f").write_bytes(data)
        assert file_sha256(tmp_path / "f") == hashlib.sha256(data).hexdigest()


class TestModelCheckpoint:
    """A real model's checkpoint: the facade's save/load on top of the format."""

    def test_smoke(self, tiny_checkpoint):
        obj = torch.load(tiny_checkpoint, weights_only=True)  # directly, as SPEC §6 promises
        assert obj["format"] == FORMAT and obj["format_version"] == FORMAT_VERSION

    def test_convention_contents(self, tiny_checkpoint):
        obj = load_checkpoint(tiny_checkpoint, required=tuple(NETWORK_NAMES))
        assert sorted(obj["state_dicts"]) == sorted(NETWORK_NAMES)
        assert obj["config"]["name"] == "tiny"
        assert obj["meta"]["data_seeds"] == [0, 10] and "version" in obj["meta"]

        def plain(x):
            if isinstance(x, dict):
                return all(isinstance(k, str) and plain(v) for k, v in x.items())
            if isinstance(x, (list, tuple)):
                return all(plain(v) for v in x)
            return isinstance(x, (str, int, float, bool, type(None)))

        assert plain(obj["config"]) and plain(obj["meta"])

    def test_round_trip_weights(self, tiny_model, tiny_checkpoint):
        from model.facade import LightingModel

        m = LightingModel.load(tiny_checkpoint)
        a, b = tiny_model.state_dicts(), m.state_dicts()
        assert a.keys() == b.keys()
        for name in a:
            assert a[name].keys() == b[name].keys(), name
            assert all(torch.equal(a[name][k], b[name][k]) for k in a[name]), name
        assert m.preset == "tiny" and m.sha256 == file_sha256(tiny_checkpoint)
        assert m.meta["name"] == "urbanlight-tiny-test"

    def test_exception_corrupt(self, tmp_path, tiny_checkpoint):
        from model.facade import LightingModel

        data = tiny_checkpoint.read_bytes()
        (tmp_path / "t.pt").write_bytes(data[: len(data) // 3])
        (tmp_path / "r.pt").write_bytes(np.random.default_rng(1).bytes(5000))
        for p in ("t.pt", "r.pt"):
            with pytest.raises(CheckpointError, match=p):
                LightingModel.load(tmp_path / p)

    def test_exception_missing_file(self, tmp_path):
        from model.facade import LightingModel

        with pytest.raises(CheckpointError, match="no such"):
            LightingModel.load(tmp_path / "missing.pt")

    def test_exception_other_preset(self, tmp_path, tiny_checkpoint):
        """Config says `small`, weights are `tiny`'s: refused, naming a network and the preset."""
        from model.facade import LightingModel

        obj = torch.load(tiny_checkpoint, weights_only=True)
        small = LightingModel.build("small", seed=0)
        obj["config"] = torch.load(_save(small, tmp_path / "small.pt"), weights_only=True)["config"]
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match=r"(?s)'sky_encoder'.*'small'"):
            LightingModel.load(tmp_path / "c.pt")

    def test_exception_other_preset_one_network(self, tmp_path, tiny_checkpoint):
        """One network's weights from the `small` preset inside a `tiny` checkpoint."""
        from model.facade import LightingModel

        obj = torch.load(tiny_checkpoint, weights_only=True)
        small = LightingModel.build("small", seed=0)
        obj["state_dicts"]["sun_decoder"] = small.state_dicts()["sun_decoder"]
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match=r"(?s)'sun_decoder'.*tiny"):
            LightingModel.load(tmp_path / "c.pt")

    def test_exception_renamed_keys(self, tmp_path, tiny_checkpoint):
        from model.facade import LightingModel

        obj = torch.load(tiny_checkpoint, weights_only=True)
        obj["state_dicts"]["backbone"] = {"module." + k: v for k, v in obj["state_dicts"]["backbone"].items()}
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="backbone"):
            LightingModel.load(tmp_path / "c.pt")

    def test_exception_bad_config(self, tmp_path, tiny_checkpoint):
        from model.facade import LightingModel

        obj = torch.load(tiny_checkpoint, weights_only=True)
        obj["config"] = {"name": "tiny", "estimator": {"width": -1}}
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match="config"):
            LightingModel.load(tmp_path / "c.pt")

    @pytest.mark.parametrize("name", ["backbone", "sky_decoder", "local_code_head"])
    def test_exception_missing_state_dict(self, tmp_path, tiny_checkpoint, name):
        """A checkpoint lacking one network must be refused, not served with that network's random init."""
        from model.facade import LightingModel

        obj = torch.load(tiny_checkpoint, weights_only=True)
        del obj["state_dicts"][name]
        _raw(tmp_path / "c.pt", obj)
        with pytest.raises(CheckpointError, match=name):
            LightingModel.load(tmp_path / "c.pt")


def _save(model, path):
    model.save(path)
    return path
