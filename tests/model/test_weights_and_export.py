"""Backbone checkpoints keyed like torchvision's load; safetensors round trip; ONNX agrees with torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tracker.model import ModelConfig, build_model
from tracker.model.backbones import MobileNetV2Backbone, ShuffleNetV2X1, imagenet_mobilenet_v2_path
from tracker.model.config import BackboneConfig
from tracker.model.weights import card_sha256, load_model, save_weights, sha256_of


def torchvision_shufflenet_keys() -> list[str]:
    """Keys of torchvision's shufflenet_v2_x1_0 state dict, enumerated from its architecture."""
    keys: list[str] = []

    def conv(prefix: str) -> None:
        keys.append(f"{prefix}.weight")

    def bn(prefix: str) -> None:
        keys.extend(
            f"{prefix}.{n}" for n in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
        )

    conv("conv1.0")
    bn("conv1.1")
    for stage, repeats in (("stage2", 4), ("stage3", 8), ("stage4", 4)):
        for i in range(repeats):
            if i == 0:
                conv(f"{stage}.{i}.branch1.0")
                bn(f"{stage}.{i}.branch1.1")
                conv(f"{stage}.{i}.branch1.2")
                bn(f"{stage}.{i}.branch1.3")
            for j, kind in ((0, conv), (1, bn), (3, conv), (4, bn), (5, conv), (6, bn)):
                kind(f"{stage}.{i}.branch2.{j}")
    conv("conv5.0")
    bn("conv5.1")
    keys += ["fc.weight", "fc.bias"]
    return keys


def test_shufflenet_loads_torchvision_keyed_checkpoint(tmp_path):
    torch.manual_seed(0)
    source = ShuffleNetV2X1(frozen_bn=False)
    state = dict(source.state_dict())
    state["conv5.0.weight"] = torch.randn(1024, 464, 1, 1)
    for n, v in (("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)):
        state[f"conv5.1.{n}"] = torch.full((1024,), v)
    state["conv5.1.num_batches_tracked"] = torch.tensor(0)
    state["fc.weight"] = torch.randn(1000, 1024)
    state["fc.bias"] = torch.zeros(1000)
    assert sorted(state) == sorted(torchvision_shufflenet_keys())
    path = tmp_path / "shufflenetv2_x1.pth"
    torch.save(state, path)

    target = ShuffleNetV2X1(frozen_bn=True)
    report = target.load_checkpoint(path)
    assert report.missing == []
    assert set(report.unexpected) == {k for k in state if k.startswith(("conv5.", "fc."))}
    torch.testing.assert_close(target.stage3[2].branch2[0].weight, source.stage3[2].branch2[0].weight)
    torch.testing.assert_close(target.conv1[1].running_var, source.conv1[1].running_var)


def test_shufflenet_rejects_foreign_checkpoint(tmp_path):
    path = tmp_path / "bad.pth"
    torch.save({"features.0.0.weight": torch.zeros(32, 3, 3, 3)}, path)
    with pytest.raises(RuntimeError, match="missing"):
        ShuffleNetV2X1().load_checkpoint(path)


def test_mobilenet_v2_loads_imagenet_checkpoint_strictly():
    try:
        path = imagenet_mobilenet_v2_path()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    backbone = MobileNetV2Backbone()
    report = backbone.load_checkpoint(path)
    assert report.missing == []
    assert all(k.startswith(("features.18.", "classifier.")) for k in report.unexpected)
    state = torch.load(path, map_location="cpu", weights_only=True)
    torch.testing.assert_close(backbone.features[17].conv[2].weight, state["features.17.conv.2.weight"])
    outs = backbone.eval()(torch.randn(1, 3, 80, 80))
    assert [tuple(o.shape[1:]) for o in outs] == [(32, 10, 10), (96, 5, 5), (320, 3, 3)]


def test_safetensors_round_trip_with_sha(tmp_path):
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone=BackboneConfig(name="mobilenet_v2"))).eval()
    path = tmp_path / "m.safetensors"
    digest = save_weights(model, path, dtype=torch.float32)
    assert digest == sha256_of(path)
    card = tmp_path / "m.md"
    card.write_text(f"# card\n\nSHA-256: `{digest}`\n")
    assert card_sha256(card) == digest
    loaded, cfg = load_model(path, digest)
    assert cfg.backbone.name == "mobilenet_v2" and cfg.backbone.pretrained is None
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    with pytest.raises(ValueError, match="does not match"):
        load_model(path, "0" * 64)


def test_onnx_graphs_agree_with_torch(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    from tracker.model.export import export_onnx

    torch.manual_seed(0)
    model = build_model().eval()
    with torch.no_grad():  # a non-zero γ so the modulation paths are exercised
        for m in model.modules():
            if hasattr(m, "gamma"):
                m.gamma.fill_(0.5)
    tpath, fpath = export_onnx(model, tmp_path)
    zs = [torch.randn(1, 3, 80, 80) for _ in range(5)]
    x = torch.randn(1, 3, 320, 320)
    with torch.no_grad():
        feats = [model.encode_template(z) for z in zs]
        cls, ltrb, hidden = model.track_with_hidden(x, feats)
        plain_cls, _ = model.track(x, feats)
    np.testing.assert_array_equal(plain_cls.numpy(), cls.numpy())  # the same path, one more output
    tsess = ort.InferenceSession(str(tpath), providers=["CPUExecutionProvider"])
    fsess = ort.InferenceSession(str(fpath), providers=["CPUExecutionProvider"])
    ofeats = [tsess.run(None, {"z": z.numpy()})[0] for z in zs]
    for a, b in zip(ofeats, feats):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-4)
    feed = {"x": x.numpy(), **{f"template_{i}": f for i, f in enumerate(ofeats)}}
    ocls, oltrb, ohidden = fsess.run(["cls", "ltrb", "cls_hidden"], feed)
    np.testing.assert_allclose(ocls, cls.numpy(), atol=1e-4)
    np.testing.assert_allclose(oltrb, ltrb.numpy(), atol=1e-4)
    np.testing.assert_allclose(ohidden, hidden.numpy(), atol=1e-4)
