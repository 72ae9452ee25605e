"""An ONNX actor graph read as a list of row operations, for the C generator (`lac.export.c_actor`).

Every tensor is a row of a batch (``(B, n)``): the graph's inputs, and the outputs of the operators the
deterministic family's export emits (Gemm, MatMul, Gelu with the tanh approximation, Tanh, Relu, Clip,
elementwise Add/Sub/Mul/Div against constants, Identity, Concat). Any other operator is refused by name.
The input-check branch (``sum(obs - obs)``, the ``input_check`` output) is dropped: the C code tests bits.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lac.core.errors import UserError


class CExportError(UserError):
    """A graph the C generator cannot convert (the message names the operator or the reason)."""


SUPPORTED_OPS = ("Gemm", "MatMul", "Gelu", "Tanh", "Relu", "Clip", "Add", "Sub", "Mul", "Div", "Identity", "Concat")


# ---- the graph, read -------------------------------------------------------------------------


@dataclasses.dataclass
class RowOp:
    kind: str  # dense | gelu | tanh | relu | clip | binary | copy | concat
    out: str
    ins: list
    weight: np.ndarray | None = None  # dense: [n_in, n_out]
    bias: np.ndarray | None = None
    const: np.ndarray | None = None  # binary: the constant operand (scalar or [n])
    op: str = ""  # binary: + - * /; with const_first for c - x and c / x
    const_first: bool = False
    lo: float = -np.inf
    hi: float = np.inf


def _attr(node, name, default=None):
    import onnx  # (the export extra)

    for a in node.attribute:
        if a.name == name:
            v = onnx.helper.get_attribute_value(a)
            return v.decode() if isinstance(v, bytes) else v
    return default


def read_graph(model: bytes) -> dict:
    """The actor graph as a list of row operations: inputs and their widths, ops, the action output."""
    import onnx  # (the export extra)
    from onnx import numpy_helper  # (the export extra)

    proto = onnx.load_from_string(model)
    g = proto.graph
    consts = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    for n in g.node:
        if n.op_type == "Constant":
            consts[n.output[0]] = numpy_helper.to_array(_attr(n, "value"))
    width, ops = {}, []
    for i in g.input:
        if i.name in consts:
            continue
        dims = [d.dim_value if d.HasField("dim_value") else None for d in i.type.tensor_type.shape.dim]
        if len(dims) != 2 or dims[1] is None:
            raise CExportError(f"input {i.name!r} has shape {dims}; the C generator takes (batch, features) inputs")
        width[i.name] = int(dims[1])
    inputs = list(width)
    check = {o.name for o in g.output if o.name == "input_check"}
    # The input-check branch (Sub(obs, obs) -> ReduceSum) is dropped: the C function tests bits instead.
    skip = set()
    for n in g.node:
        if n.op_type == "Sub" and len(set(n.input)) == 1 and n.input[0] in inputs:
            skip.add(n.output[0])
    for n in g.node:
        if n.op_type == "Constant":
            continue
        if n.op_type == "ReduceSum" and n.input[0] in skip and n.output[0] in check:
            continue
        if n.op_type == "Sub" and n.output[0] in skip:
            continue
        ops.append(_convert_node(n, consts, width))
    outputs = [o.name for o in g.output if o.name not in check]
    if len(outputs) != 1:
        raise CExportError(f"the graph has outputs {outputs}; the C generator writes one action output")
    if outputs[0] not in width:
        raise CExportError(f"the action output {outputs[0]!r} is not computed by the graph's row operations")
    return {"inputs": inputs, "width": width, "ops": ops, "output": outputs[0]}


def _row_const(c: np.ndarray, n: int, what: str) -> np.ndarray:
    c = np.asarray(c, np.float32)
    if c.size == 1:
        return c.reshape(())
    if c.shape[-1] == n and c.size == n:
        return c.reshape(n)
    raise CExportError(f"{what}: a constant of shape {list(c.shape)} does not broadcast over rows of {n}")


def _dense(n, consts: dict, width: dict, n_in: int) -> RowOp:
    """A Gemm or MatMul node as a dense row operation: its weight (transposed and scaled as the node says) and
    bias, baked in."""
    t, ins, out = n.op_type, list(n.input), n.output[0]
    x = ins[0]
    if ins[1] not in consts:
        raise CExportError(f"{t} node {n.name or out!r}: its weight {ins[1]!r} is not a constant")
    w = np.asarray(consts[ins[1]], np.float32)
    if t == "Gemm":
        if _attr(n, "transA", 0):
            raise CExportError(f"Gemm node {n.name or out!r} with transA=1 is not supported")
        if _attr(n, "transB", 0):
            w = w.T
        alpha, beta = float(_attr(n, "alpha", 1.0)), float(_attr(n, "beta", 1.0))
        w = w * np.float32(alpha) if alpha != 1.0 else w
        b = np.asarray(consts[ins[2]], np.float32) * np.float32(beta) if len(ins) > 2 and ins[2] else None
    else:
        b = None
    if w.ndim != 2 or w.shape[0] != n_in:
        raise CExportError(f"{t} node {n.name or out!r}: weight {list(w.shape)} does not take rows of {n_in}")
    n_out = w.shape[1]
    bias = np.zeros(n_out, np.float32) if b is None else _row_const(b, n_out, f"{t} bias").reshape(-1)
    if bias.shape != (n_out,):
        bias = np.full(n_out, bias, np.float32)
    width[out] = n_out
    return RowOp("dense", out, [x], weight=w, bias=bias)


def _convert_node(n, consts: dict, width: dict) -> RowOp:
    t, ins, out = n.op_type, list(n.input), n.output[0]
    if t not in SUPPORTED_OPS:
        raise CExportError(
            f"operator {t} (node {n.name or out!r}) is not one the C generator knows; it converts "
            f"{', '.join(SUPPORTED_OPS)}: the deterministic family's graphs"
        )

    def row(name):
        if name not in width:
            raise CExportError(
                f"{t} node {n.name or out!r} reads {name!r}, which is neither a graph input nor an "
                f"earlier row operation's output"
            )
        return width[name]

    for name in ins[1:] if t in ("Gemm", "MatMul", "Clip") else []:
        if name and name not in consts:
            raise CExportError(
                f"{t} node {n.name or out!r}: its operand {name!r} is not a constant (the C generator "
                f"bakes weights, biases and bounds into the code)"
            )
    if t in ("Gemm", "MatMul"):
        return _dense(n, consts, width, row(ins[0]))
    if t == "Gelu":
        if _attr(n, "approximate", "none") != "tanh":
            raise CExportError(
                f"Gelu node {n.name or out!r} with approximate={_attr(n, 'approximate', 'none')!r}: "
                f"the C generator converts the tanh approximation (flax's default) only"
            )
        width[out] = row(ins[0])
        return RowOp("gelu", out, [ins[0]])
    if t in ("Tanh", "Relu", "Identity"):
        width[out] = row(ins[0])
        return RowOp({"Tanh": "tanh", "Relu": "relu", "Identity": "copy"}[t], out, [ins[0]])
    if t == "Clip":
        lo = float(consts[ins[1]]) if len(ins) > 1 and ins[1] else -np.inf
        hi = float(consts[ins[2]]) if len(ins) > 2 and ins[2] else np.inf
        width[out] = row(ins[0])
        return RowOp("clip", out, [ins[0]], lo=lo, hi=hi)
    if t == "Concat":
        if _attr(n, "axis") not in (1, -1):
            raise CExportError(f"Concat node {n.name or out!r} on axis {_attr(n, 'axis')}: rows only (axis 1)")
        width[out] = sum(row(i) for i in ins)
        return RowOp("concat", out, ins)
    # binary elementwise: one row operand, one constant
    a, b = ins
    if a in width and b in consts:
        x, c, first = a, consts[b], False
    elif b in width and a in consts:
        x, c, first = b, consts[a], True
    else:
        raise CExportError(
            f"{t} node {n.name or out!r} combines {a!r} and {b!r}; the C generator converts "
            f"an elementwise {t} of a row and a constant only"
        )
    width[out] = width[x]
    return RowOp(
        "binary",
        out,
        [x],
        const=_row_const(c, width[x], f"{t} node {n.name or out!r}"),
        op={"Add": "+", "Sub": "-", "Mul": "*", "Div": "/"}[t],
        const_first=first,
    )


__all__ = ["SUPPORTED_OPS", "CExportError", "read_graph"]
