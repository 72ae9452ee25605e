"""The native backend: a generated C actor (``lac export --format c``) compiled into a shared library, called
through ctypes. No inference engine at all: the base install's numpy and a C compiler (or a prebuilt library).

``lac.load("policy.c")`` verifies the source's ``lac_sha256`` seal and its header's digest, compiles the pair
once into a cache (``$LAC_NATIVE_CACHE``, default ``~/.cache/lac/native``; the key covers both files, the
compiler and its flags), and serves the library. A library from that cache, or one built elsewhere by
`build`, loads directly (``lac.load("policy.so")``) with the JSON record beside it, which holds its
digest. The C function keeps no state, so the library is shared by every thread; each thread has its own
input and output rows, and the GIL is released for the call. One observation goes through the fastcall
extension (``lac.runtime.fastcall``: the observation's buffer straight to ``lac_act``, one C call) where it builds,
else through ctypes (a copy into a bound row, the call, a copy out); batches always through ctypes.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import re
import subprocess
import tempfile
import threading
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from lac.runtime import fastcall
from lac.runtime.backends import Act1, BackendError, PerThread, read_file, read_sidecar, sidecar_path
from lac.runtime.compilers import (
    BASE_FLAGS,
    cache_dir,
    choose_compiler,
    compiler_id,
    compilers,
    cpu_fingerprint,
    find_compiler,
    header_of,
    native_flags,
)
from lac.runtime.integrity import IntegrityError, c_digest_state, json_digest_ok, seal_json, sha256_bytes

NATIVE_FORMAT = "lac-native"
_LOCK = threading.Lock()


def verify_pair(c_path: Path, source: bytes) -> tuple[bytes, str]:
    """The header's bytes after checking the source's seal and the header's recorded digest; and the state."""
    try:
        state = c_digest_state(source)
    except IntegrityError as e:
        raise BackendError(
            f"{c_path} failed its integrity check ({e}): the file was corrupted or modified after "
            f"export. Re-export it: lac export RUN_DIR --format c"
        ) from None
    h_path = c_path.parent / header_of(source)
    header = read_file(h_path)
    m = re.search(rb"\n \* Header \S+ sha256: ([0-9a-f]{64}) \*/\n", source)
    if state == "ok" and (m is None or m.group(1).decode() != sha256_bytes(header)):
        raise BackendError(
            f"{h_path} does not match the digest its source {c_path.name} records: the header "
            f"was corrupted, edited or belongs to another export. Re-export: lac export RUN_DIR "
            f"--format c"
        )
    return header, state


def build(
    c_path: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    cc: str | None = None,
    native: bool = True,
    verify: bool = True,
) -> Path:
    """Compile a verified C actor into a shared library with its JSON record (``<lib>.json``); return the path.

    ``out`` defaults to the cache entry for the source, compiler, flags and CPU (reused if present and intact).
    ``verify``: the source must carry its seal and match it, and its header the digest it records (an
    unsealed or modified pair is refused); ``False`` builds it as it is, and the record says so.
    ``native``: this CPU's SIMD (``-march=native``): the library then runs on this CPU model only.
    """
    c_path = Path(c_path)
    source = read_file(c_path)
    if verify:
        header, state = verify_pair(c_path, source)
        if state != "ok":
            raise BackendError(
                f"{c_path} carries no lac_sha256 seal on its last line, so it cannot be checked: it was cut or "
                f"edited after export. Re-export it (lac export RUN_DIR --format c), or load it with verify=False"
            )
    else:
        header = read_file(c_path.parent / header_of(source))
    timings: dict[str, float] = {}
    if cc is None:
        cc, timings = choose_compiler(source, header, native)
    if cc is None:
        raise BackendError(
            f"{c_path} needs a C compiler to load (none of $CC, cc, gcc, clang is on the PATH); "
            f"install one (e.g. apt-get install gcc), or build the library elsewhere with "
            f"lac.runtime.native.build and load the .so with its .json beside it"
        )
    flags = list(BASE_FLAGS) + (native_flags(cc) if native else [])
    cid = compiler_id(cc)
    key = _cache_key(source, header, cid, flags, verify)
    target = Path(out) if out is not None else cache_dir() / f"{key}.so"
    with _LOCK:
        if out is None and target.exists() and sidecar_path(target).exists():
            try:
                _check_library(target)
                return target
            except BackendError:
                pass  # a damaged cache entry is rebuilt
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="lac-native-", dir=target.parent) as d:
            src = Path(d) / c_path.name
            src.write_bytes(source)
            (Path(d) / header_of(source)).write_bytes(header)
            tmp = Path(d) / "lib.so"
            res = subprocess.run([cc, *flags, str(src), "-o", str(tmp)], capture_output=True, text=True)
            if res.returncode != 0:
                raise BackendError(f"compiling {c_path} with {cc} failed: {res.stderr.strip()[:500]}")
            lib = tmp.read_bytes()
            record = seal_json(
                {
                    "format": NATIVE_FORMAT,
                    "sha256": sha256_bytes(lib),
                    "source_sha256": sha256_bytes(source),
                    "compiler": cid,
                    "flags": flags,
                    "machine": os.uname().machine,
                    # -march=native code runs on this CPU model only (an illegal instruction elsewhere)
                    "cpu": cpu_fingerprint() if native else None,
                    "source_verified": bool(verify),
                    # the compilers' microseconds per call when the build chose among them (choose_compiler)
                    "compiler_choice_us": timings or None,
                }
            )
            side = Path(d) / "lib.so.json"
            side.write_text(json.dumps(record, indent=2) + "\n")
            os.replace(tmp, target)
            os.replace(side, sidecar_path(target))
    return target


def _cache_key(source: bytes, header: bytes, cid: str, flags: list[str], verify: bool) -> str:
    """A build's cache name: the source and header, the compiler, its flags, the machine and the CPU."""
    parts = [source, header, cid.encode(), " ".join(flags).encode(), os.uname().machine.encode()]
    key = b"\0".join(parts) + b"\0" + cpu_fingerprint().encode() + (b"\0unverified" if not verify else b"")
    return hashlib.sha256(key).hexdigest()[:32]


def _check_library(path: Path) -> dict[str, Any]:
    side = sidecar_path(path)
    what = "a LAC native library record"
    record = read_sidecar(
        path,
        missing="record {name} beside it (its digest); build the library with lac.runtime.native.build, "
        "or load the .c file",
        what=what,
    )
    if record.get("format") != NATIVE_FORMAT:
        raise BackendError(f"{side} is not {what}")
    if json_digest_ok(record) is not True:
        raise BackendError(f"{side} failed its integrity check (its description_sha256 does not match)")
    if record.get("machine") != os.uname().machine or (record.get("cpu") not in (None, cpu_fingerprint())):
        raise BackendError(
            f"{path} was built for another machine ({record.get('machine')}, with -march=native for its CPU); "
            f"build it here from its .c (lac.load('policy.c')), or elsewhere with "
            f"lac.runtime.native.build(..., native=False) for any CPU of that architecture"
        )
    digest = sha256_bytes(read_file(path))
    if record.get("sha256") != digest:
        raise BackendError(
            f"{path} does not match its record {side.name} (sha256 {digest[:12]}... vs "
            f"{str(record.get('sha256'))[:12]}...): the library is truncated, corrupted or replaced"
        )
    return record


@functools.lru_cache(maxsize=1)
def _fastcall_module() -> ModuleType | None:
    """The fastcall extension for this process (lac.runtime.fastcall), built by the native backend's compiler."""
    cc = find_compiler()
    return fastcall.binding(cc, compiler_id(cc) if cc else "", cache_dir())


class NativeBackend(PerThread):
    """A compiled C actor behind the backend interface (``run`` for batches, ``act1`` for one observation)."""

    name = "native"
    library: Path  # the shared library served; set by from_path

    def __init__(self, lib_path: str | os.PathLike[str], source: str = "<native>") -> None:
        try:
            lib = ctypes.CDLL(str(lib_path))
        except OSError as e:
            raise BackendError(f"{source}: the library cannot be loaded ({e})") from None
        try:
            self._act = lib.lac_act
            self._batch = lib.lac_act_batch
            describe = lib.lac_description
            code_dims = (lib.lac_obs_dim(), lib.lac_act_dim())  # the sizes compiled in, whatever the text says
        except AttributeError as e:
            raise BackendError(f"{source} is not a LAC C actor (missing {e})") from None
        self._act.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        self._act.restype = ctypes.c_int
        self._batch.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
        self._batch.restype = ctypes.c_long
        describe.restype = ctypes.c_char_p
        try:
            self.metadata: dict[str, Any] = json.loads(describe().decode())
        except (ValueError, UnicodeDecodeError) as e:
            raise BackendError(f"{source} carries an unreadable description ({e})") from None
        c = self.metadata.get("c", {})
        if c.get("extra_inputs"):
            raise BackendError(
                f"{source} takes inputs {list(c['extra_inputs'])} beyond the observation; the native "
                f"backend serves deterministic actors"
            )
        self._lib = lib  # keeps the library loaded
        try:  # the sizes the code was generated with; the spaces must agree with them
            self.obs_dim, self.act_dim = int(c["obs_dim"]), int(c["act_dim"])
        except (KeyError, TypeError, ValueError):
            raise BackendError(
                f"{source}: its description does not give the actor's sizes (c.obs_dim, c.act_dim); "
                f"re-export it with lac export --format c"
            ) from None
        if (self.obs_dim, self.act_dim) != code_dims:
            raise BackendError(
                f"{source}: its description gives sizes {(self.obs_dim, self.act_dim)}, its code {code_dims}"
            )
        for key, dim in (("observation_space", self.obs_dim), ("action_space", self.act_dim)):
            space = self.metadata.get(key)
            if space is not None and int(np.prod(space.get("shape", [dim]))) != dim:
                raise BackendError(f"{source}: its {key} {space.get('shape')} disagrees with the code's {dim}")
        self.integrity = "unverified"
        # the batch-1 call: through the fastcall extension where it builds, else ctypes on bound rows
        self._fast = _fastcall_module()
        self._target = None
        if self._fast is not None:
            self._target = self._fast.target(ctypes.cast(self._act, ctypes.c_void_p).value, *code_dims)
        self.act_path = "fastcall" if self._fast is not None else "ctypes"
        self._init_threads()

    @classmethod
    def from_path(cls, path: str | os.PathLike[str], threads: int = 1, verify: bool = True) -> NativeBackend:
        """A ``.c`` actor (compiled into the cache on first use) or a built ``.so`` with its ``.json`` record."""
        path = Path(path)
        if path.suffix == ".c":
            lib = build(path, verify=verify)  # with verify, refuses an unsealed or modified pair before compiling
            backend = cls(lib, source=str(path))
            backend.integrity = "verified" if verify else "unverified"
            backend.library = lib
            return backend
        integrity = "unverified"
        if verify:
            record = _check_library(path)
            # a library built from a source nobody checked is not vouched for by its record
            integrity = "verified" if record.get("source_verified") else "absent"
        backend = cls(path, source=str(path))
        backend.integrity = integrity
        backend.library = path
        return backend

    def run(self, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """A C-contiguous float32 batch ``(B, obs_dim)`` -> ``(B, act_dim)`` (rows with NaN or inf give NaN)."""
        x = np.ascontiguousarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"expected a (B, {self.obs_dim}) batch, got {x.shape}")
        y = np.empty((x.shape[0], self.act_dim), np.float32)
        self._batch(x.ctypes.data, y.ctypes.data, x.shape[0])
        return y

    def _make_act1(self) -> Act1:
        x = np.zeros(self.obs_dim, np.float32)
        y = np.zeros(self.act_dim, np.float32)
        call, px, py = self._act, x.ctypes.data, y.ctypes.data
        copyto = np.copyto
        allow = self.allow_nonfinite

        def bound(obs: np.ndarray) -> np.ndarray | None:  # its closure holds x and y, whose addresses C writes
            copyto(x, obs)  # a float64 observation is converted here, into the bound row
            if call(px, py) and not allow:  # the C function refused a NaN or inf entry
                return None
            return y.copy()

        if self._fast is None:
            return bound
        fast_act, target, empty, f32, n = self._fast.act, self._target, np.empty, np.float32, self.act_dim

        def act1(obs: np.ndarray) -> np.ndarray | None:  # one C call: the extension reads obs's buffer as it is
            out = empty(n, f32)
            r = fast_act(target, obs, out)
            if r == 0:
                return out
            if r == 1:  # refused a NaN or inf entry (the action is NaN)
                return out if allow else None
            return bound(obs)  # not a C-contiguous float32/float64 buffer

        return act1


__all__ = [
    "BASE_FLAGS",
    "NativeBackend",
    "build",
    "cache_dir",
    "choose_compiler",
    "compiler_id",
    "compilers",
    "cpu_fingerprint",
    "find_compiler",
    "native_flags",
    "verify_pair",
]
