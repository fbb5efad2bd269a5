"""The network lands on the spec's exact parameter counts and shapes, and its parts behave as specified."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tracker.model import ConfigError, ModelConfig, build_model, load_model_config, model_config_from_dict
from tracker.model.attention import CrossBlock
from tracker.model.builder import CONFIG_DIR
from tracker.model.complexity import model_info, parameter_counts
from tracker.model.config import FusionConfig
from tracker.model.decode import foreground_score, grid_centers, hanning_window, ltrb_to_xyxy


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def tsiamtpn():
    torch.manual_seed(0)
    return build_model(CONFIG_DIR / "tsiamtpn.yaml").eval()


def test_tsiamtpn_parameter_counts(tsiamtpn):
    counts = parameter_counts(tsiamtpn)
    assert counts["total"] == 7_338_162
    assert counts["backbone"] == 766_280
    assert counts["bottleneck"] == 156_480
    assert counts["tpn"] == 2 * 2_544_386
    assert counts["fusion"] == 827_329
    assert counts["head"] == 249_505 + 249_796


def test_siamtpn_parameter_count():
    model = build_model(CONFIG_DIR / "siamtpn.yaml")
    assert n_params(model) == 6_171_854
    assert n_params(model.tpn.blocks[0]) == 2_374_848


@pytest.mark.parametrize(("template", "search"), [(64, 256), (96, 320), (80, 320)])
def test_siamtpn_scores_one_cell_per_search_stride_with_any_template_size(template, search):
    """An even template map (64 or 96 px: 4 or 6 cells) made the cross-correlation's map one cell
    larger each way (289 scores for 256): the tracker failed on every frame."""
    cfg = dataclasses.replace(
        load_model_config(CONFIG_DIR / "siamtpn.yaml"), template_size=template, search_size=search
    )
    model = build_model(cfg).eval()
    with torch.no_grad():
        cls, ltrb = model(torch.rand(1, 1, 3, template, template), torch.rand(1, 3, search, search))
    assert cls.shape[-2:] == ltrb.shape[-2:] == (search // 16, search // 16)


@pytest.mark.parametrize("kind", ["mean", "sum"])
def test_mean_and_sum_fusion_parameter_count(kind):
    # The spec's own derivation: concat − (LN(960)−LN(192)) − (Linear(960→384)−Linear(192→384))
    # = 7,338,162 − 296,448. (The spec's table says 7,041,698, 16 fewer than its own arithmetic.)
    model = build_model(load_model_config(CONFIG_DIR / "ablation" / f"fusion-{kind}.yaml"))
    assert n_params(model) == 7_338_162 - 296_448


def test_shufflenet_strided_units_keep_trainable_bn():
    model = build_model()
    bn_affine = sum(
        m.weight.numel() + m.bias.numel()
        for m in model.backbone.modules()
        if isinstance(m, torch.nn.BatchNorm2d)
    )
    assert bn_affine == 3_992
    assert not any(p.requires_grad for p in model.backbone.conv1.parameters())


def test_shapes_of_spec_table(tsiamtpn):
    z = torch.randn(2, 3, 80, 80)
    x = torch.randn(2, 3, 320, 320)
    with torch.no_grad():
        assert [tuple(t.shape[1:]) for t in tsiamtpn.backbone(z)] == [(116, 10, 10), (232, 5, 5), (464, 3, 3)]
        assert [tuple(t.shape[1:]) for t in tsiamtpn.backbone(x)] == [
            (116, 40, 40),
            (232, 20, 20),
            (464, 10, 10),
        ]
        p2, _, p4 = tsiamtpn.bottleneck(tsiamtpn.backbone(x))
        assert tuple(p2.shape[1:]) == (192, 40, 40) and tuple(p4.shape[1:]) == (192, 10, 10)
        feat = tsiamtpn.encode_template(z)
        assert tuple(feat.shape) == (2, 192, 5, 5)
        assert tuple(tsiamtpn.fusion.memory([feat] * 5).shape) == (2, 25, 960)
        cls, ltrb = tsiamtpn.track(x, [feat] * 5)
    assert tuple(cls.shape) == (2, 1, 20, 20)
    assert tuple(ltrb.shape) == (2, 4, 20, 20)
    assert (ltrb >= 0).all()


def test_pooled_kv_token_counts(tsiamtpn):
    block = tsiamtpn.tpn.blocks[0]
    x = torch.randn(1, 400, 192)
    t = torch.randn(1, 25, 192)
    assert block.self1.attn.pooled(x).shape[1] == 100
    assert block.self1.attn.pooled(t).shape[1] == 4  # 5×5 pooled 2×2, floor
    assert block.c2.attn.pooled(torch.randn(1, 100, 192)).shape[1] == 4  # P2 of the template, R = 4


def test_training_forward_matches_cached_path(tsiamtpn):
    z = torch.randn(1, 5, 3, 80, 80)
    x = torch.randn(1, 3, 320, 320)
    with torch.no_grad():
        cls, ltrb = tsiamtpn(z, x)
        feats = [tsiamtpn.encode_template(z[:, i]) for i in range(5)]
        cls2, ltrb2 = tsiamtpn.track(x, feats)
    torch.testing.assert_close(cls, cls2, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(ltrb, ltrb2, atol=1e-5, rtol=1e-4)


def test_siamtpn_runs_xcorr_and_two_way_head():
    model = build_model(CONFIG_DIR / "siamtpn.yaml").eval()
    with torch.no_grad():
        feat = model.encode_template(torch.randn(1, 3, 80, 80))
        cls, ltrb = model.track(torch.randn(1, 3, 320, 320), [feat])
    assert tuple(cls.shape) == (1, 2, 20, 20)
    assert tuple(ltrb.shape) == (1, 4, 20, 20)


@pytest.mark.parametrize("form", ["hift", "paper"])
def test_mpa_with_zero_gamma_is_ffn_residual(form):
    torch.manual_seed(1)
    block = CrossBlock(192, 192, 6, 1, 4, False, form).eval()
    x = torch.randn(2, 400, 192)
    y = torch.randn(2, 100, 192)
    with torch.no_grad():
        expected = x + block.ffn(block.norm2(x))
        torch.testing.assert_close(block(x, y), expected)
        block.modulation.gamma.fill_(0.7)
        assert not torch.allclose(block(x, y), expected)


def test_mpa_forms_differ_by_trailing_product():
    torch.manual_seed(2)
    hift = CrossBlock(192, 192, 6, 1, 4, False, "hift").eval()
    paper = CrossBlock(192, 192, 6, 1, 4, False, "paper").eval()
    paper.load_state_dict(hift.state_dict())
    x, a = torch.randn(1, 192, 4, 4), torch.randn(1, 192, 4, 4)
    with torch.no_grad():
        hift.modulation.gamma.fill_(1.0)
        paper.modulation.gamma.fill_(1.0)
        mod_h = hift.modulation(x, a) - x
        mod_p = paper.modulation(x, a) - x
    torch.testing.assert_close(mod_h, mod_p * x)


def test_concat_fusion_demands_every_slot(tsiamtpn):
    feat = torch.randn(1, 192, 5, 5)
    with pytest.raises(ValueError, match="exactly 5 templates"):
        tsiamtpn.track(torch.randn(1, 3, 320, 320), [feat] * 4)


def test_decoding():
    g = grid_centers(20)
    assert g.shape == (400, 2)
    torch.testing.assert_close(g[21], torch.tensor([1.5 / 20, 1.5 / 20]))
    ltrb = torch.zeros(1, 4, 20, 20)
    ltrb[0, :, 3, 7] = torch.tensor([0.1, 0.2, 0.05, 0.1])
    box = ltrb_to_xyxy(ltrb)[0, 3 * 20 + 7]
    gx, gy = 7.5 / 20, 3.5 / 20
    torch.testing.assert_close(box, torch.tensor([gx - 0.1, gy - 0.2, gx + 0.05, gy + 0.1]))
    h = hanning_window(20)
    assert h.shape == (400,) and h[0] == 0.0 and 0.98 < h.max() < 0.99  # 1-D peak ≈ 0.993, squared
    two = torch.tensor([[[[0.0]], [[2.0]]]])
    torch.testing.assert_close(
        foreground_score(two), torch.softmax(torch.tensor([0.0, 2.0]), 0)[1:].view(1, 1)
    )


def test_info_reports_counts_and_macs(tsiamtpn):
    info = model_info(tsiamtpn)
    assert info["params_total"] == 7_338_162
    # Spec §10 (fvcore): 2.563 G per tracked frame, 0.127 G per template; hooks skip norms, so a bit less.
    assert 2.45e9 < info["macs_per_frame"] < 2.6e9
    assert 0.11e9 < info["macs_per_template"] < 0.13e9
    assert info["shapes"]["cls"] == [1, 1, 20, 20]


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="fusion.kind"):
        model_config_from_dict({"fusion": {"kind": "stack"}})
    with pytest.raises(ConfigError, match=r"unknown field\(s\) \['depth'\]"):
        model_config_from_dict({"tpn": {"depth": 3}})
    with pytest.raises(ConfigError, match="head.cls_out"):
        model_config_from_dict({"head": {"cls_out": 3}})
    with pytest.raises(ConfigError, match="tpn.blocks must be an integer"):
        model_config_from_dict({"tpn": {"blocks": "two"}})
    with pytest.raises(ConfigError, match="num_templates must be 1"):
        ModelConfig(fusion=FusionConfig(kind="xcorr", num_templates=5))


def test_every_shipped_config_builds():
    for path in sorted(CONFIG_DIR.glob("*.yaml")) + sorted((CONFIG_DIR / "ablation").glob("*.yaml")):
        if path.name in {"default.yaml", "control.yaml"}:
            continue
        cfg = load_model_config(path)
        assert dataclasses.is_dataclass(cfg), path
