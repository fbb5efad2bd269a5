"""ONNX Runtime backend: fp32, or int8 by dynamic quantisation of the per-frame graph.

The network is exported through ``tracker.model.export.export_onnx`` (a template graph and a
per-frame graph that takes the cached template features as inputs), rewritten for speed
(``onnx_rewrite``: 1×1 convolutions that feed or come from token layouts → token-space
``MatMul``, attention → ``MultiHeadAttention``; same arithmetic) and, for int8, quantised with
``onnxruntime.quantization.quantize_dynamic`` on the MatMul weights only: ORT's integer
convolution (``ConvInteger``) measured several times slower than its fp32 convolution on these
CPUs, so convolutions stay fp32. The template graph always stays fp32; it runs only at
initialisation and template updates. Exported files are cached under ``cache_dir`` by a hash of
the weights and config, so a second backend for the same model loads in well under a second.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort

from tracker.files import durable_replace
from tracker.runtime.backend import (
    InferenceBackend,
    final_classifier,
    foreground_probability,
    hidden_rows,
    ltrb_rows,
)
from tracker.runtime.onnx_rewrite import (
    bottleneck_conv_as_matmul,
    fold_static_shapes,
    fuse_attention,
    pointwise_conv_as_matmul,
    rewrite_pointwise_deconv,
)

log = logging.getLogger(__name__)


def default_cache() -> Path:
    """``$TSIAMTPN_CACHE/onnx``, else ``~/.cache/tsiamtpn/onnx``, else (no home folder: a service
    user with none, a container's bare uid) one under the temporary folder. Looked up when a
    backend is made: at import, a missing home folder had been a RuntimeError whatever was set."""
    root = os.environ.get("TSIAMTPN_CACHE")
    if root:
        return Path(root) / "onnx"
    try:
        return Path.home() / ".cache" / "tsiamtpn" / "onnx"
    except RuntimeError:
        return Path(tempfile.gettempdir()) / f"tsiamtpn-{os.getuid()}" / "onnx"


# Part of the cache key: bump it whenever the export or rewrite pipeline changes its output.
GRAPH_VERSION = 7
# A raw-*/quant-* work folder older than this lost its process mid-way (an export takes minutes
# even on a small board); a younger one may be a concurrent exporter's.
STALE_WORK_S = 3600.0


def model_key(model: Any) -> str:
    """Hash of a model's weights, buffers, config and the export pipeline: names the cached export."""
    import torch

    h = hashlib.sha256()
    h.update(f"{GRAPH_VERSION}|{model.cfg!r}|{torch.__version__}|{ort.__version__}".encode())
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def export_graphs(
    model: Any, cache_dir: str | Path | None = None, key: str | None = None
) -> tuple[Path, Path]:
    """Template graph and speed-rewritten per-frame graph for ``model`` (fp32), exported once.

    Also leaves ``frame.base.onnx`` (deconvolutions rewritten, attention not yet fused) beside
    them: int8 quantisation starts from it, since the quantiser cannot type the fused node.
    ``key``: the model's :func:`model_key` when the caller has it already (it hashes every weight).
    """
    from tracker.model.export import export_onnx

    out = Path(cache_dir or default_cache()) / (key or model_key(model))
    tpath, base, fast = out / "template.onnx", out / "frame.base.onnx", out / "frame.fast.onnx"
    if tpath.is_file() and base.is_file() and fast.is_file():
        # in use: pruning goes by this time and must not evict a model loaded every start (a
        # read-only cache still serves)
        with contextlib.suppress(OSError):
            os.utime(out)
        _remove_stale_work(out)
        return tpath, fast
    log.info("exporting ONNX graphs to %s", out)
    # A private folder, then atomic renames: concurrent exporters of one model cannot clash (a pid
    # alone could: two containers sharing the cache both run as pid 1).
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="raw-", dir=out))
    try:  # a failed export (disk full, killed) leaves no partial graphs behind
        raw_t, raw_f = export_onnx(model.eval(), tmp)
        graph = onnx.load(str(raw_f))
        rewrite_pointwise_deconv(graph)
        pointwise_conv_as_matmul(graph)
        fold_static_shapes(graph)
        bottleneck_conv_as_matmul(graph)
        onnx.save(graph, str(tmp / base.name))
        fuse_attention(graph)
        onnx.save(graph, str(tmp / fast.name))
        durable_replace(raw_t, tpath)
        durable_replace(tmp / base.name, base)
        durable_replace(tmp / fast.name, fast)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _remove_stale_work(out)
    _prune_cache(out.parent)
    return tpath, fast


def _remove_stale_work(key_dir: Path) -> None:
    """Remove the work folders a killed export or quantisation left in ``key_dir``: its use keeps
    the key folder new, so pruning never would."""
    cutoff = time.time() - STALE_WORK_S
    try:
        work = [d for d in key_dir.iterdir() if d.name.startswith(("raw-", "quant-"))]
    except OSError:  # a read-only or vanished cache still serves
        return
    for d in work:
        with contextlib.suppress(OSError):
            if d.is_dir() and d.stat().st_mtime < cutoff:
                shutil.rmtree(d, ignore_errors=True)


EXPORT_KEY = re.compile(r"^[0-9a-f]{16}$")  # a model_key folder
EXPORT_FILES = frozenset({"template.onnx", "frame.base.onnx", "frame.fast.onnx", "frame.fast.int8.onnx"})


def _is_export(folder: Path) -> bool:
    """Whether ``folder`` is one of our exports: a key's name, and nothing in it but our graphs
    and work folders (a cache_dir may be a folder that holds other things too)."""
    if not (EXPORT_KEY.match(folder.name) and folder.is_dir() and not folder.is_symlink()):
        return False
    return all(p.name in EXPORT_FILES or p.name.startswith(("raw-", "quant-")) for p in folder.iterdir())


def _prune_cache(root: Path, keep: int = 4) -> None:
    """Keep the ``keep`` newest exports: untrained networks get a new key every process. Only our
    exports: a ``cache_dir`` of ``~/.cache`` had lost every other folder but the four newest."""
    dirs = sorted((d for d in root.iterdir() if _is_export(d)), key=lambda d: d.stat().st_mtime, reverse=True)
    for old in dirs[keep:]:
        shutil.rmtree(old, ignore_errors=True)


def quantized_frame_graph(fast_path: Path) -> Path:
    """int8 per-frame graph (dynamic per-channel quantisation of the MatMul weights outside the
    fusion block, then attention fusion), cached beside the fp32 one."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    qpath = fast_path.with_name("frame.fast.int8.onnx")
    if qpath.is_file():
        return qpath
    log.info("quantising %s to int8", fast_path.parent)
    # The quantiser writes an intermediate ``<input>-inferred.onnx`` beside its input and deletes
    # it: each process quantises a private copy, so concurrent first runs of one model cannot clash.
    work = Path(tempfile.mkdtemp(prefix=f"quant-{os.getpid()}-", dir=fast_path.parent))
    base = work / "frame.base.onnx"
    shutil.copyfile(fast_path.with_name("frame.base.onnx"), base)
    tmp = work / qpath.name
    # The quantiser logs every skipped tensor (INFO) and a pre-processing hint (WARNING) on the
    # root logger; keep them out of the logs.
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    # The template–search fusion stays fp32 and weights get one scale per output channel: measured
    # on real clip crops, the largest score error against fp32 fell from 0.24 to 0.14 at the same
    # speed (tracker/runtime/README.md).
    fusion = [n.name for n in onnx.load(str(base)).graph.node if n.op_type == "MatMul" and "fusion" in n.name]
    try:
        quantize_dynamic(
            base,
            tmp,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["MatMul"],
            per_channel=True,
            nodes_to_exclude=fusion,
        )
        graph = onnx.load(str(tmp))
        fuse_attention(graph)
        onnx.save(graph, str(tmp))
        durable_replace(tmp, qpath)
    finally:
        logging.disable(previous)
        shutil.rmtree(work, ignore_errors=True)
    return qpath


def _graphs(model: Any, precision: str, cache: Path, key: str) -> tuple[Path, Path]:
    """Template graph and the per-frame graph of ``precision`` in ``cache``, exported when missing."""
    tpath, fpath = export_graphs(model, cache, key)
    return tpath, quantized_frame_graph(fpath) if precision == "int8" else fpath


def make_session(path: Path, threads: int, spinning: bool) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning workers burn the core they wait on. With 2 threads on a busy 2-core box that doubled
    # the median latency (75 → 170 ms measured), so they sleep unless asked to spin.
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OnnxBackend(InferenceBackend):
    """ONNX Runtime sessions for the template and per-frame graphs (batch 1)."""

    def __init__(
        self,
        model: Any,
        precision: str = "fp32",
        threads: int = 1,
        cache_dir: str | Path | None = None,
        spinning: bool = False,
    ) -> None:
        if precision not in ("fp32", "int8"):
            raise ValueError(f"ONNX backend precision must be 'fp32' or 'int8', got {precision!r}")
        cfg = model.cfg
        self.name = "onnx-int8" if precision == "int8" else "onnx"
        self.template_size = cfg.template_size
        self.search_size = cfg.search_size
        self.num_templates = cfg.fusion.num_templates
        self.threads = threads
        cache = Path(cache_dir or default_cache())
        key = model_key(model)  # hashes every weight: once
        key_dir = cache / key
        was_cached = key_dir.is_dir()

        def load(folder: Path) -> Path:
            tpath, fpath = _graphs(model, precision, folder, key)
            self._template = make_session(tpath, threads, spinning)
            self._frame = make_session(fpath, threads, spinning)
            return fpath

        def load_private(why: str) -> Path:
            private = Path(tempfile.mkdtemp(prefix="tsiamtpn-onnx-"))
            log.warning("ONNX cache %s: %s: exporting into %s for this run", cache, why, private)
            try:
                return load(private)
            finally:  # the sessions hold the graphs in memory (frame_graph then names a removed file)
                shutil.rmtree(private, ignore_errors=True)

        try:
            fpath = load(cache)
        except OSError as exc:  # not writable, full, or not a folder: the run still gets its graphs
            fpath = load_private(f"unusable ({exc})")
        except Exception as exc:
            if not was_cached:  # a fresh export that fails: exporting again would fail the same way
                raise
            # a corrupt or truncated cached graph (power cut, bad SD card)
            log.warning("cached ONNX graphs in %s do not load (%s): exporting them again", key_dir, exc)
            shutil.rmtree(key_dir, ignore_errors=True)
            try:
                fpath = load(cache)
            except Exception as again:  # not removable (a read-only root file system): they stay
                fpath = load_private(f"its graphs do not load and cannot be replaced ({again})")
        names = [i.name for i in self._frame.get_inputs()]
        self._search_name, self._feat_names = names[0], names[1:]
        if len(self._feat_names) != self.num_templates:
            raise RuntimeError(
                f"{fpath} takes {len(self._feat_names)} templates, config says {self.num_templates}"
            )
        self._template_name = self._template.get_inputs()[0].name
        self.frame_graph = fpath
        self._classifier = final_classifier(model)

    def encode_template(self, crop_norm: np.ndarray) -> np.ndarray:
        self.check_template(crop_norm)
        (feat,) = self._template.run(None, {self._template_name: crop_norm[None]})
        return np.asarray(feat, dtype=np.float32)

    def _run(self, outputs: list[str], search_norm: np.ndarray, feats: Sequence[np.ndarray]) -> list[Any]:
        self.check_search(search_norm, feats)
        inputs = {self._search_name: search_norm[None], **dict(zip(self._feat_names, feats))}
        return list(self._frame.run(outputs, inputs))

    def track(self, search_norm: np.ndarray, feats: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        cls, ltrb = self._run(["cls", "ltrb"], search_norm, feats)
        return foreground_probability(cls), ltrb_rows(ltrb)

    def classifier(self) -> tuple[np.ndarray, float] | None:
        return self._classifier

    def track_features(
        self, search_norm: np.ndarray, feats: Sequence[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cls, ltrb, hidden = self._run(["cls", "ltrb", "cls_hidden"], search_norm, feats)
        return foreground_probability(cls), ltrb_rows(ltrb), hidden_rows(hidden)
