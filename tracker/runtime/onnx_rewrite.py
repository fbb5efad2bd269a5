"""Speed rewrites of the exported per-frame graph; each keeps the arithmetic of the original.

- 1×1, stride-1 ``ConvTranspose`` → ``Conv`` (ORT's blocked Conv kernels are several times faster).
- a 1×1 ``Conv`` over concatenated token maps, or one whose output is only flattened to tokens
  (the TPN bottlenecks) → a token-space ``MatMul`` (quantisable).
- Scaled-dot-product attention, as the TorchScript exporter writes it (head split by
  Reshape/Transpose, both operands scaled by d^-1/4, MatMul, Softmax, MatMul, head merge), →
  one ``com.microsoft.MultiHeadAttention`` node, whose CPU kernel does the head split, both
  products and the softmax without the ~20 small nodes in between.
"""

from __future__ import annotations

import logging
from collections import defaultdict

import numpy as np
import onnx
from onnx import helper, numpy_helper

log = logging.getLogger(__name__)


def rewrite_pointwise_deconv(model: onnx.ModelProto) -> int:
    """Replace each 1×1, stride-1, unpadded ``ConvTranspose`` by the equal ``Conv``; returns the count.

    ConvTranspose's weight is (in, out, 1, 1); the same map as a Conv needs (out, in, 1, 1).
    """
    inits = {t.name: t for t in model.graph.initializer}
    count = 0
    for node in model.graph.node:
        if node.op_type != "ConvTranspose" or node.input[1] not in inits:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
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
        as_conv = np.ascontiguousarray(w.transpose(1, 0, 2, 3))
        model.graph.initializer.append(numpy_helper.from_array(as_conv, name))
        node.op_type = "Conv"
        node.input[1] = name
        del node.attribute[:]
        node.attribute.append(helper.make_attribute("kernel_shape", [1, 1]))
        count += 1
    prune(model)
    return count


def pointwise_conv_as_matmul(model: onnx.ModelProto) -> int:
    """Move 1×1 convs over concatenated token maps into token space, as MatMul; returns the count.

    MPA's ``mix`` conv sees ``Concat(map(x), map(a))`` where each map is tokens → Transpose →
    Reshape. The same numbers come from ``Concat(x, a) · Wᵀ + b`` on the tokens, turned back into
    a map; as a MatMul with a constant weight, int8 dynamic quantisation covers it too.
    """
    g = _Graph(model)
    count = 0
    for conv in [n for n in model.graph.node if n.op_type == "Conv" and len(n.input) >= 2]:
        w = g.const(conv.input[1])
        attrs = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        if w is None or w.shape[2:] != (1, 1) or attrs.get("group", 1) != 1 or any(attrs.get("pads", [0])):
            continue
        cat = g.op(conv.input[0], "Concat")
        if cat is None or helper.get_attribute_value(cat.attribute[0]) != 1:
            continue
        tokens, shape = [], None
        for i in cat.input:
            r = g.op(i, "Reshape")
            t = g.op(r.input[0], "Transpose") if r is not None else None
            if r is None or g.perm(t) != [0, 2, 1] or t is None:
                break
            tokens.append(t.input[0])
            shape = g.const(r.input[1])
        if len(tokens) != len(cat.input) or shape is None or shape.shape != (4,):
            continue
        tag = conv.name.replace("/", "_").strip("_")
        wt, out_shape = f"{tag}__wt", f"{tag}__shape"
        model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w[:, :, 0, 0].T), wt))
        new_shape = shape.astype(np.int64).copy()
        new_shape[1] = w.shape[0]
        model.graph.initializer.append(numpy_helper.from_array(new_shape, out_shape))
        y = f"{tag}__tok"
        nodes = [
            helper.make_node("Concat", tokens, [f"{tag}__cat"], axis=2, name=f"{tag}__cat"),
            helper.make_node("MatMul", [f"{tag}__cat", wt], [y], name=f"{tag}__matmul"),
        ]
        if len(conv.input) > 2 and conv.input[2]:
            nodes.append(helper.make_node("Add", [y, conv.input[2]], [f"{tag}__bias"], name=f"{tag}__add"))
            y = f"{tag}__bias"
        nodes += [
            helper.make_node("Transpose", [y], [f"{tag}__t"], perm=[0, 2, 1], name=f"{tag}__transpose"),
            helper.make_node("Reshape", [f"{tag}__t", out_shape], [conv.output[0]], name=f"{tag}__reshape"),
        ]
        model.graph.node.remove(conv)
        model.graph.node.extend(nodes)
        count += 1
    if count:
        _topological_sort(model)
        prune(model)
    return count


def fold_static_shapes(model: onnx.ModelProto) -> int:
    """Replace ``Shape`` nodes of statically shaped tensors by constants; returns the count.

    The exporter computes reshape targets from ``Shape`` at run time; once folded, a tensor's
    only consumers are real ones, which the rewrites below rely on.
    """
    inferred = onnx.shape_inference.infer_shapes(model)
    dims: dict[str, list[int]] = {}
    for vi in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]:
        known = [d.dim_value if d.HasField("dim_value") else -1 for d in vi.type.tensor_type.shape.dim]
        if known and all(d > 0 for d in known):
            dims[vi.name] = known
    count = 0
    for node in [n for n in model.graph.node if n.op_type == "Shape"]:
        shape = dims.get(node.input[0])
        if shape is None:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        start, end = attrs.get("start", 0), attrs.get("end", len(shape))
        value = np.array(shape[start:end], dtype=np.int64)
        model.graph.initializer.append(numpy_helper.from_array(value, node.output[0]))
        model.graph.node.remove(node)
        count += 1
    if count:
        _fold_shape_arithmetic(model)
        prune(model)
    return count


_SHAPE_OPS = {"Concat", "Slice", "Gather", "Unsqueeze", "Squeeze", "Cast", "Mul", "Div", "Add", "Sub", "Sqrt"}


def _fold_shape_arithmetic(model: onnx.ModelProto) -> None:
    """Evaluate small nodes whose inputs are all constant (the exporter's shape arithmetic)."""
    from onnx.reference import ReferenceEvaluator

    changed = True
    while changed:
        changed = False
        g = _Graph(model)
        for node in list(model.graph.node):
            if node.op_type not in _SHAPE_OPS or node.domain not in ("", "ai.onnx"):
                continue
            values = [g.const(i) for i in node.input]
            if any(v is None or v.size > 64 for v in values):
                continue
            names = [f"in{k}" for k in range(len(values))]
            single = helper.make_node(node.op_type, names, list(node.output))
            single.attribute.extend(node.attribute)
            ev = ReferenceEvaluator(single)
            outs = ev.run(None, dict(zip(names, values)))
            for name, out in zip(node.output, outs):
                model.graph.initializer.append(numpy_helper.from_array(np.asarray(out), name))
            model.graph.node.remove(node)
            changed = True


def bottleneck_conv_as_matmul(model: onnx.ModelProto) -> int:
    """A 1×1 conv whose output is only flattened to tokens → tokens of its input · Wᵀ + b.

    ``Conv → Reshape (b, C, HW) → Transpose (0, 2, 1)`` becomes ``Reshape (b, Cin, HW) →
    Transpose (0, 2, 1) → MatMul → Add``: the same numbers, as a quantisable MatMul. Run
    :func:`fold_static_shapes` first so that shape queries do not count as consumers.
    """
    inferred = onnx.shape_inference.infer_shapes(model)
    dims = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim] for vi in inferred.graph.value_info}
    g = _Graph(model)
    count = 0
    for conv in [n for n in model.graph.node if n.op_type == "Conv" and len(n.input) >= 2]:
        w = g.const(conv.input[1])
        attrs = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        in_shape = dims.get(conv.input[0], [])
        if w is None or w.shape[2:] != (1, 1) or attrs.get("group", 1) != 1 or any(attrs.get("pads", [0])):
            continue
        if any(s != 1 for s in attrs.get("strides", [1, 1])) or len(in_shape) != 4 or min(in_shape) <= 0:
            continue
        flat = g.only_consumer(conv.output[0], "Reshape")
        tr = g.only_consumer(flat.output[0], "Transpose") if flat is not None else None
        target = g.const(flat.input[1]) if flat is not None else None
        if tr is None or g.perm(tr) != [0, 2, 1] or target is None or len(target) != 3:
            continue
        tag = conv.name.replace("/", "_").strip("_")
        b_, c_in, h, w_ = in_shape
        shape_name, wt = f"{tag}__in_shape", f"{tag}__wt"
        model.graph.initializer.append(
            numpy_helper.from_array(np.array([b_, c_in, h * w_], np.int64), shape_name)
        )
        model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w[:, :, 0, 0].T), wt))
        y = f"{tag}__tok"
        nodes = [
            helper.make_node("Reshape", [conv.input[0], shape_name], [f"{tag}__flat"], name=f"{tag}__flat"),
            helper.make_node("Transpose", [f"{tag}__flat"], [f"{tag}__t"], perm=[0, 2, 1], name=f"{tag}__t"),
        ]
        has_bias = len(conv.input) > 2 and bool(conv.input[2])
        nodes.append(
            helper.make_node(
                "MatMul", [f"{tag}__t", wt], [y if has_bias else tr.output[0]], name=f"{tag}__matmul"
            )
        )
        if has_bias:
            nodes.append(helper.make_node("Add", [y, conv.input[2]], [tr.output[0]], name=f"{tag}__add"))
        for n in (conv, flat, tr):
            model.graph.node.remove(n)
        model.graph.node.extend(nodes)
        count += 1
    if count:
        _topological_sort(model)
        prune(model)
    return count


class _Graph:
    """Producer / consumer look-ups and constant values of a graph."""

    def __init__(self, model: onnx.ModelProto) -> None:
        self.model = model
        self.producer = {o: n for n in model.graph.node for o in n.output}
        self.consumers: dict[str, list[onnx.NodeProto]] = defaultdict(list)
        for n in model.graph.node:
            for i in n.input:
                self.consumers[i].append(n)
        self.inits = {t.name: t for t in model.graph.initializer}

    def op(self, name: str, op_type: str) -> onnx.NodeProto | None:
        n = self.producer.get(name)
        return n if n is not None and n.op_type == op_type else None

    def only_consumer(self, name: str, op_type: str) -> onnx.NodeProto | None:
        users = self.consumers.get(name, [])
        return users[0] if len(users) == 1 and users[0].op_type == op_type else None

    def const(self, name: str) -> np.ndarray | None:
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        n = self.producer.get(name)
        if n is not None and n.op_type == "Constant":
            return numpy_helper.to_array(n.attribute[0].t)
        return None

    def perm(self, node: onnx.NodeProto | None) -> list[int] | None:
        if node is None or node.op_type != "Transpose":
            return None
        return [int(v) for v in helper.get_attribute_value(node.attribute[0])]

    def unscale(self, name: str) -> str:
        """Step back over a ``Mul`` (the exporter's d^-1/4 scale) to its data input."""
        n = self.producer.get(name)
        if n is not None and n.op_type == "Mul":
            for i in n.input:
                if self.op(i, "Transpose") is not None:
                    return i
        return name


def fuse_attention(model: onnx.ModelProto) -> int:
    """Replace each exported scaled-dot-product attention by ``MultiHeadAttention``; returns the count."""
    g = _Graph(model)
    fused = 0
    for sm in [n for n in model.graph.node if n.op_type == "Softmax"]:
        match = _match_attention(g, sm)
        if match is None:
            continue
        q_tokens, kv_tokens, heads, dim, out_reshape = match
        tag = sm.name.replace("/", "_").strip("_")
        k, v = f"{tag}__k", f"{tag}__v"
        sizes = f"{tag}__split"
        model.graph.initializer.append(numpy_helper.from_array(np.array([dim, dim], dtype=np.int64), sizes))
        model.graph.node.append(
            helper.make_node("Split", [kv_tokens, sizes], [k, v], axis=2, name=f"{tag}__kv")
        )
        model.graph.node.append(
            helper.make_node(
                "MultiHeadAttention",
                [q_tokens, k, v],
                [out_reshape.output[0]],
                domain="com.microsoft",
                num_heads=heads,
                name=f"{tag}__mha",
            )
        )
        model.graph.node.remove(out_reshape)
        fused += 1
    if fused:
        if not any(o.domain == "com.microsoft" for o in model.opset_import):
            model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
        _topological_sort(model)
        prune(model)
    return fused


def _match_attention(g: _Graph, sm: onnx.NodeProto) -> tuple[str, str, int, int, onnx.NodeProto] | None:
    """(q tokens, kv tokens, heads, model dim, final head-merge Reshape) or None if no match."""
    qk = g.op(sm.input[0], "MatMul")
    av = g.only_consumer(sm.output[0], "MatMul")
    if qk is None or av is None or av.input[0] != sm.output[0]:
        return None
    merge_t = g.only_consumer(av.output[0], "Transpose")
    merge_r = g.only_consumer(merge_t.output[0], "Reshape") if merge_t is not None else None
    if g.perm(merge_t) != [0, 2, 1, 3] or merge_r is None:
        return None
    # Query: tokens → Reshape (b, n, h, d) → Transpose (0, 2, 1, 3) → Mul (scale) → qk.
    q_t = g.op(g.unscale(qk.input[0]), "Transpose")
    q_r = g.op(q_t.input[0], "Reshape") if q_t is not None else None
    if g.perm(q_t) != [0, 2, 1, 3] or q_r is None:
        return None
    shape = g.const(q_r.input[1])
    if shape is None or shape.shape != (4,):
        return None
    heads, head_dim = int(shape[2]), int(shape[3])
    # Keys and values: kv tokens → Reshape (b, l, 2, h, d) → Transpose (2, 0, 3, 1, 4) → Split → Squeeze.
    k_t = g.op(g.unscale(qk.input[1]), "Transpose")
    k_sq = g.op(k_t.input[0], "Squeeze") if k_t is not None else None
    v_sq = g.op(av.input[1], "Squeeze")
    if g.perm(k_t) != [0, 1, 3, 2] or k_sq is None or v_sq is None:
        return None
    split = g.op(k_sq.input[0], "Split")
    if split is None or list(split.output[:2]) != [k_sq.input[0], v_sq.input[0]]:
        return None
    kv_t = g.op(split.input[0], "Transpose")
    kv_r = g.op(kv_t.input[0], "Reshape") if kv_t is not None else None
    if g.perm(kv_t) != [2, 0, 3, 1, 4] or kv_r is None:
        return None
    kv_shape = g.const(kv_r.input[1])
    if kv_shape is None or kv_shape.shape != (5,) or list(kv_shape[2:]) != [2, heads, head_dim]:
        return None
    return q_r.input[0], kv_r.input[0], heads, heads * head_dim, merge_r


def _topological_sort(model: onnx.ModelProto) -> None:
    graph = model.graph
    ready = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending = list(graph.node)
    ordered: list[onnx.NodeProto] = []
    while pending:
        rest = []
        for n in pending:
            if all(i in ready for i in n.input):
                ordered.append(n)
                ready.update(n.output)
            else:
                rest.append(n)
        if len(rest) == len(pending):
            raise RuntimeError("graph rewrite left a cycle or a dangling input")
        pending = rest
    del graph.node[:]
    graph.node.extend(ordered)


def prune(model: onnx.ModelProto) -> None:
    """Drop nodes and initializers that no graph output depends on."""
    graph = model.graph
    nodes = list(graph.node)
    producer = {o: k for k, n in enumerate(nodes) for o in n.output}
    needed = {o.name for o in graph.output}
    keep: set[int] = set()
    stack = list(needed)
    while stack:
        k = producer.get(stack.pop())
        if k is None or k in keep:
            continue
        keep.add(k)
        stack.extend(nodes[k].input)
        needed.update(nodes[k].input)
    del graph.node[:]
    graph.node.extend(n for k, n in enumerate(nodes) if k in keep)
    inits = [t for t in graph.initializer if t.name in needed]
    del graph.initializer[:]
    graph.initializer.extend(inits)
