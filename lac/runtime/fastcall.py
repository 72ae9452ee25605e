"""The native backend's batch-1 call without ctypes: a small CPython extension, built once per interpreter.

Through ctypes, one ``lac_act`` call from Python costs a copy of the observation into a bound row, the ctypes
call and a copy of the action out (about 1 us on the project's machine, against a 2-4 us actor). This module's
extension takes the observation's buffer as it is (float32, or float64 converted in C as numpy's cast would do),
calls the actor through its function pointer and writes the action into a fresh array: one C call. It is
generic (the pointer and sizes travel in a capsule), so one build serves every actor; it is compiled with the
running interpreter's headers into the native cache and checked against its record before each load.

Where the headers are missing (a Python without its development files), the compiler fails, or
``LAC_NATIVE_FASTCALL=0`` is set, `binding` returns None and the backend keeps the ctypes path.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import subprocess
import sys
import sysconfig
import tempfile
import threading
from pathlib import Path
from types import ModuleType

from lac.runtime.backends import sidecar_path
from lac.runtime.integrity import sha256_bytes

FORMAT = "lac-fastcall"
_NAME = "_lac_fastcall"

SOURCE = r"""
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <stdlib.h>

typedef int (*lac_act_fn)(const float *, float *);
typedef struct { lac_act_fn fn; Py_ssize_t obs_dim, act_dim; } lac_target;

static void target_free(PyObject *capsule) {
    free(PyCapsule_GetPointer(capsule, "lac_target"));
}

/* target(address, obs_dim, act_dim): a capsule for the actor whose lac_act is at address. */
static PyObject *target(PyObject *self, PyObject *const *args, Py_ssize_t n) {
    lac_target *t;
    PyObject *capsule;
    (void)self;
    if (n != 3) {
        PyErr_SetString(PyExc_TypeError, "target(address, obs_dim, act_dim)");
        return NULL;
    }
    t = (lac_target *)malloc(sizeof *t);
    if (t == NULL) return PyErr_NoMemory();
    t->fn = (lac_act_fn)PyLong_AsVoidPtr(args[0]);
    t->obs_dim = PyLong_AsSsize_t(args[1]);
    t->act_dim = PyLong_AsSsize_t(args[2]);
    if (PyErr_Occurred() || t->fn == NULL || t->obs_dim < 1 || t->act_dim < 1) {
        free(t);
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "a null address or a size below 1");
        return NULL;
    }
    capsule = PyCapsule_New(t, "lac_target", target_free);
    if (capsule == NULL) free(t);
    return capsule;
}

/* act(target, obs, out) -> lac_act's return (0, or 1 for a refused non-finite observation), or -1 when obs is
 * not a C-contiguous float32 or float64 buffer of obs_dim entries (the caller takes its general path). out: a
 * writable C-contiguous float32 buffer of act_dim entries. The GIL is released around the actor, as ctypes
 * does. */
static PyObject *act(PyObject *self, PyObject *const *args, Py_ssize_t n) {
    lac_target *t;
    Py_buffer in, out;
    float small[1024];
    float *x = small;
    int r, f64;
    Py_ssize_t i;
    (void)self;
    if (n != 3) {
        PyErr_SetString(PyExc_TypeError, "act(target, obs, out)");
        return NULL;
    }
    t = (lac_target *)PyCapsule_GetPointer(args[0], "lac_target");
    if (t == NULL) return NULL;
    if (PyObject_GetBuffer(args[1], &in, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return PyLong_FromLong(-1);
    }
    f64 = in.format != NULL && in.format[0] == 'd' && in.format[1] == 0 && in.itemsize == 8;
    if (!(f64 || (in.format != NULL && in.format[0] == 'f' && in.format[1] == 0 && in.itemsize == 4)) ||
        in.len != in.itemsize * t->obs_dim || (f64 && t->obs_dim > 1024)) {
        PyBuffer_Release(&in);
        return PyLong_FromLong(-1);
    }
    if (PyObject_GetBuffer(args[2], &out, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&in);
        return NULL;
    }
    if (out.format == NULL || out.format[0] != 'f' || out.format[1] != 0 || out.len != 4 * t->act_dim) {
        PyBuffer_Release(&in);
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_ValueError, "out must be a C-contiguous float32 buffer of act_dim entries");
        return NULL;
    }
    if (f64) {  /* numpy's float64 -> float32 cast: round to nearest, beyond float32's range to an infinity */
        const double *d = (const double *)in.buf;
        for (i = 0; i < t->obs_dim; ++i)
            x[i] = d[i] > FLT_MAX ? INFINITY : d[i] < -FLT_MAX ? -INFINITY : (float)d[i];
    } else {
        x = (float *)in.buf;
    }
    Py_BEGIN_ALLOW_THREADS
    r = t->fn(x, (float *)out.buf);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&in);
    PyBuffer_Release(&out);
    return PyLong_FromLong(r);
}

static PyMethodDef methods[] = {
    {"target", (PyCFunction)(void (*)(void))target, METH_FASTCALL, "target(address, obs_dim, act_dim)"},
    {"act", (PyCFunction)(void (*)(void))act, METH_FASTCALL, "act(target, obs, out) -> int"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_lac_fastcall", NULL, -1, methods};

PyMODINIT_FUNC PyInit__lac_fastcall(void) { return PyModule_Create(&module); }
"""

_LOCK = threading.Lock()
_LOADED: dict[str, ModuleType | None] = {}


def _key(cc_id: str) -> str:
    abi = f"{sys.implementation.cache_tag}|{sysconfig.get_config_var('EXT_SUFFIX')}|{sys.version}|{os.uname().machine}"
    return hashlib.sha256(f"{SOURCE}\0{cc_id}\0{abi}".encode()).hexdigest()[:32]


def _load(path: Path) -> ModuleType | None:
    """The extension at ``path`` if its record vouches for its bytes, else None."""
    side = sidecar_path(path)
    try:
        record = json.loads(side.read_text())
        if record.get("format") != FORMAT or record.get("sha256") != sha256_bytes(path.read_bytes()):
            return None
    except (OSError, ValueError, AttributeError):
        return None
    loader = importlib.machinery.ExtensionFileLoader(_NAME, str(path))
    spec = importlib.util.spec_from_file_location(_NAME, str(path), loader=loader)
    if spec is None:
        return None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


def binding(cc: str | None, cc_id: str, cache: Path) -> ModuleType | None:
    """The extension (``target``, ``act``), built by ``cc`` into ``cache`` on first use; None where it cannot be."""
    if os.environ.get("LAC_NATIVE_FASTCALL", "1") == "0" or cc is None:
        return None
    key = _key(cc_id)
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key]
        include = sysconfig.get_paths().get("include")
        module = None
        if include and (Path(include) / "Python.h").exists():
            target = cache / f"fastcall-{key}{sysconfig.get_config_var('EXT_SUFFIX') or '.so'}"
            module = _load(target) if target.exists() else None
            if module is None:
                module = _build(cc, include, target)
        _LOADED[key] = module
        return module


def _build(cc: str, include: str, target: Path) -> ModuleType | None:
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lac-fastcall-", dir=target.parent) as d:
        src, lib = Path(d) / "fastcall.c", Path(d) / "lib.so"
        src.write_text(SOURCE)
        flags = ["-O2", "-fPIC", "-shared", "-I", include]
        if sys.platform == "darwin":
            flags += ["-undefined", "dynamic_lookup"]
        try:
            res = subprocess.run([cc, *flags, str(src), "-o", str(lib)], capture_output=True, timeout=120)
        except (OSError, subprocess.SubprocessError):
            return None
        if res.returncode != 0:
            return None
        side = Path(d) / "lib.so.json"
        side.write_text(json.dumps({"format": FORMAT, "sha256": sha256_bytes(lib.read_bytes())}) + "\n")
        os.replace(lib, target)
        os.replace(side, sidecar_path(target))
    return _load(target)


__all__ = ["FORMAT", "SOURCE", "binding"]
