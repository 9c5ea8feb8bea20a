"""OpenEXR and mask-PNG helpers (SPEC §2.2: float32 R, G, B, ZIP, linear, unclamped; masks 8-bit 0/255)."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from model.exr import HALF_MAX, exr_bytes, exr_from_bytes, read_exr, read_mask_png, write_exr, write_mask_png


def _hdr(h=32, w=128, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.lognormal(0.0, 3.0, (h, w, 3)).astype(np.float32)
    a[3, 5] = [2.15e4, 1e5, 3.3e7]  # a sun splat far beyond H_max and half's range
    a[0, 0] = [0.0, 1e-30, -2.5]  # zero, a float32 denormal-ish tiny value, a negative value
    return a


class TestWriteReadExr:
    def test_smoke(self, tmp_path):
        a = _hdr()
        write_exr(tmp_path / "a.exr", a)
        b = read_exr(tmp_path / "a.exr")
        assert b.shape == (32, 128, 3) and b.dtype == np.float32

    @pytest.mark.parametrize("shape", [(1, 1, 3), (32, 128, 3), (64, 128, 3), (7, 3, 3)])
    def test_cardinality(self, tmp_path, shape):
        write_exr(tmp_path / "a.exr", np.ones(shape, np.float32))
        assert read_exr(tmp_path / "a.exr").shape == shape

    @pytest.mark.parametrize("shape", [(32, 128), (32, 128, 4), (3, 32, 128), (32, 128, 1)])
    def test_exception(self, tmp_path, shape):
        with pytest.raises(ValueError, match="H, W, 3"):
            write_exr(tmp_path / "a.exr", np.zeros(shape, np.float32))

    def test_float32_round_trip_exact(self, tmp_path):
        a = _hdr(64, 128)
        write_exr(tmp_path / "a.exr", a)
        b = read_exr(tmp_path / "a.exr")
        assert np.array_equal(a, b)  # bit-exact, unclamped (3.3e7 survives), negatives kept

    def test_float64_input_becomes_float32(self, tmp_path):
        a = _hdr().astype(np.float64) * 1.0000001
        write_exr(tmp_path / "a.exr", a)
        assert np.array_equal(read_exr(tmp_path / "a.exr"), a.astype(np.float32))

    def test_convention_file_layout(self, tmp_path):
        """R, G, B float32 channels with ZIP compression (what outside tools read)."""
        write_exr(tmp_path / "a.exr", _hdr())
        with OpenEXR.File(str(tmp_path / "a.exr"), separate_channels=True) as f:
            ch = f.channels()
            assert set(ch) == {"R", "G", "B"}
            assert all(np.asarray(ch[c].pixels).dtype == np.float32 for c in "RGB")
            assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
        a = _hdr()
        with OpenEXR.File(str(tmp_path / "a.exr"), separate_channels=True) as f:
            assert np.array_equal(np.asarray(f.channels()["G"].pixels), a[..., 1])

    def test_half_clamps_at_65504(self, tmp_path):
        a = _hdr()
        write_exr(tmp_path / "h.exr", a, half=True)
        with OpenEXR.File(str(tmp_path / "h.exr"), separate_channels=True) as f:
            assert np.asarray(f.channels()["R"].pixels).dtype == np.float16
        b = read_exr(tmp_path / "h.exr")
        assert b.dtype == np.float32 and np.isfinite(b).all()
        assert b.max() == HALF_MAX == 65504.0
        np.testing.assert_array_equal(b[3, 5], [21504.0, 65504.0, 65504.0])  # 2.15e4 rounds to half's 21504
        small = np.abs(a) < 6e4
        np.testing.assert_allclose(b[small], a[small], rtol=1e-3, atol=1e-4)
        neg = np.full((1, 1, 3), -1e6, np.float32)
        write_exr(tmp_path / "n.exr", neg, half=True)
        assert (read_exr(tmp_path / "n.exr") == -HALF_MAX).all()

    @pytest.mark.parametrize("half", [False, True])
    def test_nan_written_as_zero(self, tmp_path, half):
        a = np.ones((4, 4, 3), np.float32)
        a[1, 2, 0] = np.nan
        a[2, 2] = np.nan
        write_exr(tmp_path / "a.exr", a, half=half)
        b = read_exr(tmp_path / "a.exr")
        assert np.isfinite(b).all()
        assert b[1, 2, 0] == 0 and (b[2, 2] == 0).all() and b[0, 0, 0] == 1

    @pytest.mark.parametrize("half", [False, True])
    def test_inf_stays_finite(self, tmp_path, half):
        a = np.array([[[np.inf, -np.inf, 1.0]]], np.float32)
        write_exr(tmp_path / "a.exr", a, half=half)
        b = read_exr(tmp_path / "a.exr")
        assert np.isfinite(b).all() and b[0, 0, 0] >= (HALF_MAX if half else 1e38) and b[0, 0, 2] == 1

    def test_missing_channel(self, tmp_path):
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Y": np.ones((4, 4), np.float32)}) as f:
            f.write(str(tmp_path / "y.exr"))
        with pytest.raises(ValueError, match="channel"):
            read_exr(tmp_path / "y.exr")

    def test_not_an_exr(self, tmp_path):
        (tmp_path / "x.exr").write_bytes(b"not an exr file at all")
        with pytest.raises(Exception):
            read_exr(tmp_path / "x.exr")


class TestExrBytes:
    def test_smoke(self):
        data = exr_bytes(np.ones((2, 2, 3), np.float32))
        assert data[:4] == b"\x76\x2f\x31\x01"  # the EXR magic number

    @pytest.mark.parametrize("half", [False, True])
    def test_round_trip(self, half):
        a = _hdr(8, 16, seed=3)
        b = exr_from_bytes(exr_bytes(a, half=half))
        assert b.shape == a.shape
        if half:
            np.testing.assert_allclose(b, np.clip(a, -HALF_MAX, HALF_MAX), rtol=1e-3, atol=1e-4)
        else:
            assert np.array_equal(a, b)

    def test_no_temp_files_left(self, tmp_path, monkeypatch):
        import tempfile

        monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
        exr_from_bytes(exr_bytes(np.zeros((2, 2, 3), np.float32)))
        assert list(tmp_path.iterdir()) == []


class TestMaskPng:
    def test_smoke(self, tmp_path):
        m = np.zeros((64, 128), np.float32)
        m[10:20, 30:40] = 1
        write_mask_png(tmp_path / "m.png", m)
        assert np.array_equal(read_mask_png(tmp_path / "m.png"), m)

    def test_convention_8bit_0_255(self, tmp_path):
        m = np.array([[0.0, 0.4, 0.6, 1.0]], np.float32)
        write_mask_png(tmp_path / "m.png", m)
        im = Image.open(tmp_path / "m.png")
        assert im.mode == "L"
        assert np.asarray(im).tolist() == [[0, 0, 255, 255]]
        assert read_mask_png(tmp_path / "m.png").dtype == np.float32

    def test_bool_mask(self, tmp_path):
        m = np.eye(5, dtype=bool)
        write_mask_png(tmp_path / "m.png", m)
        assert np.array_equal(read_mask_png(tmp_path / "m.png"), m.astype(np.float32))
