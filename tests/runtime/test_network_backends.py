"""The real network (random init) through every backend: agreement, caching, end-to-end runs.

Random weights make accuracy meaningless, so these tests check plumbing: the ONNX graphs and the
bf16 / int8 paths compute what eager fp32 torch computes (within stated tolerances), template
slots are wired in order, and the tracker runs end to end on real network output.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.runtime.scene import Scene
from tracker.model import build_model, load_model_config
from tracker.model.builder import CONFIG_DIR
from tracker.runtime.backend import InferenceBackend, make_backend
from tracker.runtime.config import load_tracker_config, with_overrides
from tracker.runtime.tracker import TSiamTPNTracker
from tracker.types import TrackState

# Largest absolute difference from eager fp32 torch, on probabilities and on ltrb (crop units).
TOLERANCE = {"onnx": 1e-4, "torch-bf16": 3e-2, "onnx-int8": 3e-2}


def informative(cfg_name: str, seed: int = 0) -> torch.nn.Module:
    """Random init, but with the MPA gates open (γ = 0.5): at γ = 0 no template reaches the head."""
    torch.manual_seed(seed)
    model = build_model(load_model_config(CONFIG_DIR / cfg_name)).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("modulation.gamma"):
                p.fill_(0.5)
    return model


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return informative("tsiamtpn.yaml")


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx-cache")


@pytest.fixture(scope="module")
def backends(model: torch.nn.Module, cache: Path) -> dict[str, InferenceBackend]:
    return {name: make_backend(name, model, 1, cache_dir=cache) for name in ("torch", *TOLERANCE)}


def inputs(seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    crops = [rng.standard_normal((3, 80, 80)).astype(np.float32) for _ in range(5)]
    return crops, rng.standard_normal((3, 320, 320)).astype(np.float32)


@pytest.mark.parametrize("name", sorted(TOLERANCE))
def test_backend_agrees_with_eager_fp32(backends: dict[str, InferenceBackend], name: str) -> None:
    crops, search = inputs(1)
    ref = backends["torch"]
    ref_score, ref_ltrb = ref.track(search, [ref.encode_template(c) for c in crops])
    other = backends[name]
    score, ltrb = other.track(search, [other.encode_template(c) for c in crops])
    assert score.shape == (400,) and ltrb.shape == (400, 4)
    assert np.abs(score - ref_score).max() <= TOLERANCE[name]
    assert np.abs(ltrb - ref_ltrb).max() <= TOLERANCE[name]


@pytest.mark.parametrize("name", ["torch", "onnx", "onnx-int8", "torch-bf16"])
def test_hidden_features_and_final_layer_reproduce_the_score(
    backends: dict[str, InferenceBackend], name: str
) -> None:
    # What the classifier fit relies on: the backend's final layer over its hidden features is
    # the network's own score, and track_features answers as track does.
    crops, search = inputs(3)
    backend = backends[name]
    feats = [backend.encode_template(c) for c in crops]
    classifier = backend.classifier()
    assert classifier is not None and classifier[0].shape == (96,)
    score, ltrb, hidden = backend.track_features(search, feats)
    assert hidden.shape == (400, 96) and hidden.dtype == np.float32
    plain_score, plain_ltrb = backend.track(search, feats)
    np.testing.assert_allclose(score, plain_score, atol=1e-6)
    np.testing.assert_allclose(ltrb, plain_ltrb, atol=1e-6)
    logits = hidden.astype(np.float64) @ classifier[0] + classifier[1]
    rebuilt = 1.0 / (1.0 + np.exp(-logits))
    assert np.abs(rebuilt - score).max() <= (2e-2 if name == "torch-bf16" else 1e-4)


def test_softmax_heads_and_the_pixel_backend_expose_no_classifier() -> None:
    assert make_backend("torch", informative("siamtpn.yaml"), 1).classifier() is None
    assert make_backend("pixel", None).classifier() is None


def test_template_slots_matter_and_are_wired_in_order(backends: dict[str, InferenceBackend]) -> None:
    crops, search = inputs(2)
    ref, onnx = backends["torch"], backends["onnx"]
    ref_feats = [ref.encode_template(c) for c in crops]
    onnx_feats = [onnx.encode_template(c) for c in crops]
    swapped = [1, 0, 2, 3, 4]
    a = ref.track(search, [ref_feats[i] for i in swapped])[0]
    b = onnx.track(search, [onnx_feats[i] for i in swapped])[0]
    c = ref.track(search, ref_feats)[0]
    same, swap = np.abs(a - b).max(), np.abs(a - c).max()
    assert same <= 1e-5
    assert swap > 20 * same  # swapping two slots is visible, so a mis-wired graph would be too


def test_export_is_cached(model: torch.nn.Module, cache: Path, backends: dict[str, InferenceBackend]) -> None:
    graph = backends["onnx"].frame_graph  # type: ignore[attr-defined]
    stamp = graph.stat().st_mtime_ns
    again = make_backend("onnx", model, 2, cache_dir=cache)
    assert again.frame_graph == graph and graph.stat().st_mtime_ns == stamp  # type: ignore[attr-defined]
    assert len(list(cache.iterdir())) == 1


def _same_output(a: InferenceBackend, b: InferenceBackend) -> bool:
    crops, search = inputs(4)
    score_a = a.track(search, [a.encode_template(c) for c in crops])[0]
    score_b = b.track(search, [b.encode_template(c) for c in crops])[0]
    return bool(np.abs(score_a - score_b).max() <= 1e-6)


@pytest.mark.parametrize("broken", ["frame.fast.int8.onnx", "template.onnx"])
def test_a_corrupt_cached_graph_is_exported_again(
    model: torch.nn.Module, cache: Path, backends: dict[str, InferenceBackend], tmp_path: Path, broken: str
) -> None:
    """A graph cut short (a power cut after an export, a failing SD card) used to stop every start
    with an onnxruntime InvalidProtobuf: it is now exported again, once."""
    (key,) = cache.iterdir()
    copy = tmp_path / "cache"
    shutil.copytree(key, copy / key.name)
    graph = copy / key.name / broken
    intact = graph.stat().st_size
    graph.write_bytes(graph.read_bytes()[: intact // 3])
    again = make_backend("onnx-int8", model, 1, cache_dir=copy)
    assert _same_output(again, backends["onnx-int8"])
    assert graph.stat().st_size == intact  # mended on disk: the next start loads it at once


def test_a_corrupt_cached_graph_that_cannot_be_removed_is_exported_privately(
    model: torch.nn.Module,
    cache: Path,
    backends: dict[str, InferenceBackend],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A read-only cache (a pre-built one on a read-only root file system): the corrupt graph
    stayed, loaded again, and the second InvalidProtobuf escaped: a crash loop."""
    import tracker.runtime.onnx_backend as onnx_backend

    (key,) = cache.iterdir()
    copy = tmp_path / "cache"
    shutil.copytree(key, copy / key.name)
    graph = copy / key.name / "frame.fast.int8.onnx"
    graph.write_bytes(graph.read_bytes()[:1000])
    real_rmtree = shutil.rmtree

    def rmtree_outside_the_cache(path: str | Path, *args: Any, **kwargs: Any) -> None:
        if Path(path).is_relative_to(copy):
            return  # as a read-only file system's: nothing removed, the error ignored
        real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(onnx_backend.shutil, "rmtree", rmtree_outside_the_cache)
    again = make_backend("onnx-int8", model, 1, cache_dir=copy)
    assert _same_output(again, backends["onnx-int8"])


def test_the_default_cache_is_found_without_a_home_folder(monkeypatch: pytest.MonkeyPatch) -> None:
    """Found at import, from Path.home(): with no home folder (a bare uid in a container) the import
    failed, even with TSIAMTPN_CACHE set."""
    from tracker.runtime.onnx_backend import default_cache

    def no_home() -> Path:
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(Path, "home", staticmethod(no_home))
    monkeypatch.setenv("TSIAMTPN_CACHE", "/srv/tsiamtpn-cache")
    assert default_cache() == Path("/srv/tsiamtpn-cache/onnx")
    monkeypatch.delenv("TSIAMTPN_CACHE")
    assert default_cache().is_relative_to(tempfile.gettempdir())


def test_an_unusable_cache_folder_still_gives_the_graphs(
    model: torch.nn.Module, backends: dict[str, InferenceBackend], tmp_path: Path
) -> None:
    """A cache under a read-only or wrong path (here: below a file) used to stop the start with an
    OSError; the graphs are now exported into a private folder for this run, removed once loaded."""
    (tmp_path / "a-file").write_text("not a folder")
    before = set(Path(tempfile.gettempdir()).glob("tsiamtpn-onnx-*"))
    backend = make_backend("onnx-int8", model, 1, cache_dir=tmp_path / "a-file" / "cache")
    assert _same_output(backend, backends["onnx-int8"])
    assert set(Path(tempfile.gettempdir()).glob("tsiamtpn-onnx-*")) == before


@pytest.mark.parametrize("name", ["torch", "onnx-int8"])
def test_tracker_runs_end_to_end_on_the_network(backends: dict[str, InferenceBackend], name: str) -> None:
    scene = Scene(width=320, height=240, size_px=36, path=lambda i: (100.0 + 4 * i, 90.0), seed=1)
    tracker = TSiamTPNTracker(backends[name], load_tracker_config("follow"))
    tracker.initialize(scene.frame(0), scene.box(0))
    for i in range(1, 5):
        r = tracker.track(scene.frame(i))
        assert r.frame_index == i and r.state in tuple(TrackState)
        assert 0.0 <= r.confidence <= 1.0
        b = r.box
        assert all(math.isfinite(v) for v in b.as_tuple())
        assert b.x >= 0.0 and b.x + b.w <= 320.0 + 1e-9 and b.y >= 0.0 and b.y + b.h <= 240.0 + 1e-9


@pytest.mark.parametrize("name", ["torch", "onnx-int8"])
def test_classifier_fit_on_the_network(backends: dict[str, InferenceBackend], name: str) -> None:
    scene = Scene(width=320, height=240, size_px=36, path=lambda i: (100.0 + 4 * i, 90.0), seed=1)
    cfg = with_overrides(load_tracker_config("follow"), {"classifier_fit": {"max_selection_score": 1.0}})
    tracker = TSiamTPNTracker(backends[name], cfg)
    tracker.initialize(scene.frame(0), scene.box(0))
    assert tracker._state is not None and tracker._state.classifier is not None
    weights, bias = tracker._state.classifier
    assert weights.shape == (96,) and np.isfinite(weights).all() and math.isfinite(bias)
    for i in range(1, 4):
        r = tracker.track(scene.frame(i))
        assert 0.0 <= r.confidence <= 1.0 and all(math.isfinite(v) for v in r.box.as_tuple())


def test_siamtpn_network_with_its_preset() -> None:
    model = informative("siamtpn.yaml")
    backend = make_backend("torch", model, 1)
    assert backend.num_templates == 1
    scene = Scene(width=320, height=240, size_px=36, path=lambda i: (100.0 + 4 * i, 90.0), seed=2)
    tracker = TSiamTPNTracker(backend, load_tracker_config("siamtpn"))
    tracker.initialize(scene.frame(0), scene.box(0))
    for i in range(1, 4):
        r = tracker.track(scene.frame(i))
        assert 0.0 <= r.confidence <= 1.0 and all(math.isfinite(v) for v in r.box.as_tuple())


def test_registry_errors_and_pixel() -> None:
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("tensorrt", None)
    with pytest.raises(ValueError, match="threads"):
        make_backend("pixel", None, threads=0)
    with pytest.raises(ValueError, match="needs a model"):
        make_backend("onnx", None)
    assert make_backend("pixel", None).name == "pixel"


def test_speed_rewrites_apply_to_the_exported_graphs(backends: dict[str, InferenceBackend]) -> None:
    import onnx

    for name in ("onnx", "onnx-int8"):
        graph = onnx.load(str(backends[name].frame_graph))  # type: ignore[attr-defined]
        ops = [n.op_type for n in graph.graph.node]
        assert ops.count("MultiHeadAttention") == 11  # 2 TPN blocks × 5 + the fusion block
        assert "ConvTranspose" not in ops and "Softmax" not in ops
        # MPA's 5 mix convs, the 3 bottlenecks and 3 of the pooling convs (those on 20×20 search
        # maps; the template-side ones are not in this graph) became token-space MatMuls.
        converted = {n.name.split("__matmul")[0] for n in graph.graph.node if "__matmul" in n.name}
        assert len(converted) == 16
        assert "Shape" not in ops
    int8_ops = {n.op_type for n in onnx.load(str(backends["onnx-int8"].frame_graph)).graph.node}  # type: ignore[attr-defined]
    assert "DynamicQuantizeLinear" in int8_ops or "MatMulInteger" in int8_ops


def test_export_cache_keeps_the_newest_four(tmp_path: Path) -> None:
    import os

    from tracker.runtime.onnx_backend import _prune_cache

    keys = [f"{k:016x}" for k in range(6)]
    for k, key in enumerate(keys):
        d = tmp_path / key
        d.mkdir()
        (d / "frame.fast.onnx").write_bytes(b"x")
        os.utime(d, (1000 + k, 1000 + k))
    # not exports (a cache_dir that holds other things): never deleted, however old
    (tmp_path / "photos").mkdir()
    (tmp_path / "ffffffffffffffff").mkdir()
    (tmp_path / "ffffffffffffffff" / "notes.txt").write_text("mine")
    for other in ("photos", "ffffffffffffffff"):
        os.utime(tmp_path / other, (1, 1))
    _prune_cache(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [*keys[2:], "ffffffffffffffff", "photos"]


def test_smaller_input_sizes_share_the_weights_and_track(model: torch.nn.Module, cache: Path) -> None:
    small = make_backend("onnx", model, 1, cache_dir=cache, input_sizes=(64, 256))
    assert (small.template_size, small.search_size) == (64, 256)
    assert (model.cfg.template_size, model.cfg.search_size) == (80, 320)  # the shared model is untouched
    feat = small.encode_template(np.zeros((3, 64, 64), np.float32))
    assert feat.shape[-2:] == (4, 4)
    cfg = with_overrides(
        load_tracker_config("follow"), {"network": {"template_size": 64, "search_size": 256}}
    )
    assert cfg.network.sizes == (64, 256)
    tracker = TSiamTPNTracker(small, cfg)
    scene = Scene(width=320, height=240, size_px=36, path=lambda i: (100.0 + 4 * i, 90.0), seed=1)
    tracker.initialize(scene.frame(0), scene.box(0))
    r = tracker.track(scene.frame(1))
    assert 0.0 <= r.confidence <= 1.0 and all(math.isfinite(v) for v in r.box.as_tuple())


def test_trackers_know_the_search_factor_their_model_was_trained_with(model: torch.nn.Module) -> None:
    from tracker.runtime.config import load_tracker_config
    from tracker.runtime.factory import tracker_on

    assert tracker_on(model, load_tracker_config("default"), "torch").trained_search_factor == 5.0
    assert tracker_on(None, load_tracker_config("default"), "pixel").trained_search_factor is None


def test_concurrent_int8_quantisation_of_one_model_does_not_clash(
    backends: dict[str, InferenceBackend], tmp_path: Path
) -> None:
    # Two daemons or evaluations starting on one new model quantise the same cached graph at once;
    # the quantiser's intermediate files must not collide (it once failed with a missing
    # "frame.base-inferred.onnx" that the other run had deleted).
    import shutil
    from concurrent.futures import ThreadPoolExecutor

    import onnxruntime as ort

    from tracker.runtime.onnx_backend import quantized_frame_graph

    fast = Path(backends["onnx"].frame_graph)  # type: ignore[attr-defined]
    for name in ("frame.base.onnx", "frame.fast.onnx"):
        shutil.copyfile(fast.with_name(name), tmp_path / name)
    with ThreadPoolExecutor(2) as pool:
        paths = list(pool.map(quantized_frame_graph, [tmp_path / "frame.fast.onnx"] * 2))
    assert paths[0] == paths[1] == tmp_path / "frame.fast.int8.onnx"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "frame.base.onnx",
        "frame.fast.int8.onnx",
        "frame.fast.onnx",
    ]
    ort.InferenceSession(str(paths[0]), providers=["CPUExecutionProvider"])


def test_a_failing_fresh_export_is_not_retried_and_leaves_nothing(
    model: torch.nn.Module, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Only a graph already cached is exported again on a load failure: a fresh export that fails
    would fail again (minutes on a small board); and its partial files go with it."""
    import tracker.model.export as export

    calls: list[Path] = []

    def failing(_model: torch.nn.Module, out: Path) -> tuple[Path, Path]:
        calls.append(out)
        (Path(out) / "template.onnx").write_bytes(b"partial")
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(export, "export_onnx", failing)
    with pytest.raises(RuntimeError, match="exporter broke"):
        make_backend("onnx", model, 1, cache_dir=tmp_path)
    assert len(calls) == 1
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


@pytest.mark.parametrize("cached", [True, False])
def test_work_folders_of_a_killed_export_are_removed_once_stale(
    model: torch.nn.Module, backends: dict[str, InferenceBackend], tmp_path: Path, cached: bool
) -> None:
    """An export or quantisation killed mid-way left its raw-*/quant-* folder in the key folder for
    ever (each use keeps that folder new, so pruning never removed it). Young ones may be another
    exporter's at work and stay."""
    import os
    import time

    key = Path(backends["onnx"].frame_graph).parent  # type: ignore[attr-defined]
    copy = tmp_path / "cache"
    shutil.copytree(key, copy / key.name, ignore=shutil.ignore_patterns("raw-*", "quant-*"))
    if not cached:
        (copy / key.name / "frame.fast.onnx").unlink()  # exported again
    work = {
        name: copy / key.name / name for name in ("raw-old", "quant-12-old", "raw-young", "quant-3-young")
    }
    for path in work.values():
        path.mkdir()
        (path / "frame.onnx").write_bytes(b"partial")
    two_hours_ago = time.time() - 7200
    for name in ("raw-old", "quant-12-old"):
        os.utime(work[name], (two_hours_ago, two_hours_ago))
    again = make_backend("onnx-int8", model, 1, cache_dir=copy)
    assert _same_output(again, backends["onnx-int8"])
    assert sorted(p.name for p in (copy / key.name).iterdir() if p.is_dir()) == ["quant-3-young", "raw-young"]
