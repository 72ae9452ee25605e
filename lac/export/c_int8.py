"""The full int8 C actor (``lac export --format c --quantize int8``): int8 weights, 7-bit unsigned activation
codes, int32 dot products and integer requantisation between layers; float only where the observation enters
and where the action leaves.

It takes a chain ``[elementwise ops] dense [elementwise ops] dense ... dense [elementwise ops]`` (the
deterministic family's actor is dense, GELU, dense, GELU, dense, tanh, clip) and quantises it with
observations from the run's data (the parity set, `lac.export.parity.parity_observations`):

- **input**: feature ``i`` of the observation (after any leading elementwise ops, which stay float) is mapped
  to a code ``a = round(127 (x - lo_i) / (hi_i - lo_i))`` in ``[0, 127]``, saturating, with ``lo_i``/``hi_i``
  its calibrated range. The first layer's weights and bias absorb the map (exact in real arithmetic), so each
  feature uses the whole code range whatever its units.
- **weights**: symmetric int8 per output channel, ``q = round(w / s_j)`` with ``s_j = max_i |w_ij| / 127``;
  each bias is an int32 at its accumulator's scale, the activations' zero point folded into it.
- **a hidden layer**: ``acc_j = bias_j + sum_i a_i q_ij`` in int32 (``a`` in ``[0, 127]`` and ``|q| <= 127``,
  so a pair of products fits an int16: x86's ``vpmaddubsw`` never saturates), requantised to the
  pre-activation's signed 8-bit code by a fixed-point multiplier per channel and one shift per layer
  (rounding half up), then one 256-entry table maps that code through the elementwise ops that follow (GELU,
  ...) to the next layer's activation code; its scale and zero point span the table's values, so it never
  saturates. The pre-activation's range is calibrated (its largest magnitude).
- **the last layer**: its accumulator is dequantised per channel to float; the ops after it (tanh, clip, the
  action space's map) run in float, as in the float32 actor.

The dot products: x86 with AVX2 uses ``vpmaddubsw``/``vpmaddwd`` (intrinsics under ``#if __AVX2__``); a
Cortex-M4 (or any core with the DSP extension) ``smlad``, two multiply-adds per instruction; anything else a
plain loop the compiler vectorises (integer sums reassociate freely, so no -ffast-math is needed). All three
compute the same integers, so the action is the same on every target; `emulate` computes them in numpy
and the tests hold the C to it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lac.export.c_float import ELEMENTWISE, array_c, elementwise_c
from lac.export.onnx_graph import CExportError, RowOp

CODE_MAX = 127  # activation codes are 0..127: a pair of code x weight products fits an int16
PAD = 32  # each layer's input width is padded to a multiple of 32 (one AVX2 register of codes)
GELU_K = 0.7978845608028654


@dataclasses.dataclass
class Layer:
    """One dense layer of the int8 program."""

    name: str
    n_in: int
    n_out: int
    weight: np.ndarray  # int8 [n_out, n_in_padded]: row-major, one output channel per row
    bias: np.ndarray  # int32 [n_out], zero points folded in
    scale: np.ndarray  # float64 [n_out]: the accumulator's real value per unit
    mult: np.ndarray | None = None  # hidden: int32 [n_out], the requantisation multipliers
    shift: int = 0  # hidden: the requantisation shift
    zero: int = 0  # hidden: the pre-activation code of 0.0 (the code is affine: z = s_z (code - zero))
    table: np.ndarray | None = None  # hidden: uint8 [256], pre-activation code + 128 -> next activation code
    between: tuple = ()  # hidden: the elementwise ops the table folds in
    dequant: np.ndarray | None = None  # last: float32 [n_out]

    @property
    def n_pad(self) -> int:
        return self.weight.shape[1]


@dataclasses.dataclass
class Plan:
    prefix: list  # float elementwise ops before the first dense layer
    lo: np.ndarray  # float32 [n_in]: the input's calibrated low end per feature
    inv: np.ndarray  # float32 [n_in]: 127 / (hi - lo)
    layers: list
    suffix: list  # float elementwise ops after the last dense layer
    output: str


def _pad(n: int) -> int:
    return -(-n // PAD) * PAD


def chain(graph: dict) -> tuple[list, list, list]:
    """``(prefix, [(dense, ops after it)...], suffix)``, or CExportError naming what is not a chain."""
    if len(graph["inputs"]) != 1:
        raise CExportError(f"the int8 C actor takes one input; this graph has {graph['inputs']} (export it in float32)")
    prev = graph["inputs"][0]
    prefix: list[RowOp] = []
    blocks: list[tuple[RowOp, list[RowOp]]] = []
    for op in graph["ops"]:
        if op.ins != [prev]:
            raise CExportError(
                f"the int8 C actor takes a chain of layers; {op.kind} {op.out!r} reads {op.ins} (export it in float32)"
            )
        if op.kind == "dense":
            blocks.append((op, []))
        elif op.kind in ELEMENTWISE:
            (blocks[-1][1] if blocks else prefix).append(op)
        else:
            raise CExportError(f"the int8 C actor does not convert a {op.kind} op ({op.out!r}); export it in float32")
        prev = op.out
    if not blocks:
        raise CExportError("the graph has no dense layer to quantise; export it in float32")
    if prev != graph["output"]:
        raise CExportError(f"the chain ends at {prev!r}, not at the action output {graph['output']!r}")
    for _, between in blocks[:-1]:
        for op in between:
            if op.kind == "binary" and op.const is not None and op.const.ndim:
                raise CExportError(
                    f"between dense layers the int8 C actor folds elementwise ops into one table, which needs "
                    f"scalar constants; {op.out!r} has one per channel (export it in float32)"
                )
    return prefix, [*blocks[:-1], (blocks[-1][0], [])], blocks[-1][1]


def apply(op: RowOp, x: np.ndarray) -> np.ndarray:
    """The float value of an op (float64), for calibration and the tables."""
    if op.kind == "dense":
        assert op.weight is not None and op.bias is not None, "a dense op carries its weight and bias"
        return x @ op.weight.astype(np.float64) + op.bias.astype(np.float64)
    if op.kind == "gelu":
        return 0.5 * x * (1.0 + np.tanh(GELU_K * (x + 0.044715 * x**3)))
    if op.kind == "tanh":
        return np.tanh(x)
    if op.kind == "relu":
        return np.maximum(x, 0.0)
    if op.kind == "copy":
        return x
    if op.kind == "clip":
        return np.clip(x, op.lo, op.hi)
    c = np.asarray(op.const, np.float64)
    a, b = (c, x) if op.const_first else (x, c)
    return {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide}[op.op](a, b)


def _quantize_weight(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[n_in, n_out] float -> (int8 [n_out, n_in], scale [n_out]): symmetric per output channel."""
    amax = np.abs(w).max(axis=0)
    scale = np.where(amax > 0, amax / 127.0, 1.0)
    q = np.clip(np.rint(w / scale), -127, 127).astype(np.int8)
    return np.ascontiguousarray(q.T), scale


def plan(graph: dict, calibration: np.ndarray) -> Plan:
    """Quantise the chain with ``calibration`` observations (rows of the graph's input)."""
    prefix, blocks, suffix = chain(graph)
    x = np.asarray(calibration, np.float64)
    if x.ndim != 2 or len(x) < 2 or x.shape[1] != graph["width"][graph["inputs"][0]]:
        raise CExportError(f"the int8 C actor needs calibration observations of shape (n >= 2, obs_dim); got {x.shape}")
    for op in prefix:
        x = apply(op, x)
    lo, hi = x.min(axis=0), x.max(axis=0)
    flat = hi - lo <= 1e-12 * np.maximum(1.0, np.abs(hi))
    hi = np.where(flat, lo + 1.0, hi)  # a feature constant on the calibration set: any code map will do
    lo32, inv32 = lo.astype(np.float32), (127.0 / (hi - lo)).astype(np.float32)
    step = 1.0 / inv32.astype(np.float64)  # the real value of one code, per feature (what C's map inverts)
    # input: x ~ lo + step a, so x W + b = a (step W) + (lo W + b)
    layers = []
    w_real = blocks[0][0].weight.astype(np.float64) * step[:, None]
    b_real = lo32.astype(np.float64) @ blocks[0][0].weight.astype(np.float64) + blocks[0][0].bias
    in_scale, in_zero = 1.0, 0.0  # activation value = in_scale (code - in_zero)
    for k, (dense, between) in enumerate(blocks):
        if k:
            w_real, b_real = dense.weight.astype(np.float64), dense.bias.astype(np.float64)
        n_in, n_out = w_real.shape
        q, s_w = _quantize_weight(w_real * in_scale)  # real weight per code unit
        qp = np.zeros((n_out, _pad(n_in)), np.int8)
        qp[:, :n_in] = q
        # acc = sum_i a_i q_ij + bias32, real z_j ~ s_w[j] acc; the zero point's share, -zp sum_i q_ij, is in bias32
        zero_share = in_zero * q.astype(np.int64).sum(axis=1)
        bias32 = np.clip(np.rint(b_real / s_w) - zero_share, -(2**30), 2**30).astype(np.int64).astype(np.int32)
        layer = Layer(dense.out, n_in, n_out, qp, bias32, s_w)
        z = apply(dense, x)  # the float pre-activation on the calibration set
        if k == len(blocks) - 1:
            layer.dequant = s_w.astype(np.float32)
        else:
            z_lo, z_hi = min(float(z.min()), 0.0), max(float(z.max()), 0.0)
            s_z = (z_hi - z_lo) / 255.0 if z_hi > z_lo else 1.0
            layer.zero = int(np.clip(np.rint(-128 - z_lo / s_z), -128, 127))
            m = s_w / s_z
            e = int(np.floor(np.log2(m.max()))) + 1  # m < 2^e
            layer.shift = min(62, max(1, 31 - e))
            layer.mult = np.rint(m * 2.0**layer.shift).astype(np.int64)
            if layer.mult.max() >= 2**31:  # rounding up at the top: one bit less
                layer.shift -= 1
                layer.mult = np.rint(m * 2.0**layer.shift).astype(np.int64)
            layer.mult = layer.mult.astype(np.int32)
            values = (np.arange(-128, 128, dtype=np.float64) - layer.zero) * s_z
            for op in between:
                values = apply(op, values)
            lo_v, hi_v = min(float(values.min()), 0.0), max(float(values.max()), 0.0)
            in_scale = (hi_v - lo_v) / CODE_MAX if hi_v > lo_v else 1.0
            in_zero = float(np.rint(-lo_v / in_scale))
            layer.table = np.clip(np.rint(values / in_scale) + in_zero, 0, CODE_MAX).astype(np.uint8)
            layer.between = tuple(between)
            x = z
            for op in between:
                x = apply(op, x)
        layers.append(layer)
    return Plan(prefix, lo32, inv32, layers, suffix, graph["output"])


def _float_op32(op: RowOp, x: np.ndarray) -> np.ndarray:
    """An elementwise op in float32, as the C computes it (tanh and GELU exact here: the C's are within 5e-7)."""
    return apply(op, x.astype(np.float64)).astype(np.float32)


def emulate(p: Plan, obs: np.ndarray) -> np.ndarray:
    """The int8 program's actions for ``obs``, its integers computed exactly as the C computes them."""
    x = np.asarray(obs, np.float32)
    for op in p.prefix:
        x = _float_op32(op, x)
    v = (x - p.lo) * p.inv
    v = np.minimum(np.maximum(v, np.float32(0.0)), np.float32(CODE_MAX))
    a = np.trunc(v + np.float32(0.5)).astype(np.int64)
    for layer in p.layers:
        acc = a @ layer.weight[:, : layer.n_in].astype(np.int64).T + layer.bias.astype(np.int64)
        assert np.abs(acc).max() < 2**31, "the int32 accumulator overflowed"
        if layer.dequant is not None:
            y = acc.astype(np.float32) * layer.dequant
        else:
            assert layer.mult is not None and layer.table is not None
            z = ((acc * layer.mult.astype(np.int64) + (1 << (layer.shift - 1))) >> layer.shift) + layer.zero
            a = layer.table[np.clip(z, -128, 127) + 128].astype(np.int64)
    for op in p.suffix:
        y = _float_op32(op, y)
    return y


_PRELUDE = """\
/* lac_dots(a, w, n, rows, out): out[r] = sum over i < n of a[i] w[r n + i], for activation codes a (0..127) and
 * int8 weight rows w; n is a multiple of 32. Four rows at a time share each load of the codes. */
#if defined(__AVX2__)
#include <immintrin.h>
/* AVX2: vpmaddubsw (code x weight, pairs summed in int16: at most 2 x 127 x 127, never saturating), vpmaddwd by 1 */
static void lac_dots(const uint8_t *a, const int8_t *w, int n, int rows, int32_t *out) {
    const __m256i one = _mm256_set1_epi16(1);
    int r, i;
    for (r = 0; r + 4 <= rows; r += 4) {
        const int8_t *w0 = w + (long)r * n;
        __m256i s0 = _mm256_setzero_si256(), s1 = s0, s2 = s0, s3 = s0;
        __m128i t;
        for (i = 0; i < n; i += 32) {
            const __m256i x = _mm256_loadu_si256((const __m256i *)(const void *)(a + i));
#define LAC_ROW(s, k) s = _mm256_add_epi32(s, _mm256_madd_epi16(_mm256_maddubs_epi16(x, \\
            _mm256_loadu_si256((const __m256i *)(const void *)(w0 + (long)(k) * n + i))), one))
            LAC_ROW(s0, 0);
            LAC_ROW(s1, 1);
            LAC_ROW(s2, 2);
            LAC_ROW(s3, 3);
#undef LAC_ROW
        }
        s0 = _mm256_hadd_epi32(_mm256_hadd_epi32(s0, s1), _mm256_hadd_epi32(s2, s3));
        t = _mm_add_epi32(_mm256_castsi256_si128(s0), _mm256_extracti128_si256(s0, 1));
        _mm_storeu_si128((__m128i *)(void *)(out + r), t);
    }
    for (; r < rows; ++r) {
        const int8_t *w0 = w + (long)r * n;
        __m256i s0 = _mm256_setzero_si256();
        __m128i t;
        for (i = 0; i < n; i += 32)
            s0 = _mm256_add_epi32(s0, _mm256_madd_epi16(_mm256_maddubs_epi16(
                _mm256_loadu_si256((const __m256i *)(const void *)(a + i)),
                _mm256_loadu_si256((const __m256i *)(const void *)(w0 + i))), one));
        t = _mm_add_epi32(_mm256_castsi256_si128(s0), _mm256_extracti128_si256(s0, 1));
        t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0x4e));
        t = _mm_add_epi32(t, _mm_shuffle_epi32(t, 0xb1));
        out[r] = _mm_cvtsi128_si32(t);
    }
}
#elif defined(__ARM_FEATURE_DSP) && defined(__GNUC__)
#include <arm_acle.h>
/* the DSP extension: smlad is two 16-bit multiply-adds; a word's bytes 0 and 2, then (rotated) 1 and 3 */
#define LAC_ROR8(v) (((v) >> 8) | ((v) << 24))
static void lac_dots(const uint8_t *a, const int8_t *w, int n, int rows, int32_t *out) {
    int r, i;
    for (r = 0; r + 4 <= rows; r += 4) {
        const int8_t *w0 = w + (long)r * n;
        int32_t s0 = 0, s1 = 0, s2 = 0, s3 = 0;
        for (i = 0; i < n; i += 4) {
            uint32_t x, y;
            int32_t lo, hi;
            __builtin_memcpy(&x, a + i, 4);
            lo = (int32_t)__uxtb16(x);
            hi = (int32_t)__uxtb16(LAC_ROR8(x));
#define LAC_ROW(s, k) __builtin_memcpy(&y, w0 + (long)(k) * n + i, 4); \\
            s = __smlad(lo, __sxtb16(y), s); s = __smlad(hi, __sxtb16(LAC_ROR8(y)), s)
            LAC_ROW(s0, 0);
            LAC_ROW(s1, 1);
            LAC_ROW(s2, 2);
            LAC_ROW(s3, 3);
#undef LAC_ROW
        }
        out[r] = s0;
        out[r + 1] = s1;
        out[r + 2] = s2;
        out[r + 3] = s3;
    }
    for (; r < rows; ++r) {
        const int8_t *w0 = w + (long)r * n;
        int32_t s0 = 0;
        for (i = 0; i < n; i += 4) {
            uint32_t x, y;
            __builtin_memcpy(&x, a + i, 4);
            __builtin_memcpy(&y, w0 + i, 4);
            s0 = __smlad((int32_t)__uxtb16(x), __sxtb16(y), s0);
            s0 = __smlad((int32_t)__uxtb16(LAC_ROR8(x)), __sxtb16(LAC_ROR8(y)), s0);
        }
        out[r] = s0;
    }
}
#else
/* plain loops: integer sums reassociate, so compilers vectorise them as written (NEON on aarch64) */
static void lac_dots(const uint8_t *a, const int8_t *w, int n, int rows, int32_t *out) {
    int r, i;
    for (r = 0; r < rows; ++r) {
        const int8_t *w0 = w + (long)r * n;
        int32_t s = 0;
        for (i = 0; i < n; ++i) s += (int32_t)a[i] * (int32_t)w0[i];
        out[r] = s;
    }
}
#endif

"""


def _ops_text(ops) -> str:
    return ", ".join(op.kind for op in ops) or "none"


def _layer_c(k: int, layer: Layer, pad: int, cur: str, nxt: str, arrays: list[str]) -> str:
    """Layer ``k``'s C: int8 dot products from the codes ``cur``, then requantised into the codes ``nxt`` (padded to
    ``pad``, the next layer's) through its activation table, or, for the last layer, dequantised to float ``f0``."""
    arrays.append(array_c("int8_t", f"W{k}", layer.weight, per_line=16))
    arrays.append(array_c("int32_t", f"B{k}", layer.bias))
    head = (
        f"    /* {layer.name}: int8 [{layer.n_in} -> {layer.n_out}], codes padded to {layer.n_pad}; "
        f"int32 dot products, "
    )
    if layer.dequant is None:
        assert layer.mult is not None and layer.table is not None
        arrays.append(array_c("int32_t", f"M{k}", layer.mult))
        arrays.append(array_c("uint8_t", f"T{k}", layer.table, per_line=16))
        return f"""\
{head}requantised ((x M{k} >> {layer.shift}) + {layer.zero}), then table T{k} ({_ops_text(layer.between)}) */
    lac_dots({cur}, W{k}, {layer.n_pad}, {layer.n_out}, acc);
    for (j = 0; j < {layer.n_out}; ++j) {{
        int64_t z = (int64_t)(acc[j] + B{k}[j]) * M{k}[j] + ((int64_t)1 << {layer.shift - 1});
        z = (z >> {layer.shift}) + {layer.zero};
        z = z > 127 ? 127 : z;
        {nxt}[j] = T{k}[(z < -128 ? -128 : z) + 128];
    }}
    for (j = {layer.n_out}; j < {pad}; ++j) {nxt}[j] = 0;
"""
    arrays.append(array_c("float", f"D{k}", layer.dequant))
    return f"""\
{head}dequantised per channel to float */
    lac_dots({cur}, W{k}, {layer.n_pad}, {layer.n_out}, acc);
    for (j = 0; j < {layer.n_out}; ++j) f0[j] = (float)(acc[j] + B{k}[j]) * D{k}[j];
"""


def program(graph: dict, calibration: np.ndarray | None) -> dict:
    """The int8 actor's C body, arrays and buffers (the interface of `lac.export.c_actor.generate`)."""
    if calibration is None:
        raise CExportError("the int8 C actor is calibrated on observations: pass calibration (the parity set)")
    p = plan(graph, calibration)
    width = graph["width"]
    n_obs = width[graph["inputs"][0]]
    widest_f = max([n_obs, p.layers[-1].n_out, 4] + [width[op.out] for op in p.prefix + p.suffix])
    widest_q = max(layer.n_pad for layer in p.layers)
    arrays: list[str] = []
    body: list[str] = []
    params = macs = 0
    scratch = False
    src = "obs"
    for k, op in enumerate(p.prefix):  # float ops on the observation: f0 <-> f1
        dst = f"f{k % 2}"
        body.append(elementwise_c(op, 100 + k, src, dst, width[op.out], arrays))
        scratch = scratch or op.kind in ("gelu", "tanh")
        src = dst
    arrays.append(array_c("float", "L0", p.lo))
    arrays.append(array_c("float", "I0", p.inv))
    n0 = p.layers[0].n_pad
    body.append(f"""\
    /* the observation as 7-bit codes: a = round((x - L0) I0), saturating at 0 and 127 (I0 = 127 / range) */
    for (i = 0; i < {n_obs}; ++i) {{
        const float v = ({src}[i] - L0[i]) * I0[i];
        const float c = v > 127.0f ? 127.0f : v;
        qa[i] = (uint8_t)((c < 0.0f ? 0.0f : c) + 0.5f);
    }}
    for (i = {n_obs}; i < {n0}; ++i) qa[i] = 0;
""")
    cur, nxt = "qa", "qb"
    for k, layer in enumerate(p.layers):
        params += layer.n_in * layer.n_out + layer.n_out
        macs += layer.n_in * layer.n_out
        requantised = layer.dequant is None
        body.append(_layer_c(k, layer, p.layers[k + 1].n_pad if requantised else 0, cur, nxt, arrays))
        if requantised:
            cur, nxt = nxt, cur
    src = "f0"
    for k, op in enumerate(p.suffix):
        dst = f"f{(k + 1) % 2}"
        body.append(elementwise_c(op, 200 + k, src, dst, width[op.out], arrays))
        scratch = scratch or op.kind in ("gelu", "tanh")
        src = dst
    act_dim = width[graph["output"]]
    body.append(f"    for (j = 0; j < {act_dim}; ++j) action[j] = {src}[j];\n")
    buffers = (
        f"    float f0[{widest_f}], f1[{widest_f}];\n"
        f"    uint8_t qa[{widest_q}], qb[{widest_q}];\n"
        f"    int32_t acc[{max(layer.n_out for layer in p.layers)}];\n"
        + (f"    float lac_t[{widest_f}];\n" if scratch else "")
        + "    (void)f1;\n    (void)qb;\n"
    )
    figures = {
        "scheme": "int8 weights per output channel, 7-bit activation codes per tensor (per feature at the input), "
        "int32 accumulation, fixed-point requantisation, a 256-entry table per hidden activation; float at the "
        "input map and after the last layer",
        "calibration_observations": len(calibration),
        "layers": [
            {"name": layer.name, "shape": [layer.n_in, layer.n_out], "shift": layer.shift} for layer in p.layers
        ],
    }
    return {
        "arrays": arrays,
        "body": body,
        "buffers": buffers,
        "parameters": params,
        "multiply_adds": macs,
        "prelude": _PRELUDE,
        "int8": figures,
    }


__all__ = ["CODE_MAX", "Layer", "Plan", "chain", "emulate", "plan", "program"]
