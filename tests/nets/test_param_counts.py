"""Exact parameter counts per network per preset (STYLE §12 golden numbers), the width rule and the configs.

Networks are built on the meta device: no memory, no compute, so ``paper`` is checked in the quick loop.
Regenerate the golden file with ``python tests/golden/make_param_counts.py`` and review the diff.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
from pathlib import Path

import pytest
import torch

from model.config import (
    PRESETS,
    EstimatorNetConfig,
    GlobalAEConfig,
    UrbanLightConfig,
    config_from_dict,
    config_to_dict,
    get_config,
    make_divisible,
    scale_channels,
)
from model.info import PARAM_NAMES
from model.info import param_counts as _param_counts
from model.nets import build_info_encoders, build_networks

GOLDEN = Path(__file__).resolve().parents[1] / "golden" / "param_counts.json"

# Reference notes §2 (the original code), with our two intended differences applied.
PAPER = {
    "sky_encoder": 1_635_344,
    "sun_encoder": 1_652_077,
    "local_encoder": 1_663_040,
    "sky_decoder": 1_328_483,
    "sun_decoder": 677_603,
    "silhouette_decoder": 467_041,
    "appearance_renderer": 4_517_987,
    "backbone": 7_482_496,
    "visibility_head": 9_024_001,
    "sky_code_head": 3_563_760,
    "sun_code_head": 3_572_141,
    "sun_position_head": 3_048_576 + 1_537,  # 257-class head: one more output row of the FC (1536 + 1)
    "local_feature": 10_085_120 - 140_800,  # two conv_last blocks and 16 projection-only GNs not built
    "local_code_head": 762_816,
}


@functools.cache
def param_counts(preset: str) -> dict[str, int]:
    return _param_counts(preset)


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text(encoding="utf-8"))


class TestParamCounts:
    def test_paper_matches_reference_notes(self):
        assert param_counts("paper") == PAPER

    def test_paper_golden_matches_reference_notes(self, golden):
        counts = dict(golden["counts"]["paper"])
        assert counts.pop("total") == sum(PAPER.values())
        assert counts == PAPER

    @pytest.mark.parametrize("preset", list(PRESETS))
    def test_golden(self, preset, golden):
        counts = param_counts(preset)
        extra = ["sun_irradiance_head"] if get_config(preset).estimator.sun_irradiance_head else []
        assert list(counts) == list(PARAM_NAMES) + extra
        assert {**counts, "total": sum(counts.values())} == golden["counts"][preset]

    def test_golden_covers_every_preset(self, golden):
        assert set(golden["counts"]) == set(PRESETS)

    def test_intended_differences_are_noted(self, golden):
        assert {"sun_position_head", "local_feature"} <= set(golden["notes"])

    def test_urbanlight_small_is_the_shipped_architecture(self):
        from model.config import config_from_dict

        ck = torch.load(Path(__file__).resolve().parents[2] / "model/weights/urbanlight-small.pt", map_location="cpu",
                        weights_only=True)
        shipped = config_from_dict(ck["config"])
        assert dataclasses.replace(shipped, name="x") == dataclasses.replace(get_config("urbanlight-small"), name="x")
        from model.facade import LightingModel

        built = LightingModel.build("urbanlight-small").state_dicts()
        assert {k: {n: t.shape for n, t in sd.items()} for k, sd in ck["state_dicts"].items()} == {
            k: {n: t.shape for n, t in sd.items()} for k, sd in built.items()}

    def test_small_v2_differs_from_small_only_in_the_autoencoders(self):
        v2, small = param_counts("small-v2"), param_counts("small")
        decoders = {"sky_decoder", "sun_decoder", "silhouette_decoder", "appearance_renderer"}
        encoders = {"sky_encoder", "sun_encoder", "local_encoder"}  # the level statistics' linear layer
        estimator_changes = {"backbone", "sun_position_head"}  # effnet_lite0 trunk, compact sun head (the shipped file's)
        assert {k for k in small if v2[k] != small[k]} == decoders | encoders | estimator_changes
        assert all(v2[k] > small[k] for k in decoders)  # the FiLM layers
        assert all(v2[k] - small[k] == (15 + 1) * z for k, z in zip(("sky_encoder", "sun_encoder", "local_encoder"),
                                                                     (16, 45, 64)))

    def test_counts_shrink_with_width(self):
        totals = [sum(param_counts(p).values()) for p in ("tiny", "small", "base", "paper")]
        assert totals == sorted(totals) and len(set(totals)) == 4

    def test_info_encoders_match_main_encoders(self):
        cfg = get_config("paper")
        info = build_info_encoders(cfg, device="meta")
        n = {k: sum(p.numel() for p in m.parameters()) for k, m in info.items()}
        assert n == {"sky_info_encoder": PAPER["sky_encoder"], "sun_info_encoder": PAPER["sun_encoder"]}

    def test_meta_build_allocates_nothing(self):
        nets = build_networks(get_config("paper"), device="meta")
        assert all(p.is_meta for m in nets.values() for p in m.parameters())

    def test_config_object_accepted(self):
        assert _param_counts(get_config("tiny")) == param_counts("tiny")


class TestWidthRule:
    @pytest.mark.parametrize(
        ("v", "expected"),
        [(0.5, 8), (1, 8), (8, 8), (8.8, 8), (9, 16), (12, 16), (20, 24), (36, 40), (64, 64), (100, 104)],
    )
    def test_make_divisible(self, v, expected):
        assert make_divisible(v) == expected

    def test_never_down_more_than_10_percent(self):
        for v in range(1, 2000):
            assert make_divisible(v) >= 0.9 * v and make_divisible(v) % 8 == 0

    @pytest.mark.parametrize("width", [1.0, 0.5, 0.25, 0.125])
    def test_presets_scale_paper_channels(self, width):
        assert scale_channels(512, width) == int(512 * width)
        assert scale_channels(8, width) == 8

    def test_code_sizes_never_scale(self):
        # The code-producing layers end in 16 / 45 / 64 / 257 outputs at every width.
        for preset in ("paper", "tiny"):
            nets = build_networks(get_config(preset), device="meta")
            est = nets["estimator"]
            assert est.sun_position_head.fc.out_features == 257
            assert est.local_code_head.layers[-1].out_features == 64
            assert nets["sky_decoder"].fc.in_features == 16
            assert nets["appearance_renderer"].fc.in_features == 64 + 16


class TestConfig:
    def test_presets(self):
        assert {n: c.estimator.width for n, c in PRESETS.items()} == {
            "paper": 1.0, "base": 0.5, "small": 0.25, "tiny": 0.125, "small-v2": 0.25, "urbanlight-small": 0.25,
        }
        for name, cfg in PRESETS.items():
            assert cfg.name == name
            assert cfg.global_ae.width == cfg.local_ae.width == cfg.estimator.width

    def test_defaults(self):
        e = get_config("paper").estimator
        assert (e.n_res_backbone, e.n_res_vis, e.hourglass_stacks) == (1, 1, 2)
        assert e.backbone == "sold" and not e.sun_irradiance_head
        cfg = get_config("paper")
        assert (cfg.global_ae.sky_clip, cfg.local_ae.local_clip) == (50.0, 4.0)

    def test_exception_unknown_preset_names_valid_ones(self):
        with pytest.raises(ValueError, match="paper.*base.*small.*tiny"):
            get_config("huge")

    def test_overrides(self):
        cfg = get_config("tiny", estimator={"hourglass_stacks": 3, "n_res_vis": 2}, global_ae={"sky_clip": 20})
        assert cfg.estimator.hourglass_stacks == 3 and cfg.estimator.n_res_vis == 2
        assert cfg.estimator.width == 0.125 and cfg.local_ae == PRESETS["tiny"].local_ae
        assert cfg.global_ae.sky_clip == 20.0 and isinstance(cfg.global_ae.sky_clip, float)
        assert PRESETS["tiny"].estimator.hourglass_stacks == 2 and PRESETS["tiny"].global_ae.sky_clip == 50.0
        assert get_config("tiny", global_ae=GlobalAEConfig(width=0.3)).global_ae.width == 0.3
        assert get_config("tiny", name="mine").name == "mine"

    @pytest.mark.parametrize(
        "overrides",
        [
            {"depth": 3},
            {"estimator": {"depth": 3}},
            {"estimator": {"backbone": "resnet"}},
            {"estimator": {"local_head": "code"}},
            {"estimator": {"patch_window": "centred"}},
            {"global_ae": {"sky_clip": 0.0}},
            {"local_ae": {"local_clip": float("nan")}},
            {"estimator": {"width": 0.0}},
            {"estimator": {"n_res_backbone": -1}},
            {"estimator": {"hourglass_stacks": 0}},
            {"global_ae": 0.5},
        ],
    )
    def test_exception_bad_overrides(self, overrides):
        with pytest.raises((ValueError, TypeError)):
            get_config("tiny", **overrides)

    def test_checkpoint_configs_with_removed_fields(self):
        """A checkpoint's config may still name the centred patch window and the code head (fields that no longer
        exist): they load; the original's "legacy" window, never implemented now, is refused by name."""
        d = config_to_dict(get_config("tiny"))
        assert "patch_window" not in d["estimator"] and "local_head" not in d["estimator"]
        old = {**d, "estimator": {**d["estimator"], "patch_window": "centred", "local_head": "code"}}
        assert config_from_dict(old) == get_config("tiny")
        with pytest.raises(ValueError, match="patch_window='legacy' is no longer implemented"):
            config_from_dict({**d, "estimator": {**d["estimator"], "patch_window": "legacy"}})
        old_ae = {**d, "global_ae": {k: v for k, v in d["global_ae"].items() if k != "sky_clip"}}
        assert config_from_dict(old_ae).global_ae.sky_clip == 50.0  # written before the clips were fields

    def test_frozen(self):
        with pytest.raises(dataclasses.FrozenInstanceError):
            PRESETS["tiny"].estimator.width = 2.0  # type: ignore[misc]

    @pytest.mark.parametrize("preset", list(PRESETS))
    def test_dict_round_trip(self, preset):
        cfg = get_config(preset, estimator={"n_res_vis": 2}, local_ae={"local_clip": 3.5})
        d = config_to_dict(cfg)
        assert config_from_dict(d) == cfg
        assert config_from_dict(json.loads(json.dumps(d))) == cfg

    def test_dict_survives_weights_only_load(self):
        buf = io.BytesIO()
        torch.save({"config": config_to_dict(PRESETS["small"])}, buf)
        buf.seek(0)
        assert config_from_dict(torch.load(buf, weights_only=True)["config"]) == PRESETS["small"]

    def test_dict_plain_types_only(self):
        def walk(x):
            if isinstance(x, dict):
                return all(isinstance(k, str) and walk(v) for k, v in x.items())
            return isinstance(x, (str, int, float))

        assert walk(config_to_dict(PRESETS["paper"]))

    def test_from_dict_missing_group_field_takes_default(self):
        d = config_to_dict(PRESETS["tiny"])
        del d["estimator"]["hourglass_stacks"]
        assert config_from_dict(d).estimator.hourglass_stacks == 2

    def test_from_dict_int_width(self):
        d = config_to_dict(PRESETS["paper"])
        d["estimator"]["width"] = 1
        cfg = config_from_dict(d)
        assert isinstance(cfg.estimator.width, float) and cfg == PRESETS["paper"]

    @pytest.mark.parametrize(
        "mutate",
        [
            lambda d: d.pop("estimator"),
            lambda d: d.update(extra=1),
            lambda d: d["estimator"].update(extra=1),
            lambda d: d.update(local_ae=[0.5]),
            lambda d: d.update(name=""),
        ],
    )
    def test_exception_from_bad_dict(self, mutate):
        d = config_to_dict(PRESETS["tiny"])
        mutate(d)
        with pytest.raises((ValueError, TypeError)):
            config_from_dict(d)

    def test_exception_to_dict_of_wrong_type(self):
        with pytest.raises(TypeError):
            config_to_dict(EstimatorNetConfig())  # type: ignore[arg-type]

    def test_group_type_checked(self):
        with pytest.raises(TypeError):
            UrbanLightConfig(name="x", estimator=GlobalAEConfig())  # type: ignore[arg-type]
