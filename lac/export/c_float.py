"""The float32 C actor's kernels: weights packed in blocks of output channels, elementwise passes a compiler
vectorises, the project's own tanh; `float_program` turns a read graph into the body, arrays and buffers
that `lac.export.c_actor.generate` wraps (the int8 actor's are `lac.export.c_int8`'s).

A dense layer's weights are ``[block][input][outputs in block]``: its inner loop is a contiguous multiply-add over
one block of outputs, which gcc and clang vectorise without reassociation (no -ffast-math) and keep in registers
(64 outputs: eight AVX2 accumulators). A layer of one block (the action layer) sums its inputs in ``SPLIT``
interleaved chains, so it is not bound by one multiply-add chain's latency. GELU and Tanh are written as passes
over a row in which a select never feeds arithmetic, so that they vectorise too.
"""

from __future__ import annotations

import numpy as np

from lac.export.onnx_graph import CExportError, RowOp

# tanh(x) ~ x P(x^2) / Q(x^2) on [-9, 9] (beyond: +-1, where float tanh is 1 within 3e-8). The
# coefficients were fitted here by weighted linear least squares on Chebyshev nodes (float64); in
# float32 arithmetic the result is within TANH_MAX_ABS_ERROR of tanh (tests/test_c_actor.py measures it).
TANH_CLAMP = 9.0
TANH_P = (
    0.9999999378269278,
    0.13376662243404155,
    0.0034905583544488647,
    2.0531979073100057e-05,
    1.3257990342284992e-08,
)
TANH_Q = (1.0, 0.4670996733188177, 0.025857460617486675, 0.00032776577063287185, 7.734862588137117e-07)
TANH_MAX_ABS_ERROR = 5e-7
GELU_K = 0.7978845608028654  # sqrt(2 / pi)


# ---- C text ----------------------------------------------------------------------------------


def _f(v) -> str:
    """A float32 literal that parses back to exactly ``v``."""
    v = np.float32(v)
    if not np.isfinite(v):
        raise CExportError(f"the graph holds a non-finite constant {v}")
    s = np.format_float_scientific(v, unique=True, trim="-")
    if "e" not in s:
        s += "e+00"
    mant, exp = s.split("e")
    if "." not in mant:
        mant += ".0"
    return f"{mant}e{exp}f"


def array_c(ctype: str, name: str, values, per_line: int = 8) -> str:
    flat = np.asarray(values).reshape(-1)
    if flat.dtype.kind == "f":
        items = [_f(v) for v in flat]
    else:
        items = [str(int(v)) for v in flat]
    lines = [", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]
    return f"static const {ctype} {name}[{len(flat)}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def _block_of(n_out: int, block: int) -> int:
    return block if n_out >= block else max(4, -(-n_out // 4) * 4)


def _pack(w: np.ndarray, blk: int) -> tuple[np.ndarray, int]:
    """[n_in, n_out] -> [n_out_padded / blk][n_in][blk] (zero-padded outputs)."""
    n_in, n_out = w.shape
    padded = -(-n_out // blk) * blk
    wp = np.zeros((n_in, padded), w.dtype)
    wp[:, :n_out] = w
    return wp.reshape(n_in, padded // blk, blk).transpose(1, 0, 2).copy(), padded


_PRELUDE = """\
typedef union { float f; uint32_t u; } lac_bits;

/* tanh(x) = c P(c^2) / Q(c^2) with c = x clamped to [-%(clamp)s, %(clamp)s], the result clamped to [-1, 1]
 * (|error| < %(err)s in float32); GELU(x) = 0.5 x (1 + tanh(%(k)s (x + 0.044715 x^3))), flax's and ONNX
 * Gelu(approximate="tanh"). Both are written out over each row below, in passes a compiler vectorises. */

/* 1 if any of the n entries is NaN or inf (an exact test of the exponent bits). */
static int lac_nonfinite(const float *x, int n) {
    int i, bad = 0;
    for (i = 0; i < n; ++i) {
        lac_bits b;
        b.f = x[i];
        bad |= (b.u & 0x7f800000u) == 0x7f800000u;
    }
    return bad;
}
"""


def prelude_c() -> str:
    """The C every actor starts with: the float/bits union, the tanh comment and the exact non-finite test."""
    return _PRELUDE % {
        "clamp": TANH_CLAMP,
        "clampf": _f(TANH_CLAMP),
        "err": f"{TANH_MAX_ABS_ERROR:g}",
        "p": _horner(TANH_P),
        "q": _horner(TANH_Q),
        "k": _f(GELU_K),
    }


def _elementwise_tanh(kind: str, src: str, dst: str, n: int) -> str:
    """``dst = tanh(src)`` or ``gelu(src)`` over a row, as ``lac_tanh``/``lac_gelu`` compute it, in passes that
    compilers vectorise without -ffast-math: under gcc's default -ftrapping-math a loop where a select (a clamp)
    feeds arithmetic is not if-converted, so each pass is arithmetic then at most a select, never the reverse."""
    clamp = _f(TANH_CLAMP)
    pre = f"{_f(GELU_K)} * (x + 4.4715e-02f * x * x * x)" if kind == "gelu" else "x"
    out = [
        f"    /* {kind} over {n} entries, in passes that vectorise (a select never feeds arithmetic in its loop) */\n",
        f"    for (j = 0; j < {n}; ++j) {{\n"
        f"        const float x = {src}[j];\n"
        f"        const float u = {pre};\n"
        f"        const float h = u > {clamp} ? {clamp} : u;\n"
        f"        lac_t[j] = h < -{clamp} ? -{clamp} : h;\n"
        "    }\n",
        f"    for (j = 0; j < {n}; ++j) {{\n"
        "        const float c = lac_t[j];\n"
        "        const float t = c * c;\n"
        f"        lac_t[j] = c * {_horner(TANH_P)} / {_horner(TANH_Q)};\n"
        "    }\n",
        f"    for (j = 0; j < {n}; ++j) {{\n"
        "        const float r = lac_t[j] > 1.0f ? 1.0f : lac_t[j];\n"
        f"        {'lac_t' if kind == 'gelu' else dst}[j] = r < -1.0f ? -1.0f : r;\n"
        "    }\n",
    ]
    if kind == "gelu":
        out.append(f"    for (j = 0; j < {n}; ++j) {dst}[j] = 0.5f * {src}[j] * (1.0f + lac_t[j]);\n")
    return "".join(out)


def _horner(coeffs) -> str:
    expr = _f(coeffs[-1])
    for c in reversed(coeffs[:-1]):
        expr = f"({expr} * t + {_f(c)})"
    return expr


ELEMENTWISE = ("gelu", "tanh", "relu", "copy", "clip", "binary")


def elementwise_c(op: RowOp, k: int, src: str, dst: str, n: int, arrays: list) -> str:
    """The C loop of the elementwise op ``op`` (the ``k``-th of the graph) from ``src`` to ``dst`` over ``n``
    entries; a per-entry constant is appended to ``arrays``. GELU and tanh use the scratch row ``lac_t``."""
    if op.kind in ("gelu", "tanh"):
        return _elementwise_tanh(op.kind, src, dst, n)
    if op.kind == "relu":
        return f"    for (j = 0; j < {n}; ++j) {dst}[j] = {src}[j] > 0.0f ? {src}[j] : 0.0f;\n"
    if op.kind == "copy":
        return f"    for (j = 0; j < {n}; ++j) {dst}[j] = {src}[j];\n" if dst != src else ""
    if op.kind == "clip":
        v = f"{src}[j]"
        expr = v
        if np.isfinite(op.hi):
            expr = f"({v} > {_f(op.hi)} ? {_f(op.hi)} : {v})"
        if np.isfinite(op.lo):
            expr = f"({v} < {_f(op.lo)} ? {_f(op.lo)} : {expr})"
        return f"    for (j = 0; j < {n}; ++j) {dst}[j] = {expr};\n"
    assert op.kind == "binary" and op.const is not None, op.kind
    if op.const.ndim == 0:
        c = _f(op.const)
    else:
        cname = f"C{k}"
        arrays.append(array_c("float", cname, op.const))
        c = f"{cname}[j]"
    expr = f"{c} {op.op} {src}[j]" if op.const_first else f"{src}[j] {op.op} {c}"
    return f"    for (j = 0; j < {n}; ++j) {dst}[j] = {expr};\n"


class _Buffers:
    """Stack buffers, reused once a tensor is dead; each as wide as the widest (padded) tensor."""

    def __init__(self):
        self.free, self.count, self.of = [], 0, {}

    def take(self, tensor: str) -> str:
        if self.free:
            name = self.free.pop()
        else:
            name, self.count = f"b{self.count}", self.count + 1
        self.of[tensor] = name
        return name

    def release(self, tensor: str) -> None:
        if tensor in self.of:
            self.free.append(self.of.pop(tensor))


SPLIT = 4  # a layer of one block (the action layer) sums its inputs in this many interleaved chains


def _dense_c(src, dst, wname, bname, out, inp, n_in, n_out, blk, padded) -> str:
    """A dense layer over packed weights: per block, ``blk`` accumulators the compiler keeps in registers. A layer of
    a single block (few outputs, e.g. the action layer) would be one chain of ``n_in`` dependent multiply-adds per
    output, bound by the FMA's latency: it runs ``SPLIT`` chains over interleaved inputs and adds them at the end."""
    if padded > blk or n_in < 2 * SPLIT:
        return f"""\
    /* {out} = {inp}[{n_in}] x W[{n_in} x {n_out}] + b, in blocks of {blk} outputs */
    for (o = 0; o < {padded}; o += {blk}) {{
        float acc[{blk}];
        const float *w = {wname} + (long)o * {n_in};
        for (j = 0; j < {blk}; ++j) acc[j] = {bname}[o + j];
        for (i = 0; i < {n_in}; ++i) {{
            const float xi = {src}[i];
            for (j = 0; j < {blk}; ++j) acc[j] += xi * w[i * {blk} + j];
        }}
        for (j = 0; j < {blk}; ++j) {dst}[o + j] = acc[j];
    }}
"""
    whole = n_in - n_in % SPLIT
    chains = "".join(
        f"            for (j = 0; j < {blk}; ++j) a{c}[j] += {src}[i + {c}] * {wname}[(i + {c}) * {blk} + j];\n"
        for c in range(SPLIT)
    )
    rest = (
        f"""\
        for (i = {whole}; i < {n_in}; ++i)
            for (j = 0; j < {blk}; ++j) a0[j] += {src}[i] * {wname}[i * {blk} + j];
"""
        if whole < n_in
        else ""
    )
    decl = ", ".join(f"a{c}[{blk}]" for c in range(SPLIT))
    zero = " ".join(f"a{c}[j] = 0.0f;" for c in range(1, SPLIT))
    total = " + ".join(f"a{c}[j]" for c in range(SPLIT))
    return f"""\
    /* {out} = {inp}[{n_in}] x W[{n_in} x {n_out}] + b: {blk} outputs, {SPLIT} chains over interleaved inputs */
    {{
        float {decl};
        for (j = 0; j < {blk}; ++j) {{ a0[j] = {bname}[j]; {zero} }}
        for (i = 0; i < {whole}; i += {SPLIT}) {{
{chains}        }}
{rest}        for (j = 0; j < {blk}; ++j) {dst}[j] = {total};
    }}
"""


def float_program(graph: dict, block: int) -> dict:
    """The float32 actor's body: dense layers packed in blocks of ``block`` outputs, elementwise passes."""
    width, inputs, ops = graph["width"], graph["inputs"], graph["ops"]
    act_dim = width[graph["output"]]
    # last use of each tensor, for buffer reuse
    last = {}
    for k, op in enumerate(ops):
        for i in op.ins:
            last[i] = k
    last[graph["output"]] = len(ops)
    arrays, body, bufs = [], [], _Buffers()
    scratch = False  # a GELU or Tanh needs the scratch row lac_t
    params = macs = 0
    widest = max([_padded(op, block) for op in ops] + list(width.values()) + [4])  # every tensor fits any buffer
    ptr = {name: name if k == 0 else f"in{k}" for k, name in enumerate(inputs)}
    ptr[inputs[0]] = "obs"
    for k, op in enumerate(ops):
        srcs = [ptr[i] for i in op.ins]
        n = width[op.out]
        in_place = (
            op.kind in ("gelu", "tanh", "relu", "clip", "binary", "copy")
            and op.ins[0] in bufs.of
            and last.get(op.ins[0]) == k
        )
        if in_place:  # elementwise over a tensor that dies here: write over it
            dst = bufs.of.pop(op.ins[0])
            bufs.of[op.out] = dst
        else:  # the output never shares a buffer with an input (a dense layer reads while it writes)
            dst = bufs.take(op.out)
            for i in op.ins:
                if last.get(i) == k:
                    bufs.release(i)
        ptr[op.out] = dst
        src = srcs[0]
        if op.kind == "dense":
            n_in, n_out = op.weight.shape
            blk = _block_of(n_out, block)
            wname, bname = f"W{k}", f"B{k}"
            params += op.weight.size + n_out
            macs += n_in * n_out
            packed, padded = _pack(op.weight, blk)
            arrays.append(array_c("float", wname, packed))
            bp = np.zeros(padded, np.float32)
            bp[:n_out] = op.bias
            arrays.append(array_c("float", bname, bp))
            body.append(_dense_c(src, dst, wname, bname, op.out, op.ins[0], n_in, n_out, blk, padded))
        elif op.kind in ELEMENTWISE:
            body.append(elementwise_c(op, k, src, dst, n, arrays))
            scratch = scratch or op.kind in ("gelu", "tanh")
        elif op.kind == "concat":
            off = 0
            for name, s in zip(op.ins, srcs):
                body.append(f"    for (j = 0; j < {width[name]}; ++j) {dst}[{off} + j] = {s}[j];\n")
                off += width[name]
    out_ptr = ptr[graph["output"]]
    body.append(f"    for (j = 0; j < {act_dim}; ++j) action[j] = {out_ptr}[j];\n")
    buffers = "".join(f"    float b{i}[{widest}];\n" for i in range(bufs.count))
    if scratch:
        buffers += f"    float lac_t[{widest}];\n"
    return {"arrays": arrays, "body": body, "buffers": buffers, "parameters": params, "multiply_adds": macs}


def _padded(op: RowOp, block: int) -> int:
    if op.kind != "dense":
        return 0
    assert op.weight is not None, "a dense op carries its weight"
    n_out = op.weight.shape[1]
    blk = _block_of(n_out, block)
    return -(-n_out // blk) * blk
