"""The batch-1 latency harness (Appendix B protocol): warm-up, then timed calls, one loop for all graphs.

Graphs compared in one run are timed in interleaved rounds: each round gives every graph a warm-up and its slice of
the measured calls in turn, so a change in the machine's load during the run falls on all of them alike.

JAX-free: it times ONNX Runtime and LiteRT sessions and the native C actor; the ``lac bench`` command adds
a JAX runner.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from importlib.metadata import version
from typing import Any

import numpy as np

from lac.runtime.backends import keep_alive
from lac.runtime.native import NativeBackend


@dataclass(frozen=True)
class Protocol:
    warmup: int = 100
    iters: int = 10_000
    threads: int = 1
    batch: int = 1
    rounds: int = 10

    def validate(self) -> Protocol:
        if min(self.iters, self.threads, self.batch, self.rounds) < 1 or self.warmup < 0 or self.rounds > self.iters:
            raise ValueError(
                f"invalid protocol {asdict(self)}: warmup >= 0, iters >= 1, threads >= 1, batch >= 1, "
                "1 <= rounds <= iters"
            )
        return self


def time_interleaved(
    calls: Sequence[Callable[[], object]], protocol: Protocol, progress: Callable[[int], None] | None = None
) -> list[np.ndarray]:
    """Per-call wall times in seconds of each of ``calls``, ``protocol.iters`` apiece, measured in
    ``protocol.rounds`` rounds; in each round every call in turn gets ``protocol.warmup`` untimed calls and its
    slice of the timed ones."""
    protocol.validate()
    slices = np.diff(np.linspace(0, protocol.iters, protocol.rounds + 1).astype(int))
    chunk = max(1, protocol.iters // 100)
    clock = time.perf_counter_ns
    out = [np.empty(protocol.iters, dtype=np.float64) for _ in calls]
    start = 0
    for size in slices:
        for call, times in zip(calls, out):
            for _ in range(protocol.warmup):
                call()
            for i in range(start, start + size):
                t0 = clock()
                call()
                times[i] = clock() - t0
                if progress is not None and (i + 1) % chunk == 0:
                    progress(chunk)
        start += size
    if progress is not None and protocol.iters % chunk:
        progress(len(calls) * (protocol.iters % chunk))
    return [t * 1e-9 for t in out]


def time_calls(
    call: Callable[[], object], protocol: Protocol, progress: Callable[[int], None] | None = None
) -> np.ndarray:
    """Per-call wall time in seconds of ``call()`` over ``protocol.iters`` calls after the warm-up (one graph
    alone: one round)."""
    return time_interleaved([call], replace(protocol, rounds=1), progress)[0]


def summarize(seconds: np.ndarray, batch: int = 1) -> dict:
    """mean, p50, p90, p99 (ms per call) and per-action mean."""
    ms = seconds * 1e3
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {
        "mean_ms": float(ms.mean()),
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "std_ms": float(ms.std()),
        "min_ms": float(ms.min()),
        "per_action_mean_ms": float(ms.mean() / batch),
        "iters": len(ms),
    }


def onnx_runner(model: bytes, inputs: Sequence[np.ndarray], threads: int = 1) -> Callable[[], object]:
    import onnxruntime as ort  # (deferred: the engine loads only where a policy is served)

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    feed = {i.name: x for i, x in zip(sess.get_inputs(), inputs)}
    names = [sess.get_outputs()[0].name]
    run = sess.run
    return lambda: run(names, feed)


def tflite_runner(model: bytes, inputs: Sequence[np.ndarray], threads: int = 1) -> Callable[[], object]:
    from ai_edge_litert.interpreter import Interpreter  # (the litert extra)

    interp = Interpreter(model_content=model, num_threads=threads)
    details = interp.get_input_details()
    if len(inputs) == 2 and len(details) == 2 and "noise" in details[0]["name"]:
        inputs = inputs[::-1]  # a LAC artifact's inputs are (observation, noise); the converter may reorder them
    for d, x in zip(details, inputs):
        if tuple(d["shape"]) != x.shape:
            interp.resize_tensor_input(d["index"], list(x.shape))
    interp.allocate_tensors()
    idx = [d["index"] for d in interp.get_input_details()]
    out = interp.get_output_details()[0]["index"]

    def call() -> np.ndarray:
        for i, x in zip(idx, inputs):
            interp.set_tensor(i, x)
        interp.invoke()
        return interp.get_tensor(out)

    return keep_alive(call, model)  # the interpreter reads from this buffer


def native_runner(path: str | os.PathLike[str], inputs: Sequence[np.ndarray]) -> Callable[[], object]:
    """The C actor's own function (``lac_act``, or ``lac_act_batch`` for a batch) on bound buffers, through ctypes.

    ``path``: a ``.c`` actor (compiled into the native cache on first use) or a built library with its record.
    """
    backend = NativeBackend.from_path(path)
    x = np.ascontiguousarray(inputs[0], np.float32)
    y = np.empty((x.shape[0], backend.act_dim), np.float32)
    px, py = x.ctypes.data, y.ctypes.data
    call: Callable[[], object]
    if x.shape[0] == 1:
        act = backend._act
        call = lambda: act(px, py)  # noqa: E731
    else:
        batch, n = backend._batch, x.shape[0]
        call = lambda: batch(px, py, n)  # noqa: E731
    return keep_alive(call, backend, x, y)  # C writes at the addresses px, py


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {"python": platform.python_version(), "numpy": np.__version__}
    for mod in ("onnxruntime", "ai_edge_litert", "jax", "jaxlib", "jax2onnx", "tensorflow"):
        try:
            versions[mod] = version(mod.replace("_", "-"))
        except Exception:
            continue
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "versions": versions}
