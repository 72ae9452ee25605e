"""The LiteRT backend (``ai-edge-litert``, the ``litert`` extra): a ``.tflite`` artifact and its JSON description."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lac.runtime.backends import (
    NOISE_NAME,
    Act1,
    BackendError,
    PerThread,
    keep_alive,
    read_file,
    read_sidecar,
    sidecar_path,
)
from lac.runtime.integrity import json_digest_ok, sha256_bytes

if TYPE_CHECKING:
    from ai_edge_litert.interpreter import Interpreter


class LiteRTBackend(PerThread):
    """LiteRT (``ai-edge-litert``): interpreters are not thread-safe, so each thread gets its own.

    Batch 1: per thread, an interpreter that is never resized, with numpy views of its input and
    output buffers held for its life (writing the view and ``Invoke`` skip ``set_tensor`` and
    ``get_tensor``). Batches: per thread, a second interpreter resized when the batch size changes.
    Artifacts are converted at a static batch of 1, which LiteRT resizes for batches.
    """

    name = "litert"

    def __init__(self, model: bytes, threads: int = 1, source: str = "<bytes>") -> None:
        if len(model) < 8 or model[4:8] != b"TFL3":
            raise BackendError(f"{source} is not a TFLite flatbuffer (no TFL3 identifier)")
        try:
            from ai_edge_litert.interpreter import Interpreter  # (the litert extra)
        except ImportError as e:
            raise BackendError("LiteRT is not installed: pip install 'lac-rl[litert]' (ai-edge-litert alone)") from e
        self._Interpreter = Interpreter
        self._model = model  # the interpreters read from this buffer
        self._threads = int(threads)
        try:
            probe = self._new()
        except Exception as e:
            raise BackendError(f"{source} cannot be loaded by LiteRT ({type(e).__name__}: {e})") from e
        outs = probe.get_output_details()
        actions = [d for d in outs if len(d["shape"]) == 2]
        checks = [d for d in outs if len(d["shape"]) == 1]
        if len(actions) != 1:
            raise BackendError(f"{source} has {len(outs)} outputs and no single (B, act_dim) action output")
        self._action_pos = outs.index(actions[0])
        self._check_pos: int | None = outs.index(checks[0]) if len(checks) == 1 and len(outs) == 2 else None
        ins = probe.get_input_details()
        noise = [k for k, d in enumerate(ins) if NOISE_NAME in d["name"]] if len(ins) > 1 else []
        self._noise_pos: int | None = noise[0] if noise else None
        self._obs_pos = next(k for k in range(len(ins)) if k != self._noise_pos)
        self.noise_shape = tuple(int(d) for d in ins[self._noise_pos]["shape"][1:]) if noise else ()
        self.metadata: dict[str, Any] | None = None
        self._init_threads()

    def _new(self) -> Interpreter:
        interp = self._Interpreter(model_content=self._model, num_threads=self._threads)
        interp.allocate_tensors()
        return interp

    @classmethod
    def from_path(cls, path: Path, threads: int = 1, verify: bool = True) -> LiteRTBackend:
        """Load a ``.tflite`` with its JSON description; with ``verify``, both digests must match."""
        side = sidecar_path(path)
        meta = read_sidecar(
            path,
            missing="description {name} beside it; a LAC TFLite artifact is the .tflite file and its .json "
            "(re-export with lac export --format tflite)",
            what="a LAC policy description (a JSON object)",
        )
        model = read_file(path)
        integrity = "unverified"
        if verify:
            own = json_digest_ok(meta)
            if own is False:
                raise BackendError(
                    f"{side} failed its integrity check (its description_sha256 does not match its "
                    f"content): the description was corrupted or edited. Re-export: lac export "
                    f"RUN_DIR --format tflite"
                )
            digest = sha256_bytes(model)
            if meta.get("sha256") != digest:
                raise BackendError(
                    f"{path} does not match its description {side.name} (sha256 {digest[:12]}... vs "
                    f"{str(meta.get('sha256'))[:12]}...): the file is truncated, corrupted or "
                    f"replaced. Re-export: lac export RUN_DIR --format tflite"
                )
            integrity = "verified" if own else "absent"
        backend = cls(model, threads, source=str(path))
        backend.metadata = {k: v for k, v in meta.items() if k != "description_sha256"}
        backend.integrity = integrity
        return backend

    def run(self, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """A C-contiguous float32 batch ``(B, obs_dim)`` (and its noise) -> ``(B, act_dim)``, on this thread's
        batch interpreter."""
        tls = self._tls
        interp = getattr(tls, "batch", None)
        if interp is None:
            interp = tls.batch = self._new()
            ins = interp.get_input_details()
            tls.io = (
                ins[self._obs_pos]["index"],
                interp.get_output_details()[self._action_pos]["index"],
                None if self._noise_pos is None else ins[self._noise_pos]["index"],
            )
            tls.rows = int(ins[self._obs_pos]["shape"][0])
        i, o, n = tls.io
        if x.shape[0] != tls.rows:
            interp.resize_tensor_input(i, list(x.shape))
            if n is not None:
                interp.resize_tensor_input(n, [x.shape[0], *self.noise_shape])
            interp.allocate_tensors()
            tls.rows = x.shape[0]
        interp.set_tensor(i, x)
        if n is not None:
            interp.set_tensor(n, np.ascontiguousarray(noise, np.float32))
        interp.invoke()
        return interp.get_tensor(o)

    def _make_act1(self) -> Act1:
        interp = self._new()
        ins = interp.get_input_details()
        i = ins[self._obs_pos]
        outs = interp.get_output_details()
        if self._noise_pos is not None:  # stochastic families: the public path (their graphs are far slower)
            return self._public_act1(interp, i["index"], outs[self._action_pos]["index"], ins[self._noise_pos]["index"])
        if tuple(i["shape"][:1]) != (1,):
            interp.resize_tensor_input(i["index"], [1, *i["shape"][1:]])
            interp.allocate_tensors()
            outs = interp.get_output_details()
        raw = getattr(interp, "_interpreter", None)
        dynamic = -1 in list(i.get("shape_signature", [1]))  # format-1 artifacts: polymorphic batch
        if dynamic or raw is None or not hasattr(raw, "Invoke"):
            # A polymorphic graph may reallocate its tensors on any invoke, so no views are held on
            # it; and the public invoke() refuses to run while views exist.
            return self._public_act1(interp, i["index"], outs[self._action_pos]["index"])
        # Views stay valid: this interpreter is never resized (LiteRT refuses to while views exist).
        x0 = interp.tensor(i["index"])()[0]
        y0 = interp.tensor(outs[self._action_pos]["index"])()[0]
        c0 = interp.tensor(outs[self._check_pos]["index"])() if self._check_pos is not None else None
        return keep_alive(self._wrap(x0, y0, c0, raw.Invoke), interp)

    def _public_act1(self, interp: Interpreter, i: int, o: int, n: int | None = None) -> Act1:
        allow, isfinite = self.allow_nonfinite, math.isfinite

        def act1(obs: np.ndarray, *noise: np.ndarray) -> np.ndarray | None:
            if not allow and not isfinite(obs.dot(obs)) and not np.isfinite(obs).all():
                return None
            interp.set_tensor(i, np.ascontiguousarray(obs)[None])
            if n is not None:
                interp.set_tensor(n, np.ascontiguousarray(noise[0], np.float32)[None])
            interp.invoke()
            return interp.get_tensor(o)[0]

        return act1
