"""Inference engines behind one small interface: ``run(x[B, obs_dim] float32) -> [B, act_dim]``.

ONNX Runtime (base install) here, with what every backend shares (``PerThread``, the artifact's sidecar and file
readers); LiteRT in lac.runtime.litert, the C library in lac.runtime.native.
"""

from __future__ import annotations

import json
import math
import os
import threading
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from lac.runtime.integrity import IntegrityError, onnx_digest_state

METADATA_KEY = "lac_policy"

Act1 = Callable[..., np.ndarray | None]
"""A batch-1 call path: ``act1(obs)`` (``act1(obs, noise)`` for a stochastic actor) -> action, or None."""


class BackendError(Exception):
    """A model file the engine cannot use; the message names the file."""


def sidecar_path(tflite_path: str | os.PathLike[str]) -> Path:
    """The JSON description beside a ``.tflite`` file."""
    return Path(str(tflite_path) + ".json")


CHECK_NAME = "input_check"  # optional second output: sum(obs - obs) per row, 0 iff the row is finite
NOISE_NAME = "noise"  # second input of a stochastic family's graph: standard-normal noise per observation

_F = TypeVar("_F", bound=Callable[..., object])
_KEPT: weakref.WeakKeyDictionary[Callable[..., object], tuple[object, ...]] = weakref.WeakKeyDictionary()


def keep_alive(fn: _F, *objects: object) -> _F:
    """``fn`` itself, with ``objects`` held for as long as ``fn`` lives (buffers an engine reads by address, the
    bindings that share them): nothing is added to the call."""
    _KEPT[fn] = objects
    return fn


class Engine(Protocol):
    """What a Policy uses of a backend (OnnxBackend, LiteRTBackend, NativeBackend)."""

    allow_nonfinite: bool

    @property
    def name(self) -> str: ...

    @property
    def metadata(self) -> dict[str, Any] | None: ...

    @property
    def integrity(self) -> str: ...

    @property
    def noise_shape(self) -> tuple[int, ...]: ...

    def run(self, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray: ...

    def act1(self, obs: np.ndarray, *noise: np.ndarray) -> np.ndarray | None: ...

    def thread_act1(self) -> Callable[..., np.ndarray | None]: ...


class PerThread:
    """Batch-1 call paths kept per thread (a binding or an interpreter is never shared between threads).

    ``act1(obs)`` returns the action for one float32 or float64 observation of the model's shape (any strides;
    float64 is converted by the copy into the bound row),
    or None when the observation is not finite (unless ``allow_nonfinite``): the caller then takes
    the slow path, which raises the descriptive error. A fresh array is returned each call.
    """

    allow_nonfinite = False
    integrity: str  # "verified", "absent" or "unverified"; set by from_path

    def _init_threads(self) -> None:
        self._tls = threading.local()

    def act1(self, obs: np.ndarray, *noise: np.ndarray) -> np.ndarray | None:
        return self.thread_act1()(obs, *noise)

    def thread_act1(self) -> Act1:
        """The calling thread's batch-1 path (its own bound buffers), made on the thread's first call."""
        try:
            return self._tls.act1
        except AttributeError:
            f = self._tls.act1 = self._make_act1()
            return f

    def _make_act1(self) -> Act1:
        """This thread's batch-1 call path (made on its first call)."""
        raise NotImplementedError

    noise_shape: tuple[int, ...] = ()  # per observation; () for a deterministic actor

    def _wrap(
        self,
        x0: np.ndarray,
        y0: np.ndarray,
        c0: np.ndarray | None,
        invoke: Callable[[], object],
        z0: np.ndarray | None = None,
    ) -> Act1:
        """The hot path around one bound input row ``x0``, output row ``y0`` and check cell ``c0``;
        with a noise row ``z0`` the call is ``act1(obs, noise)``."""
        act1 = self._wrap_obs(x0, y0, c0, invoke)
        if z0 is None:
            return act1
        copyto = np.copyto

        def act1_noise(obs: np.ndarray, z: np.ndarray) -> np.ndarray | None:
            copyto(z0, z)
            return act1(obs)

        return act1_noise

    def _wrap_obs(
        self, x0: np.ndarray, y0: np.ndarray, c0: np.ndarray | None, invoke: Callable[[], object]
    ) -> Callable[[np.ndarray], np.ndarray | None]:
        copyto, isfinite = np.copyto, math.isfinite
        if self.allow_nonfinite:

            def act1(obs: np.ndarray) -> np.ndarray | None:
                copyto(x0, obs)
                invoke()
                return y0.copy()  # the engine reuses its buffer on the next call
        elif c0 is not None:  # the graph computes the finiteness check

            def act1(obs: np.ndarray) -> np.ndarray | None:
                copyto(x0, obs)
                invoke()
                return y0.copy() if c0[0] == 0.0 else None
        else:  # checked after the copy, on the float32 row the engine reads (a float64 beyond float32 is inf)

            def act1(obs: np.ndarray) -> np.ndarray | None:
                copyto(x0, obs)
                if not isfinite(x0.dot(x0)) and not np.isfinite(x0).all():
                    return None
                invoke()
                return y0.copy()

        return act1


class OnnxBackend(PerThread):
    """ONNX Runtime, one thread per session by default.

    Batch 1: per thread, an IO binding of preallocated input/output rows, run through the session's
    C-level ``run_with_iobinding`` with one ``RunOptions`` (about 3 us cheaper than ``session.run``).
    Batches: ``session.run``, which ONNX Runtime makes safe to call from several threads.
    """

    name = "onnxruntime"

    def __init__(
        self, model: bytes, threads: int = 1, source: str = "<bytes>", providers: Sequence[str] | None = None
    ) -> None:
        try:
            import onnxruntime as ort  # (deferred: the engine loads only where a policy is served)
        except ImportError as e:  # pragma: no cover - part of the base install
            raise BackendError("onnxruntime is not installed: pip install lac-rl") from e
        chosen = list(providers) if providers else ["CPUExecutionProvider"]
        available = ort.get_available_providers()
        missing = [p for p in chosen if p not in available]
        if missing:
            raise BackendError(
                f"ONNX Runtime execution provider(s) {', '.join(missing)} not available in this onnxruntime "
                f"install; available: {', '.join(available)} (a GPU or OpenVINO provider comes with its own "
                f"package, e.g. onnxruntime-gpu, installed instead of onnxruntime)"
            )
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(model, so, providers=chosen)
        except Exception as e:
            raise BackendError(
                f"{source} is not a loadable ONNX model ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
            ) from e
        self._ort = ort
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.metadata: dict[str, Any] | None = json.loads(props[METADATA_KEY]) if METADATA_KEY in props else None
        except ValueError as e:
            raise BackendError(f"{source} carries an unreadable LAC description ({e})") from e
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        self.input_name = inputs[0].name
        noise = [i for i in inputs[1:] if i.name == NOISE_NAME]
        self.noise_name: str | None = noise[0].name if noise else None
        self.noise_shape = tuple(int(d) for d in noise[0].shape[1:]) if noise else ()
        self.output_name = outputs[0].name
        self.check_name: str | None = next((o.name for o in outputs[1:] if o.name == CHECK_NAME), None)
        if self.metadata is not None and self.metadata.get("precision", "float32") != "float32":
            # A quantized graph reads its input through QuantizeLinear, which maps NaN and inf to numbers: its
            # input_check output is not the input's (int8 artifacts exported before this fix carry one).
            self.check_name = None
        self._outputs = [self.output_name]
        self._run_options = ort.RunOptions()
        self._init_threads()

    @classmethod
    def from_path(
        cls, path: Path, threads: int = 1, verify: bool = True, providers: Sequence[str] | None = None
    ) -> OnnxBackend:
        """Load a ``.onnx`` file; with ``verify``, its ``lac_sha256`` digest must match its bytes first;
        ``providers``: ONNX Runtime execution providers in order of preference (default: the CPU's)."""
        model = read_file(path)
        integrity = "unverified"
        if verify:
            try:
                integrity = "verified" if onnx_digest_state(model) == "ok" else "absent"
            except IntegrityError as e:
                raise BackendError(
                    f"{path} failed its integrity check ({e}): the file was corrupted or modified "
                    f"after export. Re-export it: lac export RUN_DIR --format onnx"
                ) from None
            except ValueError as e:
                raise BackendError(
                    f"{path} is not a loadable ONNX model (truncated or garbled: {e}); re-export it or copy it again"
                ) from None
        backend = cls(model, threads, source=str(path), providers=providers)
        backend.integrity = integrity
        return backend

    @property
    def providers(self) -> list[str]:
        """The execution providers the session runs on, in order."""
        return list(self.session.get_providers())

    def run(self, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """A C-contiguous float32 batch ``(B, obs_dim)`` (and its noise ``(B, *noise_shape)``) -> ``(B, act_dim)``."""
        feed: dict[str, np.ndarray | None] = {self.input_name: x}
        if self.noise_name is not None:
            feed[self.noise_name] = noise
        return self.session.run(self._outputs, feed, self._run_options)[0]

    def _make_act1(self) -> Act1:
        ort = self._ort
        in_shape = self.session.get_inputs()[0].shape
        out_shape = self.session.get_outputs()[0].shape
        x = np.zeros((1, int(in_shape[1])), np.float32)
        y = np.zeros((1, int(out_shape[1])), np.float32)
        c = np.zeros(1, np.float32) if self.check_name else None
        z = np.zeros((1, *self.noise_shape), np.float32) if self.noise_name else None
        binding = self.session.io_binding()
        values = [ort.OrtValue.ortvalue_from_numpy(a) for a in (x, y) + ((c,) if c is not None else ())]
        binding.bind_ortvalue_input(self.input_name, values[0])
        binding.bind_ortvalue_output(self.output_name, values[1])
        if c is not None:
            binding.bind_ortvalue_output(self.check_name, values[2])
        if z is not None:
            values.append(ort.OrtValue.ortvalue_from_numpy(z))
            binding.bind_ortvalue_input(self.noise_name, values[-1])
        sess, opts = self.session, self._run_options
        c_run, c_binding = getattr(sess, "_sess", None), getattr(binding, "_iobinding", None)
        if c_run is not None and hasattr(c_run, "run_with_iobinding") and c_binding is not None:
            run_c = c_run.run_with_iobinding

            def invoke() -> None:
                run_c(c_binding, opts)
        else:  # the public call: about 1 us more

            def invoke() -> None:
                sess.run_with_iobinding(binding, opts)

        act1 = self._wrap(x[0], y[0], c, invoke, None if z is None else z[0])
        return keep_alive(act1, binding, values, x, y, c, z)  # the OrtValues share these buffers


def read_sidecar(path: str | os.PathLike[str], missing: str, what: str) -> dict[str, Any]:
    """The JSON object beside an artifact (``sidecar_path``), or a BackendError that says which file is wrong.

    Args:
        path: The artifact (a ``.tflite`` or a native library) whose sidecar is read.
        missing: What the error says the artifact lacks when there is no sidecar; ``{name}`` is the sidecar's name.
        what: What the sidecar should be, for the error when it holds another JSON value.

    Returns:
        The sidecar's JSON object.

    Raises:
        BackendError: The sidecar is missing, is not valid JSON, or is not a JSON object.
    """
    side = sidecar_path(path)
    if not side.exists():
        raise BackendError(f"{path} has no " + missing.format(name=side.name))
    try:
        record = json.loads(side.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise BackendError(f"{side} is not valid JSON ({e})") from None
    if not isinstance(record, dict):
        raise BackendError(f"{side} is not {what}")
    return record


def read_file(path: str | os.PathLike[str]) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError as e:
        raise BackendError(f"{path} does not exist") from e
    except OSError as e:
        raise BackendError(f"{path} cannot be read ({e.strerror})") from e
