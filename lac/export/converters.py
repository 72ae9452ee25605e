"""JAX function -> ONNX (jax2onnx) and -> TFLite (jax2tf, SavedModel, TFLite converter) bytes.

LAC actors and the latency harness's reference actors go through these same two functions.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from lac.core.errors import UserError


def onnx_from_jax(
    fn: Callable,
    input_shapes: Sequence[tuple],
    input_names: Sequence[str],
    output_name: str | Sequence[str] = "action",
    opset: int = 20,
    model_name: str = "lac_actor",
) -> bytes:
    """float32 ONNX; a string in a shape (e.g. ``("B", 55)``) is a dynamic axis.

    Opset 20 has a Gelu operator: each tanh-GELU is one node instead of nine elementwise ones
    (ONNX Runtime runs the [256]x2 actor in about half the time at batch 1).
    """
    from jax2onnx import to_onnx  # (the export extra)

    names = [output_name] if isinstance(output_name, str) else list(output_name)
    model = to_onnx(
        fn, list(input_shapes), model_name=model_name, opset=opset, input_names=list(input_names), output_names=names
    )
    return model.SerializeToString()


def _tensorflow():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # TensorFlow's C++ start-up chatter
    logging.getLogger("absl").setLevel(logging.ERROR)  # "unsaved custom gradients": we never take gradients
    try:
        import tensorflow as tf  # (the tflite extra)
        from jax.experimental import jax2tf  # (the train extra: JAX only where the training side runs)
    except ImportError as e:
        raise UserError("TFLite export needs TensorFlow: pip install 'lac-rl[tflite]'") from e
    return tf, jax2tf


@contextlib.contextmanager
def saved_model_from_jax(fn: Callable, input_shapes: Sequence[tuple], input_names: Sequence[str]) -> Iterator[str]:
    """A jax2tf SavedModel of ``fn`` in a temporary directory, for the block's duration.

    A ``None`` in a shape is a polymorphic axis; fully static shapes give the leanest graph.
    """
    tf, jax2tf = _tensorflow()
    static = all(d is not None for s in input_shapes for d in s)
    poly = None if static else ["(" + ", ".join("b" if d is None else "_" for d in s) + ")" for s in input_shapes]
    sig = [tf.TensorSpec(list(s), tf.float32, name=n) for s, n in zip(input_shapes, input_names)]
    tf_fn = tf.function(jax2tf.convert(fn, polymorphic_shapes=poly), autograph=False, input_signature=sig)
    module = tf.Module()
    module.f = tf_fn
    with tempfile.TemporaryDirectory(prefix="lac-savedmodel-") as d:
        tf.saved_model.save(module, d, signatures=tf_fn.get_concrete_function())
        yield d


def tflite_from_jax(
    fn: Callable, input_shapes: Sequence[tuple], input_names: Sequence[str], calibration: np.ndarray | None = None
) -> bytes:
    """TFLite bytes of ``fn``: float32, or full-integer int8 with float32 input/output when ``calibration``
    (observations, one row per representative sample) is given.

    A model converted at a static batch of 1 is 8 operators for an MLP actor (the polymorphic one
    carries shape arithmetic around every layer) and LiteRT resizes it to any batch at run time.
    """
    tf, _ = _tensorflow()
    with saved_model_from_jax(fn, input_shapes, input_names) as d:
        conv = tf.lite.TFLiteConverter.from_saved_model(d)
        if calibration is not None:
            calib = np.ascontiguousarray(calibration, np.float32)
            conv.optimizations = [tf.lite.Optimize.DEFAULT]
            # One sample per call: a static [1, obs_dim] model takes no other batch.
            conv.representative_dataset = lambda: ([calib[i : i + 1]] for i in range(len(calib)))
            conv.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
        return conv.convert()


@contextlib.contextmanager
def _quiet_root_logger():
    """onnxruntime.quantization logs to the root logger (installing a stderr handler on it); undo both."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)
        root.handlers[:] = handlers
        root.setLevel(level)


def onnx_int8(model: bytes, calibration: np.ndarray, input_name: str, batch: int = 64) -> bytes:
    """Static int8 quantization with ONNX Runtime's tools: QDQ, uint8 activations, per-channel int8 weights.

    Only Gemm/MatMul are quantized (the elementwise GELU and tanh stay float). uint8 activations:
    ONNX Runtime's CPU kernels fuse QDQ around Gemm for them, not for int8 activations (13x slower
    here). No pre-processing: jax2onnx's graph already carries the shapes it needs.
    """
    import onnx  # (the export extra)
    from onnxruntime.quantization import (  # (deferred: the engine loads only where a policy is served)
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    calib = np.ascontiguousarray(calibration, np.float32)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._batches = iter([calib[i : i + batch] for i in range(0, len(calib), batch)])

        def get_next(self):
            x = next(self._batches, None)
            return None if x is None else {input_name: x}

    with tempfile.TemporaryDirectory(prefix="lac-int8-") as d, _quiet_root_logger():
        out = Path(d) / "int8.onnx"
        # A fresh proto: quantize_static rewrites the one it is given.
        quantize_static(
            onnx.load_from_string(model),
            str(out),
            Reader(),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Gemm", "MatMul"],
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )
        return out.read_bytes()
