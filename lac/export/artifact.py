"""Export a run's actor to a self-describing ONNX or TFLite artifact, refused if it fails parity."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from lac import __version__
from lac.core.atomic import atomic_write_bytes, atomic_write_text
from lac.data.loading import DatasetError
from lac.data.user_data import to_env_action
from lac.export.converters import onnx_from_jax, onnx_int8, tflite_from_jax
from lac.export.gate import (
    ExportError,
    ExportOptions,
    ParityError,
    refuse_a_failed_gate,
    success_gate,
)
from lac.export.parity import TOLERANCE, measure, parity_noise, parity_observations, selection_parity
from lac.run.rundir import RunDir
from lac.runtime.backends import CHECK_NAME, NOISE_NAME, sidecar_path
from lac.runtime.integrity import seal_json, seal_onnx, sha256_bytes
from lac.runtime.litert import LiteRTBackend

FORMAT = "lac-policy"
# 2: the ONNX file ends with a lac_sha256 digest entry; the TFLite description carries its own digest.
FORMAT_VERSION = 2
METADATA_KEY = "lac_policy"
INPUT_NAME, OUTPUT_NAME = "observation", "action"


def _space(meta_space: dict | None, dim: int) -> dict:
    if meta_space is None:
        return {"shape": [dim], "dtype": "float32", "low": [-np.inf] * dim, "high": [np.inf] * dim}
    return {
        "shape": list(meta_space["shape"]),
        "dtype": "float32",
        "low": meta_space["low"],
        "high": meta_space["high"],
    }


def _actor_fn(run, state, act_space: dict) -> Callable:
    """The deployed inference with its parameters baked in: ``obs -> action``, or ``(obs, noise) -> action``
    for a family that draws noise (the noise is a graph input), in the action space's own units.

    The actor's tanh output is clipped to [-1, 1] (a no-op in JAX, but engines' Tanh kernels may
    round to 1.0000001), then mapped affinely onto the action Box (identity for [-1, 1], as OGBench's).
    IDQL's and CAC's graphs hold their critic.
    """
    import jax.numpy as jnp  # (the train extra: JAX only where the training side runs)

    policy = run.agent.policy(jax.device_get(state))
    lo, hi = act_space["low"], act_space["high"]
    if not run.agent.family.noise_shape():
        return lambda obs: to_env_action(jnp.clip(policy(obs), -1.0, 1.0), lo, hi)
    return lambda obs, noise: to_env_action(jnp.clip(policy(obs, noise), -1.0, 1.0), lo, hi)


def _scored_fn(run, state, act_space: dict) -> Callable:
    """``(obs, noise) -> (B, N*A + N)``: a ranking family's candidates (in the Box's units) and their scores,
    the deployed graph before its selection (what ``selection_parity`` explains flips with)."""
    import jax.numpy as jnp  # (the train extra: JAX only where the training side runs)

    scored = run.agent.scored_policy(jax.device_get(state))

    def fn(obs, noise):
        cand, scores = scored(obs, noise)
        cand = to_env_action(jnp.clip(cand, -1.0, 1.0), act_space["low"], act_space["high"])
        return jnp.concatenate([cand.reshape(cand.shape[0], -1), scores], axis=-1)

    return fn


def with_input_check(act: Callable) -> Callable:
    """``obs -> (action, check)``: ``check = sum(obs - obs)`` per row is 0 iff the row is finite.

    The runtime reads this one number instead of scanning the observation in Python (about 1.5 us
    of a 10 us call); IEEE arithmetic keeps the compilers from folding ``x - x`` to 0.
    """
    import jax.numpy as jnp  # (the train extra: JAX only where the training side runs)

    def act_checked(obs, *noise):
        return act(obs, *noise), jnp.sum(obs - obs, axis=-1)

    return act_checked


# ---- converters ------------------------------------------------------------------------------


def _inputs(obs_dim: int, noise_shape: tuple, batch) -> tuple[list, list]:
    shapes, names = [(batch, obs_dim)], [INPUT_NAME]
    if noise_shape:
        shapes.append((batch, *noise_shape))
        names.append(NOISE_NAME)
    return shapes, names


def to_onnx_bytes(act: Callable, obs_dim: int, opset: int, noise_shape: tuple = ()) -> bytes:
    """Dynamic batch; inputs ``observation`` (and ``noise``), outputs ``action`` and ``input_check``."""
    shapes, names = _inputs(obs_dim, noise_shape, "B")
    return onnx_from_jax(with_input_check(act), shapes, names, [OUTPUT_NAME, CHECK_NAME], opset=opset)


def _onnx_runner(model: bytes) -> Callable:
    import onnxruntime as ort  # (deferred: the engine loads only where a policy is served)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])

    def run(x, z=None):
        feed = {INPUT_NAME: np.ascontiguousarray(x, np.float32)}
        if z is not None:
            feed[NOISE_NAME] = np.ascontiguousarray(z, np.float32)
        return sess.run([OUTPUT_NAME], feed)[0]

    return run


def with_onnx_metadata(model: bytes, metadata: dict) -> bytes:
    import onnx  # (the export extra)

    proto = onnx.load_from_string(model)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata)
    proto.producer_name = "lac-rl"
    proto.producer_version = __version__
    return proto.SerializeToString()


def to_tflite_bytes(
    act: Callable, obs_dim: int, calibration: np.ndarray | None = None, noise_shape: tuple = ()
) -> bytes:
    """A static batch-1 graph (LiteRT resizes it for batches): 8 operators for an MLP, no shape arithmetic.

    Float graphs carry the ``input_check`` output; an int8 one does not (quantizing the input first
    would turn NaN into a number), and the runtime checks its input in Python.
    """
    fn = act if calibration is not None else with_input_check(act)
    # A generative family's graph is converted with a polymorphic batch: its time inputs and candidate
    # broadcasts would otherwise be baked in as batch-1 constants that LiteRT cannot resize.
    shapes, names = _inputs(obs_dim, noise_shape, None if noise_shape else 1)
    return tflite_from_jax(fn, shapes, names, calibration=calibration)


def _tflite_runner(model: bytes) -> Callable:
    backend = LiteRTBackend(model, threads=1)
    return backend.run


# ---- the export ------------------------------------------------------------------------------


def default_artifact_path(run_dir: Path, fmt: str, quantize: str | None = None, inference: dict | None = None) -> Path:
    """policy.<fmt>, policy.int8.<fmt>, or with other inference settings e.g. policy.num_samples-1.<fmt>."""
    tag = ".".join(f"{k}-{v}" for k, v in sorted((inference or {}).items()) if v is not None)
    parts = [p for p in ("policy", quantize, tag) if p]
    return Path(run_dir) / f"{'.'.join(parts)}.{fmt}"


def _convert(
    act: Callable,
    fmt: str,
    obs_dim: int,
    opset: int,
    calibration: np.ndarray | None = None,
    float_model: bytes | None = None,
    noise_shape: tuple = (),
) -> tuple[bytes, Callable]:
    """Model bytes and a batch runner; int8 when ``calibration`` is given (ONNX quantizes ``float_model``)."""
    if fmt == "onnx":
        if calibration is None:
            model = to_onnx_bytes(act, obs_dim, opset, noise_shape)
        else:
            assert float_model is not None, "int8 ONNX quantizes the float model: pass float_model"
            model = onnx_int8(float_model, calibration, INPUT_NAME)
        return model, _onnx_runner(model)
    model = to_tflite_bytes(act, obs_dim, calibration, noise_shape)
    return model, _tflite_runner(model)


def calibration_observations(dataset_obs, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, str]:
    """int8 calibration set: the parity set's distribution (dataset + in-box random observations), another seed.

    Dataset-only calibration clips the random half's range and triples the worst action error.
    """
    return parity_observations(dataset_obs, low, high, n=1024, seed=1)


@dataclass
class _Actor:
    """A run's actor as the export sees it: the restored run, the jitted reference and the parity set."""

    run: Any
    state: Any
    step: int
    checkpoint: Path
    obs_space: dict
    act_space: dict
    act: Callable  # the deployed inference, parameters baked in (what the converters trace)
    reference: Callable  # the same on JAX, numpy out
    dataset_obs: np.ndarray | None
    obs: np.ndarray  # the parity set
    obs_source: str
    noise: np.ndarray | None


def restore_actor(
    run_dir: Path, checkpoint_file: str | Path | None, inference: dict | None, opts: ExportOptions
) -> _Actor:
    """The run's latest (or given) checkpoint, its recorded spaces and the parity set (checks what exports)."""
    from lac.run.train import restore  # (the training side, JAX: only where it is used)

    run, state, step, ckpt_path = restore(run_dir, checkpoint_file, make_env=False, inference=inference)
    obs_dim, act_dim = run.agent.obs_dim, run.agent.act_dim
    # The spaces were recorded at training time (restore() builds no env).
    trained = json.loads(RunDir(run_dir).metadata_file.read_text())
    act_space = _space(trained.get("action_space"), act_dim)
    obs_space = _space(trained.get("observation_space"), obs_dim)
    if not (np.all(np.isfinite(act_space["low"])) and np.all(np.isfinite(act_space["high"]))):
        raise ExportError(
            f"the action space [{act_space['low']}, {act_space['high']}] is unbounded; the actor's "
            f"tanh output maps onto a bounded Box only"
        )
    family = run.agent.family
    if opts.quantize and family.noise_shape():
        raise ExportError(f"int8 export covers the deterministic family; {family.name} exports in float32")
    act = _actor_fn(run, state, act_space)
    jitted = jax.jit(act)
    try:
        dataset_obs = run.train_data.observations
    except (AttributeError, DatasetError):
        dataset_obs = None
    low, high = np.asarray(obs_space["low"], float), np.asarray(obs_space["high"], float)
    obs, source = parity_observations(dataset_obs, low, high, n=opts.parity_n)
    noise = parity_noise(len(obs), tuple(family.noise_shape()))
    return _Actor(
        run, state, int(step), ckpt_path, obs_space, act_space, act, lambda *x: np.asarray(jitted(*x)),
        dataset_obs, obs, source, noise,
    )  # fmt: skip


def _float_artifact(
    a: _Actor, fmt: str, opset: int, opts: ExportOptions, what: str
) -> tuple[bytes, Callable, dict, float]:
    """The float graph, its runner, its parity record and the seconds its conversion took, past the parity gate
    against JAX (else `ParityError`)."""
    family = a.run.agent.family
    noise_shape = tuple(family.noise_shape())
    t0 = time.time()
    model, runner = _convert(a.act, fmt, a.run.agent.obs_dim, opset, noise_shape=noise_shape)
    seconds = time.time() - t0
    parity = measure(a.reference, runner, a.obs, noise=a.noise)
    # a sampler that divides by sqrt(alpha_t) (IDQL's) amplifies the engines' float32 rounding by its gain
    gain = float(family.traits.rounding_gain)
    tol = TOLERANCE[fmt] * gain if opts.tolerance is None else float(opts.tolerance)
    parity.update(tolerance=tol, source=a.obs_source)
    if gain != 1.0 and opts.tolerance is None:
        parity["tolerance_gain"] = gain
    passed = parity["max_abs"] <= tol
    if not passed and family.traits.ranks_at_inference and a.noise is not None:  # a flip at a near-tie of two scores?
        scored = _scored_fn(a.run, a.state, a.act_space)
        _, scored_runner = _convert(scored, fmt, a.run.agent.obs_dim, opset, noise_shape=noise_shape)
        parity["selection"] = selection_parity(
            a.reference, runner, jax.jit(scored), scored_runner, a.obs, a.noise, a.run.agent.act_dim, tol
        )
        passed = parity["selection"]["passed"]
    if not passed:
        raise ParityError(f"{what} failed parity: {_parity_summary(parity, tol)}; no artifact was written")
    return model, runner, parity, seconds


def _parity_summary(parity: dict, tol: float) -> str:
    sel = parity.get("selection")
    return (
        f"max |exported - JAX| = {parity['max_abs']:.3g} > {tol:g} "
        f"(batch 64: max {parity['batch_64']['max_abs']:.3g}, mean {parity['batch_64']['mean_abs']:.3g}; "
        f"batch 1: max {parity['batch_1']['max_abs']:.3g}, mean {parity['batch_1']['mean_abs']:.3g})"
    ) + (
        ""
        if sel is None
        else f"; candidates max {sel['candidates_max_abs']:.3g}, scores max {sel['scores_max_abs']:.3g} "
        f"(scale {sel['scores_scale']:.3g}), {sel['unexplained_flips']} of {sel['flips']} differing actions "
        f"not a near-tie of scores"
    )


def _int8_artifact(
    a: _Actor, fmt: str, opset: int, float_model: bytes, float_runner: Callable, parity: dict, opts: ExportOptions,
    what: str,
) -> tuple[bytes, dict, dict, float]:  # fmt: skip
    """The int8 graph, its parity and quantization records and its conversion's seconds, past the success gate
    against the float artifact (else `QuantizationGateError`)."""
    low, high = np.asarray(a.obs_space["low"], float), np.asarray(a.obs_space["high"], float)
    calib, calib_source = calibration_observations(a.dataset_obs, low, high)
    t0 = time.time()
    model, runner = _convert(a.act, fmt, a.run.agent.obs_dim, opset, calibration=calib, float_model=float_model)
    seconds = time.time() - t0
    error = measure(a.reference, runner, a.obs)
    error.update(source=a.obs_source)
    gate = success_gate(float_runner, runner, a.run.metadata["env_id"], opts)
    quantization = {
        "scheme": "int8",
        "recipe": _INT8_RECIPE[fmt],
        "calibration": calib_source,
        "float_parity": parity,
        "action_error": error,
        "gate": gate,
    }
    refuse_a_failed_gate(gate, error, what, "no artifact was written")
    parity = {**error, "tolerance": None, "gated_by": "success (see quantization.gate)"}
    return model, parity, quantization, seconds


def export_policy(
    run_dir: str | Path,
    fmt: str = "onnx",
    out: str | Path | None = None,
    options: ExportOptions | None = None,
    *,
    opset: int = 20,
    checkpoint_file: str | Path | None = None,
    inference: dict | None = None,
) -> tuple[Path, dict]:
    """Export the actor of a run's latest (or given) checkpoint to a self-describing ONNX or TFLite artifact.

    Float artifacts must match the JAX actor within ``options.tolerance`` (the parity gate). With
    ``options.quantize="int8"`` the float graph is built and parity-checked first, then quantized with
    observations from the run's own data; the int8 artifact's action error against JAX is recorded, and it
    is written only if its success over ``options.gate_episodes`` seeded episodes is at most
    ``options.max_success_drop`` below the float artifact's on the same episodes.

    Args:
        run_dir: A training run's directory.
        fmt: ``onnx`` or ``tflite``.
        out: Where to write it (default: ``policy.onnx``, ``policy.tflite``, ``policy.int8.onnx`` ... in the run).
        options: The gates and the quantization ([`ExportOptions`][lac.export.gate.ExportOptions]).
        opset: The ONNX opset.
        checkpoint_file: A checkpoint of the run other than its latest.
        inference: The family's inference settings other than the trained ones (``num_samples``,
            ``consistency_sample_steps``; ``lac export --num-samples``).

    Returns:
        ``(path, metadata)``: the written artifact and its description (the metadata ``lac.load`` reads).

    Raises:
        ExportError: An unknown format, a run that cannot be exported, or options that do not apply.
        ParityError: The converted graph's actions differ from the JAX actor's past the tolerance (nothing
            written).
        QuantizationGateError: The int8 artifact loses more success than allowed (nothing written).
    """
    opts = options or ExportOptions()
    if fmt not in TOLERANCE:
        raise ExportError(f"unknown format {fmt!r}; choose onnx or tflite")
    run_dir = Path(run_dir)
    a = restore_actor(run_dir, checkpoint_file, inference, opts)
    payload, metadata = build_artifact(a, fmt, opts, opset, inference, f"{fmt} export of {run_dir}")
    path = Path(out) if out is not None else default_artifact_path(run_dir, fmt, opts.quantize, inference)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, payload)
    if fmt == "tflite":
        atomic_write_text(sidecar_path(path), json.dumps(seal_json(metadata), indent=2) + "\n")
    return path, metadata


def build_artifact(
    a: _Actor, fmt: str, opts: ExportOptions, opset: int, inference: dict | None, what: str
) -> tuple[bytes, dict]:
    """The artifact file's bytes (an ONNX graph carries its sealed description; a TFLite model's goes beside it) and
    its description, past the parity gate and, for int8, the success gate."""
    model, runner, parity, seconds = _float_artifact(a, fmt, opset, opts, what)
    quantization = None
    if opts.quantize:
        model, parity, quantization, more = _int8_artifact(a, fmt, opset, model, runner, parity, opts, f"int8 {what}")
        seconds += more
    metadata = _metadata(a, fmt, parity, round(seconds, 2), opts.quantize, inference)
    if quantization is not None:
        metadata["quantization"] = quantization
    if fmt == "onnx":
        metadata["opset"] = opset
        return seal_onnx(with_onnx_metadata(model, metadata)), metadata
    metadata["sha256"] = sha256_bytes(model)
    return model, metadata


def _metadata(a: _Actor, fmt: str, parity: dict, seconds: float, quantize: str | None, inference: dict | None) -> dict:
    """The artifact's description: what it is, what it was trained as, its spaces and its gate's figures."""
    from lac.run import checkpoint as ckpt  # (the training side, JAX: only where it is used)

    run, family = a.run, a.run.agent.family
    noise_shape = tuple(family.noise_shape())
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "artifact": fmt,
        "package_version": __version__,
        "env_id": run.metadata["env_id"],
        "dataset": run.cfg.dataset or run.cfg.env,
        "preset": run.cfg.preset,
        "actor_hidden": list(run.cfg.actor_hidden),
        "family": family.name,
        "steps_at_inference": int(family.traits.steps_at_inference),
        "noise": {
            "input_name": NOISE_NAME,
            "shape": list(noise_shape),
            "distribution": "standard normal",
            "generator": "numpy.random.default_rng(seed).standard_normal(dtype=float32)",
        }
        if noise_shape
        else None,
        "critic_in_graph": bool(family.traits.ranks_at_inference),
        # inference settings other than the trained ones (lac export --num-samples/--consistency-sample-steps)
        "inference": {k: v for k, v in (inference or {}).items() if v is not None} or None,
        "training_step": a.step,
        "checkpoint": a.checkpoint.name,
        "checkpoint_sha256": ckpt.digest(a.checkpoint),
        "observation_space": a.obs_space,
        "action_space": a.act_space,
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        # a quantized graph's check reads the quantized input (NaN becomes a number): int8 is checked in Python
        "input_check_output": None if quantize else CHECK_NAME,
        "precision": quantize or "float32",
        "parity": parity,
        "conversion_seconds": seconds,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


_INT8_RECIPE = {
    "onnx": "onnxruntime.quantization.quantize_static: QDQ, uint8 activations, per-channel int8 weights, "
    "Gemm/MatMul only, MinMax calibration",
    "tflite": "TFLite converter full-integer (TFLITE_BUILTINS_INT8), float32 input/output, representative "
    "dataset of single observations",
}
