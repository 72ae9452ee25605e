"""ONNX actor graph -> a dependency-free C99 source and header (``lac export --format c``); the graph is read
by :mod:`export.onnx_graph`.

The generator reads the ONNX artifact's graph, not the JAX parameters, so every deterministic artifact
converts (own-data ones, with their action-space affine map, included) and the ONNX file stays the one
interchange format. It knows the operators the deterministic family's export emits (Gemm, MatMul,
Gelu with the tanh approximation, Tanh, Relu, Clip, elementwise Add/Sub/Mul/Div against constants,
Identity) plus Concat of rows for graphs of a second input; any other operator is refused by name.
The input-check branch of the graph (``sum(obs - obs)``) is replaced by an exact bit test of each
observation entry, so the C function refuses NaN and inf whatever the compiler's floating-point flags.

The emitted C:

- ``int lac_act(const float *obs, float *action)``: one observation; returns 0, or 1 (and NaN actions)
  for an observation with a NaN or inf entry. ``long lac_act_batch(const float *obs, float *action,
  long n)``: ``n`` rows, returns how many were refused. ``const char *lac_description(void)``: the
  artifact's description (JSON).
- weights as ``static const`` arrays, packed per dense layer in blocks of output channels
  (``[block][input][outputs in block]``) so that the inner loop is a contiguous multiply-add over the
  block, which compilers vectorise without reassociation; stack buffers only; no heap, no global
  mutable state, no library call (tanh is the project's own rational approximation, below).
- a dense layer with a single block of outputs (the action layer) runs four accumulator chains over
  interleaved inputs, so it is not bound by one multiply-add chain's latency.
- int8 (``precision="int8"``, with ``calibration`` observations): the full integer actor of
  :mod:`export.c_int8` (int8 weights and activation codes, int32 dot products, requantisation between layers).

The source ends with a ``lac_sha256`` comment over every byte before it; the description records the
header's digest, so a loader verifies both files.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from export.onnx_graph import SUPPORTED_OPS, CExportError, _Op, read_graph
from runtime.integrity import seal_c

GENERATOR_VERSION = "3"  # 2: GELU and Tanh as vectorisable passes; 3: the full int8 actor, split action layer
DEFAULT_BLOCK = 64  # output channels per packed block: SIMD hosts (16 suits a Cortex-M; docs/edge.md)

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


def _array(ctype: str, name: str, values, per_line: int = 8) -> str:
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


def elementwise_c(op: _Op, k: int, src: str, dst: str, n: int, arrays: list) -> str:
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
        arrays.append(_array("float", cname, op.const))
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


def _float_program(graph: dict, block: int) -> dict:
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
            arrays.append(_array("float", wname, packed))
            bp = np.zeros(padded, np.float32)
            bp[:n_out] = op.bias
            arrays.append(_array("float", bname, bp))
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


def generate(
    model: bytes,
    header_name: str,
    description: dict,
    precision: str = "float32",
    block: int = DEFAULT_BLOCK,
    calibration: np.ndarray | None = None,
) -> tuple[str, str, dict]:
    """``(c_source, header, info)`` for the ONNX ``model``; ``info`` has the parameter and multiply-add counts.

    ``description`` (the artifact's metadata, JSON-able) is embedded as ``lac_description()``; the
    header's digest and the generator's settings are added to it. ``precision="int8"`` builds the integer actor
    of :mod:`export.c_int8`, whose ranges come from ``calibration`` (observations, rows of the graph's input).
    """
    if precision not in ("float32", "int8"):
        raise CExportError(f"unknown precision {precision!r}; choose float32 or int8")
    if block < 4 or block % 4:
        raise CExportError(f"block must be a positive multiple of 4, got {block}")
    graph = read_graph(model)
    width, inputs = graph["width"], graph["inputs"]
    obs_dim = width[inputs[0]]
    act_dim = width[graph["output"]]
    extra = inputs[1:]
    if precision == "int8":
        from export.c_int8 import program  # the full int8 path

        prog = program(graph, calibration)
    else:
        prog = _float_program(graph, block)
    arrays, body, params, macs = prog["arrays"], prog["body"], prog["parameters"], prog["multiply_adds"]
    guard = "LAC_POLICY_H"
    extra_args = "".join(f", const float *in{k + 1}" for k in range(len(extra)))
    extra_batch = "".join(f", const float *in{k + 1}" for k in range(len(extra)))
    extra_call = "".join(f", in{k + 1} + r * {width[name]}" for k, name in enumerate(extra))
    desc = dict(description)
    desc["c"] = {
        "generator_version": GENERATOR_VERSION,
        "precision": precision,
        "block": int(block),
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "parameters": int(params),
        "multiply_adds": int(macs),
        "header": header_name,
        "extra_inputs": {name: width[name] for name in extra},
        "tanh": {"clamp": TANH_CLAMP, "max_abs_error": TANH_MAX_ABS_ERROR},
        **({"int8": prog["int8"]} if "int8" in prog else {}),
    }
    space = lambda s: json.dumps(s, separators=(",", ":"))  # noqa: E731
    header = f"""\
/* LAC policy actor: generated by lac export --format c (generator {GENERATOR_VERSION}); do not edit.
 * env {desc.get("env_id")}, preset {desc.get("preset")}, step {desc.get("training_step")}, {precision} weights.
 * Source artifact sha256: {desc.get("source_sha256", "unknown")}
 * Observation space: {space(desc.get("observation_space"))}
 * Action space: {space(desc.get("action_space"))}
 * C99, no heap, no global mutable state, no library calls: safe from any number of threads. */
#ifndef {guard}
#define {guard}

#define LAC_OBS_DIM {obs_dim}
#define LAC_ACT_DIM {act_dim}
#define LAC_GENERATOR_VERSION "{GENERATOR_VERSION}"
#define LAC_SOURCE_SHA256 "{desc.get("source_sha256", "")}"
#define LAC_PRECISION "{precision}"

#ifdef __cplusplus
extern "C" {{
#endif

/* One observation (LAC_OBS_DIM floats) -> one action (LAC_ACT_DIM floats, in the action space's units).
 * Returns 0; or 1 for an observation holding NaN or inf, whose action is then all NaN. */
int lac_act(const float *obs, float *action{extra_args});

/* n observations (row-major, n x LAC_OBS_DIM) -> n actions; returns the number of rows refused (NaN actions). */
long lac_act_batch(const float *obs, float *action, long n{extra_batch});

/* The artifact's description (JSON): spaces, training run, parity figures. */
const char *lac_description(void);

/* LAC_OBS_DIM and LAC_ACT_DIM, for callers that load the compiled code (the Python native backend). */
int lac_obs_dim(void);
int lac_act_dim(void);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    desc["c"]["header_sha256"] = hashlib.sha256(header.encode()).hexdigest()
    description_text = json.dumps(desc, sort_keys=True, default=_json_default)
    buffers = prog["buffers"]
    prelude = prog.get("prelude", "") + _PRELUDE % {
        "clamp": TANH_CLAMP,
        "clampf": _f(TANH_CLAMP),
        "err": f"{TANH_MAX_ABS_ERROR:g}",
        "p": _horner(TANH_P),
        "q": _horner(TANH_Q),
        "k": _f(GELU_K),
    }
    refuse = " || ".join(
        [f"lac_nonfinite(obs, {obs_dim})"]
        + [f"lac_nonfinite(in{k + 1}, {width[name]})" for k, name in enumerate(extra)]
    )
    source = f"""\
/* LAC policy actor: generated by lac export --format c (generator {GENERATOR_VERSION}); do not edit.
 * {params} parameters, {macs} multiply-adds per action, {precision} weights in blocks of {block} outputs.
 * Header {header_name} sha256: {desc["c"]["header_sha256"]} */
#include <stdint.h>
#include "{header_name}"

{prelude}
{"".join(arrays)}
static const char lac_description_text[] = {{
    {_c_bytes(description_text)}
}};

const char *lac_description(void) {{
    return lac_description_text;
}}

int lac_obs_dim(void) {{
    return LAC_OBS_DIM;
}}

int lac_act_dim(void) {{
    return LAC_ACT_DIM;
}}

int lac_act(const float *obs, float *action{extra_args}) {{
{buffers}    int i, j, o;
    if ({refuse}) {{
        lac_bits nan;
        nan.u = 0x7fc00000u;
        for (j = 0; j < {act_dim}; ++j) action[j] = nan.f;
        return 1;
    }}
    (void)i;
    (void)o;
{"".join(body)}    return 0;
}}

long lac_act_batch(const float *obs, float *action, long n{extra_batch}) {{
    long r, refused = 0;
    for (r = 0; r < n; ++r) refused += lac_act(obs + r * {obs_dim}, action + r * {act_dim}{extra_call});
    return refused;
}}
"""
    source = seal_c(source)
    info = {
        "parameters": int(params),
        "multiply_adds": int(macs),
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "extra_inputs": {name: width[name] for name in extra},
        "description": desc,
    }
    return source, header, info


def _padded(op: _Op, block: int) -> int:
    if op.kind != "dense":
        return 0
    assert op.weight is not None, "a dense op carries its weight"
    n_out = op.weight.shape[1]
    blk = _block_of(n_out, block)
    return -(-n_out // blk) * blk


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _c_bytes(text: str, per_line: int = 24) -> str:
    """``text`` (UTF-8, NUL-terminated) as a char array's initialiser: unlike a string literal, no length limit
    (C99 compilers need take only 4095 characters in one, and -pedantic says so)."""
    data = [*text.encode(), 0]
    rows = [", ".join(str(b) for b in data[i : i + per_line]) for i in range(0, len(data), per_line)]
    return ",\n    ".join(rows)


__all__ = [
    "DEFAULT_BLOCK",
    "GENERATOR_VERSION",
    "SUPPORTED_OPS",
    "TANH_MAX_ABS_ERROR",
    "CExportError",
    "generate",
    "read_graph",
]
