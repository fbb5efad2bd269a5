"""ONNX Runtime backend: fp32, or int8 by dynamic quantisation of the per-frame graph.

The network is exported through ``tracker.model.export.export_onnx`` (a template graph and a
per-frame graph that takes the cached template features as inputs), rewritten for speed (1×1
``ConvTranspose`` → ``Conv``, same arithmetic) and, for int8, quantised with
``onnxruntime.quantization.quantize_dynamic`` on the MatMul weights only: ORT's integer
convolution (``ConvInteger``) measured several times slower than its fp32 convolution on these
CPUs, so convolutions stay fp32. The template graph always stays fp32; it runs only at
initialisation and template updates. Exported files are cached under ``cache_dir`` by a hash of
the weights and config, so a second backend for the same model loads in well under a second.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from tracker.runtime.backend import InferenceBackend, foreground_probability, ltrb_rows

log = logging.getLogger(__name__)

DEFAULT_CACHE = Path(os.environ.get("TSIAMTPN_CACHE", Path.home() / ".cache" / "tsiamtpn")) / "onnx"


def model_key(model: Any) -> str:
    """Hash of a model's weights, buffers and config: names the cached export."""
    import torch

    h = hashlib.sha256()
    h.update(repr(model.cfg).encode())
    h.update(torch.__version__.encode())
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def export_graphs(model: Any, cache_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Template and per-frame fp32 graphs for ``model``, exported once and cached."""
    from tracker.model.export import export_onnx

    out = Path(cache_dir or DEFAULT_CACHE) / model_key(model)
    tpath, fpath = out / "template.onnx", out / "frame.fast.onnx"
    if tpath.is_file() and fpath.is_file():
        return tpath, fpath
    log.info("exporting ONNX graphs to %s", out)
    # A private folder, then atomic renames: concurrent exporters of one model cannot clash.
    tmp = out / f"raw-{os.getpid()}"
    raw_t, raw_f = export_onnx(model.eval(), tmp)
    graph = onnx.load(str(raw_f))
    rewrite_pointwise_deconv(graph)
    onnx.save(graph, str(raw_f))
    os.replace(raw_t, tpath)
    os.replace(raw_f, fpath)
    tmp.rmdir()
    return tpath, fpath


def rewrite_pointwise_deconv(model: onnx.ModelProto) -> int:
    """Replace each 1×1, stride-1, unpadded ``ConvTranspose`` by the equal ``Conv``; returns the count.

    ConvTranspose's weight is (in, out, 1, 1); the same map as a Conv needs (out, in, 1, 1). ORT
    runs Conv through its blocked kernels, ConvTranspose through a slower generic path.
    """
    inits = {t.name: t for t in model.graph.initializer}
    count = 0
    for node in model.graph.node:
        if node.op_type != "ConvTranspose" or node.input[1] not in inits:
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        w = numpy_helper.to_array(inits[node.input[1]])
        plain = (
            w.shape[2:] == (1, 1)
            and all(s == 1 for s in attrs.get("strides", [1, 1]))
            and not any(attrs.get("pads", [0, 0, 0, 0]))
            and attrs.get("group", 1) == 1
            and not any(attrs.get("output_padding", [0, 0]))
            and all(d == 1 for d in attrs.get("dilations", [1, 1]))
        )
        if not plain:
            continue
        name = f"{node.input[1]}__as_conv"
        model.graph.initializer.append(
            numpy_helper.from_array(np.ascontiguousarray(w.transpose(1, 0, 2, 3)), name)
        )
        node.op_type = "Conv"
        node.input[1] = name
        del node.attribute[:]
        node.attribute.append(onnx.helper.make_attribute("kernel_shape", [1, 1]))
        count += 1
    used = {i for n in model.graph.node for i in n.input}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return count


def quantized_frame_graph(fp32_path: Path) -> Path:
    """int8 version of the per-frame graph (dynamic quantisation of MatMul weights), cached beside it."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    qpath = fp32_path.with_name(fp32_path.stem + ".int8.onnx")
    if not qpath.is_file():
        log.info("quantising %s to int8", fp32_path.name)
        tmp = qpath.with_suffix(f".{os.getpid()}.onnx")
        quantize_dynamic(fp32_path, tmp, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul"])
        os.replace(tmp, qpath)
    return qpath


def make_session(path: Path, threads: int, spinning: bool) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Spinning workers answer faster but burn a core between runs; callers on a busy box may opt out.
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
        spinning: bool = True,
    ) -> None:
        if precision not in ("fp32", "int8"):
            raise ValueError(f"ONNX backend precision must be 'fp32' or 'int8', got {precision!r}")
        cfg = model.cfg
        self.name = "onnx-int8" if precision == "int8" else "onnx"
        self.template_size = cfg.template_size
        self.search_size = cfg.search_size
        self.num_templates = cfg.fusion.num_templates
        self.threads = threads
        tpath, fpath = export_graphs(model, cache_dir)
        if precision == "int8":
            fpath = quantized_frame_graph(fpath)
        self._template = make_session(tpath, threads, spinning)
        self._frame = make_session(fpath, threads, spinning)
        names = [i.name for i in self._frame.get_inputs()]
        self._search_name, self._feat_names = names[0], names[1:]
        if len(self._feat_names) != self.num_templates:
            raise RuntimeError(
                f"{fpath} takes {len(self._feat_names)} templates, config says {self.num_templates}"
            )
        self._template_name = self._template.get_inputs()[0].name
        self.frame_graph = fpath

    def encode_template(self, crop_norm: np.ndarray) -> np.ndarray:
        self.check_template(crop_norm)
        (feat,) = self._template.run(None, {self._template_name: crop_norm[None]})
        return np.asarray(feat, dtype=np.float32)

    def track(self, search_norm: np.ndarray, feats: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        self.check_search(search_norm, feats)
        inputs = {self._search_name: search_norm[None], **dict(zip(self._feat_names, feats))}
        cls, ltrb = self._frame.run(None, inputs)
        return foreground_probability(cls), ltrb_rows(ltrb)
