"""A grown data set is packed again by copying the rows it shares with the earlier pack, and the packs it
supersedes are removed; a pack that holds samples the new one lacks is kept."""

from __future__ import annotations

import json
import shutil

import numpy as np

from model.data.samples import pack
from model.exr import write_exr
from tests.train.fake_data import make_fake_dataset

FIELDS = ("image", "sky", "local", "mask", "vis", "pixels", "pixel_vis", "sun_dir", "sunny", "scene_id", "exposure")


def _packs(root):
    return sorted(p.name for p in (root / ".packed").iterdir() if (p / "done.json").exists())


def _add_scene(root, tmp_path, scene):
    more = make_fake_dataset(tmp_path / f"more{scene}", scenes=1, lightings=2, probes=4, seed=scene)
    for d in sorted(more.iterdir()):
        shutil.copytree(d, root / f"{scene:07d}_{d.name.split('_')[1]}")


def test_a_grown_set_copies_the_shared_rows_and_removes_the_old_pack(tmp_path):
    root = make_fake_dataset(tmp_path / "train", scenes=2, lightings=2, probes=4, seed=1)
    a = pack(root, progress=False)
    first = _packs(root)
    kept = {k: np.array(getattr(a, k)) for k in FIELDS}
    # a file of a packed sample changes: a copied row keeps the packed value, a re-read row would not
    write_exr(root / "0000001_0" / "local_2.exr", np.full((64, 128, 3), 7.0, np.float32))
    _add_scene(root, tmp_path, 5)
    b = pack(root, progress=False)
    assert len(b) == 6 and b.names[:4] == a.names
    for k in FIELDS:
        assert np.array_equal(np.array(getattr(b, k))[:4], kept[k]), k  # copied, not read again
    assert float(np.array(b.local[a.names.index("0000001_0"), 2]).max()) < 7.0
    fresh = pack(root, cache=tmp_path / "fresh", progress=False)  # the new scene's rows as read from its files
    for k in FIELDS:
        assert np.array_equal(np.array(getattr(b, k))[4:], np.array(getattr(fresh, k))[4:]), k
    assert len(_packs(root)) == 1 and _packs(root) != first  # the superseded pack is gone
    assert b.local.shape[0] == 6 and float(np.abs(np.array(a.local, dtype=np.float32)).sum()) > 0  # a still reads


def test_only_superseded_packs_are_removed(tmp_path):
    root = make_fake_dataset(tmp_path / "train", scenes=3, lightings=2, probes=4, seed=2)
    pack(root, limit=2, progress=False)  # a prefix: superseded by the whole set
    pack(root, progress=False)
    assert len(_packs(root)) == 1
    shutil.rmtree(root / "0000000_0")  # a sample leaves: the new pack lacks it, the earlier one is kept
    smaller = pack(root, progress=False)
    assert len(smaller) == 5 and len(_packs(root)) == 2


def test_an_older_layout_is_read_from_the_files(tmp_path):
    root = make_fake_dataset(tmp_path / "train", scenes=2, lightings=2, probes=4, seed=3)
    a = pack(root, progress=False)
    old = root / ".packed" / _packs(root)[0]
    small = dict(np.load(old / "small.npz"))
    del small["exposure"]  # written before that field existed
    np.savez(old / "small.npz", **small)
    write_exr(root / "0000000_1" / "sky.exr", np.full((32, 128, 3), 3.0, np.float32))
    _add_scene(root, tmp_path, 7)
    b = pack(root, progress=False)
    assert np.allclose(np.array(b.sky[a.names.index("0000000_1")], dtype=np.float32), 3.0)  # read again
    assert json.loads((root / ".packed" / _packs(root)[0] / "done.json").read_text())["names"] == b.names
