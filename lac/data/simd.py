"""numpy's SIMD kernels in the oracles' worker processes: which ones numpy dispatches to, and an environment
that starts new processes without its AVX-512 ones (numpy's AVX-512 kernels round some ufuncs differently, and an
oracle's trajectory parts after one such rounding: a dataset is the same bytes with or without AVX-512)."""

from __future__ import annotations

import contextlib
import importlib
import os
import threading


def cpu_tables() -> tuple[list[str], dict[str, bool]]:
    """numpy's compiled dispatch targets and the features it found on (and did not disable for) this CPU."""
    try:
        m = importlib.import_module("numpy._core._multiarray_umath")  # numpy 2
    except ImportError:  # pragma: no cover - numpy 1.26
        m = importlib.import_module("numpy.core._multiarray_umath")
    return list(m.__cpu_dispatch__), dict(m.__cpu_features__)


def numpy_simd() -> list[str]:
    """The SIMD targets numpy dispatches to in this process (compiled in, found on the CPU, not disabled)."""
    dispatch, features = cpu_tables()
    return [t for t in dispatch if features.get(t)]


def avx512_targets(dispatch: list[str], features: dict[str, bool]) -> list[str]:
    """The dispatch targets past AVX2 that this process uses (numpy 2's X86_V4 and AVX512_*, numpy 1's AVX512F,
    AVX512_SKX, ...): what ``NPY_DISABLE_CPU_FEATURES`` turns off so the oracles' data is the same bytes with or
    without AVX-512."""
    return [t for t in dispatch if features.get(t) and (t == "X86_V4" or t.startswith("AVX512"))]


ENV_LOCK = threading.Lock()  # one generation at a time changes the process's environment


@contextlib.contextmanager
def numpy_without(targets: list[str]):
    """The process's environment, while processes it starts import numpy without ``targets`` (none: unchanged):
    added to ``NPY_DISABLE_CPU_FEATURES``, or taken out of ``NPY_ENABLE_CPU_FEATURES`` where the user set that one
    (numpy refuses both at once); restored afterwards, whatever happens."""
    if not targets:
        yield
        return
    enable, disable = os.environ.get("NPY_ENABLE_CPU_FEATURES"), os.environ.get("NPY_DISABLE_CPU_FEATURES")
    try:
        if enable is not None:
            os.environ["NPY_ENABLE_CPU_FEATURES"] = " ".join(
                t for t in enable.replace(",", " ").split() if t not in targets
            )
        else:
            os.environ["NPY_DISABLE_CPU_FEATURES"] = " ".join(([disable] if disable else []) + targets)
        yield
    finally:
        for key, value in (("NPY_ENABLE_CPU_FEATURES", enable), ("NPY_DISABLE_CPU_FEATURES", disable)):
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
