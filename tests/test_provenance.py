"""model.provenance: scene ranges, and the overlap of evaluated scenes with a model's recorded training scenes."""

from __future__ import annotations

from model.provenance import in_ranges, scene_ranges, training_overlap


class TestRanges:
    def test_ranges_merge_runs_and_skip_none(self):
        assert scene_ranges([5, 3, 4, 4, None, 9, 11, 10, 0]) == [[0, 0], [3, 5], [9, 11]]
        assert scene_ranges([]) == []

    def test_in_ranges_at_the_edges(self):
        r = [[0, 0], [3, 5], [9, 11]]
        assert [x for x in range(-1, 13) if in_ranges(x, r)] == [0, 3, 4, 5, 9, 10, 11]
        assert not in_ranges(3, [])


class TestOverlap:
    STAGES = {
        "stage3s": {"data": {"dir": "d", "n": 8, "first": "0000000_0", "last": "0000012_1", "scenes": [[0, 5], [10, 12]]}},
        "stage3e": {"data": {"dir": "d", "n": 4, "first": "0000100_0", "last": "0000101_1", "scenes": [[100, 101]]}},
        "stage3v_old": {"data": {"dir": "d", "n": 4, "first": "0000003_0", "last": "0000009_1"}},  # no scenes
        "stage1": {"domes": 3000, "data": None},
    }

    def test_counts_per_stage_and_unknown_records(self):
        ov = training_overlap(self.STAGES, [1, 7, 11, None, 20])
        assert ov == {"n_samples": 4, "stages": {"stage3s": 2}, "unknown": {"stage3v_old": [3, 9]}}

    def test_disjoint_scenes_give_nothing(self):
        ov = training_overlap(self.STAGES, [6, 8, 50, 1_000_000])
        assert ov["stages"] == {} and ov["n_samples"] == 4
        assert ov["unknown"] == {"stage3v_old": [3, 9]}  # 6 and 8 lie within its first..last names
        assert training_overlap(self.STAGES, [50])["unknown"] == {}

    def test_no_stages_no_ids(self):
        assert training_overlap({}, [1, 2]) == {"n_samples": 2, "stages": {}, "unknown": {}}
        assert training_overlap(self.STAGES, [None])["stages"] == {}
