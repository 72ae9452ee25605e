"""ONNX actor graph -> a dependency-free C99 source and header (``lac export --format c``); the graph is read
by `lac.export.onnx_graph`.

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
  `lac.export.c_int8` (int8 weights and activation codes, int32 dot products, requantisation between layers).

The source ends with a ``lac_sha256`` comment over every byte before it; the description records the
header's digest, so a loader verifies both files.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from lac.export.c_float import TANH_CLAMP, TANH_MAX_ABS_ERROR, float_program, prelude_c
from lac.export.onnx_graph import SUPPORTED_OPS, CExportError, read_graph
from lac.runtime.integrity import seal_c

GENERATOR_VERSION = "3"  # 2: GELU and Tanh as vectorisable passes; 3: the full int8 actor, split action layer
DEFAULT_BLOCK = 64  # output channels per packed block: SIMD hosts (16 suits a Cortex-M; docs/edge.md)
# lac export --target: the float32 layout's block where the actor will run. 64 outputs are eight AVX2 or sixteen
# NEON accumulators; on a Cortex-M4F 16 keep theirs in the FPU's registers (2.6 instructions per multiply-add
# against 4.5 at 64, benchmarks/edge_targets.py).
TARGET_BLOCK = {"host": 64, "aarch64": 64, "cortex-m": 16}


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
    of `lac.export.c_int8`, whose ranges come from ``calibration`` (observations, rows of the graph's input).
    """
    if precision not in ("float32", "int8"):
        raise CExportError(f"unknown precision {precision!r}; choose float32 or int8")
    if block < 4 or block % 4:
        raise CExportError(f"block must be a positive multiple of 4, got {block}")
    graph = read_graph(model)
    if precision == "int8":
        from lac.export.c_int8 import program  # the full int8 path

        prog = program(graph, calibration)
    else:
        prog = float_program(graph, block)
    desc = _describe(description, graph, prog, precision, block, header_name)
    header = _header_c(desc, graph, precision)
    desc["c"]["header_sha256"] = hashlib.sha256(header.encode()).hexdigest()
    source = seal_c(_source_c(desc, graph, prog, header_name, precision, block))
    c = desc["c"]
    info = {
        "parameters": c["parameters"],
        "multiply_adds": c["multiply_adds"],
        "obs_dim": c["obs_dim"],
        "act_dim": c["act_dim"],
        "extra_inputs": c["extra_inputs"],
        "description": desc,
    }
    return source, header, info


def _describe(description: dict, graph: dict, prog: dict, precision: str, block: int, header_name: str) -> dict:
    """The artifact's description with the generator's record (``c``) added: sizes, counts, settings."""
    width, inputs = graph["width"], graph["inputs"]
    desc = dict(description)
    desc["c"] = {
        "generator_version": GENERATOR_VERSION,
        "precision": precision,
        "block": int(block),
        "obs_dim": int(width[inputs[0]]),
        "act_dim": int(width[graph["output"]]),
        "parameters": int(prog["parameters"]),
        "multiply_adds": int(prog["multiply_adds"]),
        "header": header_name,
        "extra_inputs": {name: width[name] for name in inputs[1:]},
        "tanh": {"clamp": TANH_CLAMP, "max_abs_error": TANH_MAX_ABS_ERROR},
        **({"int8": prog["int8"]} if "int8" in prog else {}),
    }
    return desc


def _extra_args(graph: dict) -> str:
    """The actor's inputs beyond the observation, as C parameters."""
    return "".join(f", const float *in{k + 1}" for k in range(len(graph["inputs"]) - 1))


def _header_c(desc: dict, graph: dict, precision: str) -> str:
    """The header: the spaces in a comment, the sizes as macros, the four functions' prototypes."""
    guard = "LAC_POLICY_H"
    c = desc["c"]
    extra_args = _extra_args(graph)
    space = lambda s: json.dumps(s, separators=(",", ":"))  # noqa: E731
    return f"""\
/* LAC policy actor: generated by lac export --format c (generator {GENERATOR_VERSION}); do not edit.
 * env {desc.get("env_id")}, preset {desc.get("preset")}, step {desc.get("training_step")}, {precision} weights.
 * Source artifact sha256: {desc.get("source_sha256", "unknown")}
 * Observation space: {space(desc.get("observation_space"))}
 * Action space: {space(desc.get("action_space"))}
 * C99, no heap, no global mutable state, no library calls: safe from any number of threads. */
#ifndef {guard}
#define {guard}

#define LAC_OBS_DIM {c["obs_dim"]}
#define LAC_ACT_DIM {c["act_dim"]}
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
long lac_act_batch(const float *obs, float *action, long n{extra_args});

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


def _source_c(desc: dict, graph: dict, prog: dict, header_name: str, precision: str, block: int) -> str:
    """The source (before its seal): the program's prelude and arrays, the description, the four functions."""
    width, extra = graph["width"], graph["inputs"][1:]
    c = desc["c"]
    obs_dim, act_dim, params, macs = c["obs_dim"], c["act_dim"], c["parameters"], c["multiply_adds"]
    extra_args = _extra_args(graph)
    extra_call = "".join(f", in{k + 1} + r * {width[name]}" for k, name in enumerate(extra))
    refuse = " || ".join(
        [f"lac_nonfinite(obs, {obs_dim})"]
        + [f"lac_nonfinite(in{k + 1}, {width[name]})" for k, name in enumerate(extra)]
    )
    description_text = json.dumps(desc, sort_keys=True, default=_json_default)
    return f"""\
/* LAC policy actor: generated by lac export --format c (generator {GENERATOR_VERSION}); do not edit.
 * {params} parameters, {macs} multiply-adds per action, {precision} weights in blocks of {block} outputs.
 * Header {header_name} sha256: {c["header_sha256"]} */
#include <stdint.h>
#include "{header_name}"

{prog.get("prelude", "") + prelude_c()}
{"".join(prog["arrays"])}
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
{prog["buffers"]}    int i, j, o;
    if ({refuse}) {{
        lac_bits nan;
        nan.u = 0x7fc00000u;
        for (j = 0; j < {act_dim}; ++j) action[j] = nan.f;
        return 1;
    }}
    (void)i;
    (void)o;
{"".join(prog["body"])}    return 0;
}}

long lac_act_batch(const float *obs, float *action, long n{extra_args}) {{
    long r, refused = 0;
    for (r = 0; r < n; ++r) refused += lac_act(obs + r * {obs_dim}, action + r * {act_dim}{extra_call});
    return refused;
}}
"""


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
    "TARGET_BLOCK",
    "CExportError",
    "generate",
    "read_graph",
]
