"""The C compilers a native build uses: which are on the PATH, the flags that target this CPU, which of them builds
a given C actor that runs fastest here (timed once and kept in the cache), and the CPU's fingerprint that a
``-march=native`` build records."""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from lac.runtime.backends import BackendError

# -ffp-contract=fast: fused multiply-adds (ISO C modes turn contraction off); no -ffast-math, so NaN tests
# and the order of operations stay IEEE.
BASE_FLAGS = ("-std=c99", "-O3", "-ffp-contract=fast", "-fPIC", "-shared")


def cache_dir() -> Path:
    return Path(os.environ.get("LAC_NATIVE_CACHE") or Path.home() / ".cache" / "lac" / "native")


def find_compiler() -> str | None:
    """``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH."""
    for name in ([os.environ["CC"]] if os.environ.get("CC") else []) + ["cc", "gcc", "clang"]:
        path = shutil.which(name)
        if path:
            return path
    return None


def compilers() -> list[str]:
    """The compilers a build chooses from: ``$CC`` alone when it is set, else each of gcc, clang and cc on the PATH
    once (``cc`` is often gcc under another name)."""
    if os.environ.get("CC"):
        path = shutil.which(os.environ["CC"])
        return [path] if path else []
    found: list[str] = []
    for name in ("gcc", "clang", "cc"):
        path = shutil.which(name)
        if path and os.path.realpath(path) not in {os.path.realpath(f) for f in found}:
            found.append(path)
    return found


def choose_compiler(source: bytes, header: bytes, native: bool) -> tuple[str | None, dict[str, float]]:
    """The compiler whose build of this C actor acts fastest on this CPU, and each one's microseconds per call.

    With one compiler (or ``$CC``) there is nothing to choose. Otherwise each builds the actor with the backend's
    flags and the builds are timed in turn, batch 1 through ctypes, the median of rounds taken in turn; the choice
    is kept in the cache (per source, compilers and CPU), so it is measured once. (The same C source runs at
    different speeds under gcc and clang, by compiler and CPU: docs/edge.md.) An actor that takes inputs beyond
    the observation is not timed: the first compiler builds it."""
    found = compilers()
    if len(found) < 2:
        return (found[0] if found else None), {}
    ids = [compiler_id(cc) for cc in found]
    key = hashlib.sha256(
        b"\0".join([source, header, "|".join(ids).encode(), cpu_fingerprint().encode(), str(native).encode()])
    ).hexdigest()[:32]
    memo = cache_dir() / f"choice-{key}.json"
    try:
        kept = json.loads(memo.read_text())
        if kept.get("compiler") in found:
            return kept["compiler"], kept["microseconds"]
    except (OSError, ValueError, AttributeError):
        pass
    timings: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="lac-choose-") as d:
        src = Path(d) / "policy.c"
        src.write_bytes(source)
        (Path(d) / header_of(source)).write_bytes(header)
        libs: dict[str, tuple[str, ctypes.CDLL]] = {}
        for cc, cid in zip(found, ids):
            out = Path(d) / f"lib{len(libs)}.so"
            flags = list(BASE_FLAGS) + (native_flags(cc) if native else [])
            if subprocess.run([cc, *flags, str(src), "-o", str(out)], capture_output=True).returncode == 0:
                libs[cid] = (cc, ctypes.CDLL(str(out)))
        if not libs:
            return found[0], {}
        first = next(iter(libs.values()))[1]
        first.lac_description.restype = ctypes.c_char_p
        if len(libs) < 2 or json.loads(first.lac_description().decode()).get("c", {}).get("extra_inputs"):
            return next(iter(libs.values()))[0], {}
        x = np.random.default_rng(0).normal(size=first.lac_obs_dim()).astype(np.float32)
        y = np.zeros(first.lac_act_dim(), np.float32)
        rounds: dict[str, list[float]] = {cid: [] for cid in libs}
        for _ in range(7):
            for cid, (_, lib) in libs.items():
                call, px, py = lib.lac_act, ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(y.ctypes.data)
                t = time.perf_counter()
                for _ in range(300):
                    call(px, py)
                rounds[cid].append((time.perf_counter() - t) / 300 * 1e6)
        timings = {cid: float(np.median(r)) for cid, r in rounds.items()}
        best = min(timings, key=timings.__getitem__)
        chosen = libs[best][0]
    try:
        memo.parent.mkdir(parents=True, exist_ok=True)
        tmp = memo.with_name(f".{memo.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"compiler": chosen, "microseconds": timings}, indent=2) + "\n")
        os.replace(tmp, memo)
    except OSError:
        pass  # (an unwritable cache: measured again next time)
    return chosen, timings


def compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return out.splitlines()[0] if out else cc


def native_flags(cc: str) -> list[str]:
    """This machine's SIMD, where the compiler takes the flags: ``-march=native`` (x86-64 and aarch64 gcc/clang)
    and, on x86-64, 512-bit vectors where the CPU has them (in exploratory C loops on this project's machine,
    LAC-S took 3.0 against 3.5 us per action with them, int8 weights 4.2 against 7.0; docs/edge.md)."""
    flags: list[str] = []
    with tempfile.TemporaryDirectory(prefix="lac-cc-") as d:
        probe = Path(d) / "p.c"
        probe.write_text("int lac_probe(void) { return 0; }\n")
        for flag in ("-march=native", "-mprefer-vector-width=512"):
            if (
                subprocess.run(
                    [cc, *flags, flag, "-Werror", "-c", str(probe), "-o", str(Path(d) / "p.o")], capture_output=True
                ).returncode
                == 0
            ):
                flags.append(flag)
    return flags


def header_of(source: bytes) -> str:
    m = re.search(rb'#include "([^"]+)"', source)
    if not m:
        raise BackendError("the C source includes no header (a LAC C actor includes its own .h)")
    return m.group(1).decode()


def _cpuinfo() -> dict[str, str] | None:
    """The first processor's fields of /proc/cpuinfo (None where there is none: macOS, ...)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    if fields:
                        break  # the first processor's block is enough
                    continue
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        return None
    return fields


def cpu_model_and_flags() -> tuple[str, str]:
    """This CPU's model name and feature flags as /proc/cpuinfo gives them (empty where it has none)."""
    fields = _cpuinfo() or {}
    return fields.get("model name", ""), fields.get("flags") or fields.get("Features", "")


def cpu_identity() -> str | None:
    """This CPU's vendor, family and model as /proc/cpuinfo gives them (``AuthenticAMD family 26 model 2``), an Arm
    core's implementer and part, else its model name or what the platform module says (None where nothing does)."""
    fields = _cpuinfo() or {}
    if "cpu family" in fields:
        return f"{fields.get('vendor_id', '?')} family {fields['cpu family']} model {fields.get('model', '?')}"
    if "CPU part" in fields:  # Arm
        return f"implementer {fields.get('CPU implementer', '?')} part {fields['CPU part']}"
    return fields.get("model name") or platform.processor() or platform.machine() or None


def cpu_fingerprint() -> str:
    """This CPU's model and feature flags (a digest), what ``-march=native`` code depends on."""
    model, flags = cpu_model_and_flags()
    return hashlib.sha256(f"{os.uname().machine}|{model}|{flags}".encode()).hexdigest()[:16]
