"""``lac export RUN --format c``: the ONNX artifact's graph as a C99 actor, compiled here and parity-gated.

From a run directory, the float ONNX artifact is built first (with its own parity gate against JAX), the
C source is generated from its graph, compiled with the host compiler, and compared with the JAX actor on
the same parity set (1e-5). From an existing ``policy.onnx``, the reference is that file on ONNX Runtime
(itself gated against JAX when it was exported), on observations drawn from its spaces. int8 weights
record their action error and pass the same success gate as ``--quantize int8`` for ONNX and TFLite.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lac.core.atomic import atomic_write_text
from lac.core.errors import UserError
from lac.data.loading import DatasetError, load_singletask
from lac.export.c_actor import DEFAULT_BLOCK, CExportError, generate
from lac.export.gate import ExportError, ExportOptions, ParityError, refuse_a_failed_gate, success_gate
from lac.export.parity import TOLERANCE, measure
from lac.export.parity import parity_observations as draw
from lac.runtime import native
from lac.runtime.backends import BackendError, OnnxBackend
from lac.runtime.integrity import sha256_bytes

C_TOLERANCE = TOLERANCE["onnx"]


def c_paths(out: Path) -> tuple[Path, Path]:
    out = Path(out)
    if out.suffix != ".c":
        raise CExportError(f"--out for a C export names the .c file (its .h goes beside it), got {out}")
    return out, out.with_suffix(".h")


def default_c_path(base: Path, quantize: str | None) -> Path:
    return Path(base) / (f"policy.{quantize}.c" if quantize else "policy.c")


def _source(
    source: Path, checkpoint_file: str | Path | None, opset: int, parity_n: int, int8: bool = False
) -> _Reference:
    """The float ONNX graph of a run directory (exported here, behind its own gate) or of a ``.onnx`` file, and the
    reference it is checked against; for ``int8`` from an ``.onnx`` file, the parity set and calibration take its
    dataset when it is on this machine (loaded for int8 only: a float32 export's parity set needs no data)."""
    # (JAX: lac.export's package imports it, so only where it is used)
    from lac.export.artifact import build_artifact, restore_actor

    if source.is_file():
        try:
            engine = OnnxBackend.from_path(source, verify=True)
        except BackendError as e:
            raise CExportError(str(e)) from None
        meta = engine.metadata
        if not meta or meta.get("format") != "lac-policy":
            raise CExportError(f"{source} is not a LAC ONNX policy (no lac_policy description)")
        if meta.get("precision", "float32") != "float32":
            raise CExportError(
                f"{source} is a {meta['precision']} artifact; the C generator starts from a float32 "
                f"graph (quantize with --quantize int8 on the C export instead)"
            )
        low = np.asarray(meta["observation_space"]["low"], float)
        high = np.asarray(meta["observation_space"]["high"], float)
        dataset_obs = _local_dataset_obs(meta.get("dataset")) if int8 else None
        obs, how = draw(dataset_obs, low, high, n=parity_n)
        calibration = _int8_calibration(dataset_obs, low, high)
        return _Reference(
            source.read_bytes(), meta, engine.run, f"onnxruntime on {source.name}", obs, how, calibration, None
        )
    gate = ExportOptions(parity_n=parity_n)  # the float ONNX graph's own gate
    a = restore_actor(source, checkpoint_file, None, gate)  # (the run is restored once)
    model, meta = build_artifact(a, "onnx", gate, opset, None, f"onnx export of {source}")
    low, high = np.asarray(a.obs_space["low"], float), np.asarray(a.obs_space["high"], float)
    calibration = _int8_calibration(a.dataset_obs, low, high)
    return _Reference(model, meta, a.reference, "jax", a.obs, a.obs_source, calibration, source)


def _local_dataset_obs(dataset: str | None) -> np.ndarray | None:
    """The observations of the artifact's training dataset if it is on this machine (nothing is generated)."""
    if not dataset:
        return None

    try:
        _, train, _ = load_singletask(dataset, make_env=False, with_val=False, progress=False)
    except (DatasetError, UserError, ValueError, OSError):  # not here, or not a name this machine can load
        return None
    return train.observations


def _int8_calibration(dataset_obs: np.ndarray | None, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The int8 C actor's calibration: 1,024 dataset observations (another draw than the parity set's), the states a
    deployed policy meets; without a dataset, the parity set's distribution (in-box random observations)."""
    # (JAX: lac.export's package imports it, so only where it is used)
    from lac.export.artifact import calibration_observations

    if dataset_obs is not None and len(dataset_obs):
        rng = np.random.default_rng(1)
        return np.asarray(dataset_obs[rng.integers(0, len(dataset_obs), 1024)], np.float32)
    return calibration_observations(None, low, high)[0]


@dataclass
class _Reference:
    """What a C export is gated against, and from: the float ONNX graph and the actor it must match."""

    model: bytes  # the float32 ONNX graph the C source is generated from
    meta: dict  # its description
    run: Callable  # the reference actor on a batch (JAX for a run directory, ONNX Runtime for a .onnx)
    name: str  # what the reference is, for the parity record
    obs: np.ndarray  # the parity set
    obs_source: str
    calibration: np.ndarray  # the int8 actor's calibration observations
    run_dir: Path | None  # the run directory, when the source is one


class _Builds:
    """Generate, compile (the native backend's flags) and load C actors in a scratch directory, one compiler per
    precision: the compiler that built the gated actor builds the final one (gcc and clang may round a sum
    differently in its last bit, and the check below compares the two builds bit for bit)."""

    def __init__(self, work: Path, ref: _Reference, desc: dict, c_name: str, h_name: str, block: int) -> None:
        self.work, self.ref, self.desc, self.c_name, self.h_name, self.block = work, ref, desc, c_name, h_name, block
        self.compiler: dict[str, str | None] = {}
        self.count = 0

    def __call__(self, precision: str, figures: dict | None = None) -> tuple[str, str, Any]:
        """``(source, header, backend)`` of the actor in ``precision``; its description carries ``figures``."""
        d = dict(self.desc, precision=precision, **(figures or {}))
        cal = self.ref.calibration if precision == "int8" else None
        src, hdr, _ = generate(self.ref.model, self.h_name, d, precision=precision, block=self.block, calibration=cal)
        tmp = self.work / str(self.count)
        self.count += 1
        tmp.mkdir()
        (tmp / self.c_name).write_text(src)
        (tmp / self.h_name).write_text(hdr)
        if precision not in self.compiler:  # timed once per precision
            self.compiler[precision] = native.choose_compiler(src.encode(), hdr.encode(), True)[0]
        lib = native.build(tmp / self.c_name, out=tmp / "policy.so", cc=self.compiler[precision])
        return src, hdr, native.NativeBackend(lib, source=str(tmp / self.c_name))


def _description(ref: _Reference) -> dict:
    """The C actor's description: its ONNX source's, less the figures of that artifact's own gate and format."""
    skip = ("parity", "quantization", "opset", "conversion_seconds", "input_check_output", "description_sha256")
    desc = {k: v for k, v in ref.meta.items() if k not in skip}
    desc.update(artifact="c", source_artifact="onnx", source_sha256=sha256_bytes(ref.model))
    return desc


def _float_parity(ref: _Reference, float_c: Any, opts: ExportOptions, source: Path) -> dict:
    """The float32 C actor's parity record against the reference (else `ParityError`)."""
    tol = C_TOLERANCE if opts.tolerance is None else float(opts.tolerance)
    parity = measure(ref.run, float_c.run, ref.obs)
    parity.update(tolerance=tol, source=ref.obs_source, reference=ref.name)
    if not parity["max_abs"] <= tol:
        raise ParityError(
            f"C export of {source} failed parity: max |C - {ref.name}| = {parity['max_abs']:.3g} > "
            f"{tol:g} (batch 64 mean {parity['batch_64']['mean_abs']:.3g}); no file was written"
        )
    return parity


_INT8_RECIPE = (
    "int8 weights per output channel, 7-bit activation codes (per feature at the input, per tensor after), int32 "
    "accumulation and fixed-point requantisation, float at the input and after the last layer; calibrated on 1,024 "
    "dataset observations (in-box random ones without a dataset)"
)


def _int8_gate(
    ref: _Reference, float_c: Any, int8_c: Any, parity: dict, opts: ExportOptions, source: Path
) -> tuple[dict, dict]:
    """The int8 C actor's parity and quantization records, past the success gate against the float32 C actor
    (else `QuantizationGateError`)."""
    error = measure(ref.run, int8_c.run, ref.obs)
    error.update(source=ref.obs_source, reference=ref.name)
    gate = success_gate(float_c.run, int8_c.run, ref.meta["env_id"], opts)
    quantization = {
        "scheme": "int8",
        "recipe": _INT8_RECIPE,
        "float_parity": parity,
        "action_error": error,
        "gate": gate,
    }
    refuse_a_failed_gate(gate, error, f"int8 C export of {source}", "no file was written")
    return {**error, "tolerance": None, "gated_by": "success (see quantization.gate)"}, quantization


def _check_can_export(source: Path) -> None:
    if not source.exists():
        raise ExportError(f"{source} does not exist (a run directory or a policy .onnx)")
    if native.find_compiler() is None:
        raise ExportError(
            "the C export compiles its output for the parity gate and needs a C compiler (cc, gcc "
            "or clang; $CC): e.g. apt-get install gcc"
        )


def export_c(
    source: str | Path,
    out: str | Path | None = None,
    options: ExportOptions | None = None,
    *,
    checkpoint_file: str | Path | None = None,
    opset: int = 20,
    block: int = DEFAULT_BLOCK,
) -> tuple[Path, dict]:
    """Write ``policy.c`` and ``policy.h`` (``policy.int8.*`` for int8) for a run directory or a ``.onnx`` file.

    Refused (nothing written) past ``options.tolerance`` (1e-5) against the reference for float32, or past
    ``options.max_success_drop`` of success against the float C actor over ``options.gate_episodes`` for int8.

    Args:
        source: A run directory (its actor is exported to ONNX first) or a deterministic family's ``.onnx``.
        out: The ``.c`` file to write (its ``.h`` beside it); default ``policy.c`` beside the source.
        options: The gates and the quantization ([`ExportOptions`][lac.export.gate.ExportOptions]).
        checkpoint_file: A checkpoint of the run other than its latest.
        opset: The ONNX opset of the intermediate graph.
        block: Output channels per packed float32 weight block (64 for SIMD hosts, 16 on a Cortex-M).

    Returns:
        ``(c_path, metadata)``: the written source and its description (``lac.load`` reads the ``.c``).

    Raises:
        CExportError: The source is a generative family's artifact (it takes noise) or cannot be converted.
        ParityError: The C actor's actions differ from the reference past the tolerance.
        QuantizationGateError: The int8 C actor loses more success than allowed.
    """
    opts, source = options or ExportOptions(), Path(source)
    _check_can_export(source)
    ref = _source(source, checkpoint_file, opset, opts.parity_n, int8=opts.quantize == "int8")
    if ref.meta.get("noise"):
        raise CExportError(
            f"{ref.meta.get('family')} artifacts take noise as a second input; the C export converts "
            f"the deterministic family's actors"
        )
    base = ref.run_dir if ref.run_dir is not None else source.parent
    c_path, h_path = c_paths(Path(out) if out is not None else default_c_path(base, opts.quantize))
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="lac-c-gate-") as work_dir:
        builds = _Builds(Path(work_dir), ref, _description(ref), c_path.name, h_path.name, block)
        _, _, float_c = builds("float32")
        parity = _float_parity(ref, float_c, opts, source)
        figures: dict = {"parity": parity}
        gated = float_c  # the build the final one must compute exactly as
        if opts.quantize:
            _, _, gated = builds("int8")
            parity, quantization = _int8_gate(ref, float_c, gated, parity, opts, source)
            figures = {"parity": parity, "quantization": quantization}
        src, hdr, final = builds(opts.quantize or "float32", figures)
        # The final source differs from the gated one only in its description string: check it computes the same.
        check = np.abs(final.run(ref.obs[:64]) - gated.run(ref.obs[:64])).max()
        if check != 0.0:
            raise ExportError(f"the C actor with its description computes differently ({check:.3g}); not written")
        c_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(h_path, hdr)
        atomic_write_text(c_path, src)
        meta_out = dict(final.metadata)
        meta_out["c_files"] = {
            "source": str(c_path),
            "header": str(h_path),
            "source_bytes": len(src.encode()),
            "seconds": round(time.time() - t0, 2),
        }
        return c_path, meta_out


__all__ = ["C_TOLERANCE", "c_paths", "default_c_path", "export_c"]
