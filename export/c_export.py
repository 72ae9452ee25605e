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
from pathlib import Path

import numpy as np

from export.c_actor import DEFAULT_BLOCK, CExportError, generate
from export.parity import TOLERANCE, measure, parity_observations
from lac.core.atomic import atomic_write_text
from runtime.integrity import sha256_bytes

C_TOLERANCE = TOLERANCE["onnx"]


def c_paths(out: Path) -> tuple[Path, Path]:
    out = Path(out)
    if out.suffix != ".c":
        raise CExportError(f"--out for a C export names the .c file (its .h goes beside it), got {out}")
    return out, out.with_suffix(".h")


def default_c_path(base: Path, quantize: str | None) -> Path:
    return Path(base) / (f"policy.{quantize}.c" if quantize else "policy.c")


def _source(source: Path, checkpoint_file: str | Path | None, opset: int, parity_n: int, int8: bool = False):
    """``(onnx_bytes, metadata, reference, parity_obs, parity_source, reference_name, run_dir, calibration)``; for
    ``int8`` from an ``.onnx`` file, the parity set and calibration take its dataset when it is on this machine
    (loaded for int8 only: a float32 export's parity set needs no data)."""
    from export.artifact import _actor_fn, export_policy
    from export.parity import parity_observations as draw
    from runtime.backends import BackendError, OnnxBackend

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
        return source.read_bytes(), meta, engine.run, obs, how, f"onnxruntime on {source.name}", None, calibration
    import jax

    from lac.data.loading import DatasetError
    from lac.run.train import restore

    with tempfile.TemporaryDirectory(prefix="lac-c-export-") as d:
        onnx_path, meta = export_policy(
            source, "onnx", out=Path(d) / "policy.onnx", opset=opset, checkpoint_file=checkpoint_file, parity_n=parity_n
        )
        model = onnx_path.read_bytes()
    run, state, _, _ = restore(source, checkpoint_file, make_env=False)
    reference = jax.jit(_actor_fn(run, state, meta["action_space"]))
    try:
        dataset_obs = run.train_data.observations
    except (AttributeError, DatasetError):
        dataset_obs = None
    low = np.asarray(meta["observation_space"]["low"], float)
    high = np.asarray(meta["observation_space"]["high"], float)
    obs, how = parity_observations(dataset_obs, low, high, n=parity_n)
    calibration = _int8_calibration(dataset_obs, low, high)
    return model, meta, (lambda x: np.asarray(reference(x))), obs, how, "jax", source, calibration


def _local_dataset_obs(dataset: str | None) -> np.ndarray | None:
    """The observations of the artifact's training dataset if it is on this machine (nothing is generated)."""
    if not dataset:
        return None
    from lac.core.errors import UserError
    from lac.data.loading import DatasetError, load_singletask

    try:
        _, train, _ = load_singletask(dataset, make_env=False, with_val=False, progress=False)
    except (DatasetError, UserError, ValueError, OSError):  # not here, or not a name this machine can load
        return None
    return train.observations


def _int8_calibration(dataset_obs: np.ndarray | None, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The int8 C actor's calibration: 1,024 dataset observations (another draw than the parity set's), the states a
    deployed policy meets; without a dataset, the parity set's distribution (in-box random observations)."""
    from export.artifact import calibration_observations

    if dataset_obs is not None and len(dataset_obs):
        rng = np.random.default_rng(1)
        return np.asarray(dataset_obs[rng.integers(0, len(dataset_obs), 1024)], np.float32)
    return calibration_observations(None, low, high)[0]


def export_c(
    source: str | Path,
    out: str | Path | None = None,
    quantize: str | None = None,
    checkpoint_file: str | Path | None = None,
    opset: int = 20,
    parity_n: int = 1000,
    block: int = DEFAULT_BLOCK,
    tolerance: float | None = None,
    max_success_drop: float = 0.05,
    gate_episodes: int = 50,
    gate_seed: int = 0,
    progress: bool = False,
) -> tuple[Path, dict]:
    """Write ``policy.c`` and ``policy.h`` (``policy.int8.*`` for int8) for a run directory or a ``.onnx`` file.

    Refused (nothing written) past ``tolerance`` (1e-5) against the reference for float32, or past
    ``max_success_drop`` of success against the float C actor over ``gate_episodes`` for int8.
    """
    from export.artifact import ExportError, ParityError, QuantizationGateError, success_gate
    from runtime.native import NativeBackend, build, choose_compiler, find_compiler

    if quantize not in (None, "int8"):
        raise ExportError(f"unknown quantization {quantize!r}; choose int8 (or none for float32)")
    source = Path(source)
    if not source.exists():
        raise ExportError(f"{source} does not exist (a run directory or a policy .onnx)")
    if find_compiler() is None:
        raise ExportError(
            "the C export compiles its output for the parity gate and needs a C compiler (cc, gcc "
            "or clang; $CC): e.g. apt-get install gcc"
        )
    model, meta, reference, obs, how, ref_name, run_dir, calibration = _source(
        source, checkpoint_file, opset, parity_n, int8=quantize == "int8"
    )
    if meta.get("noise"):
        raise CExportError(
            f"{meta.get('family')} artifacts take noise as a second input; the C export converts "
            f"the deterministic family's actors"
        )
    base = run_dir if run_dir is not None else source.parent
    c_path, h_path = c_paths(Path(out) if out is not None else default_c_path(base, quantize))
    desc = {
        k: v
        for k, v in meta.items()
        if k
        not in ("parity", "quantization", "opset", "conversion_seconds", "input_check_output", "description_sha256")
    }
    desc.update(artifact="c", source_artifact="onnx", source_sha256=sha256_bytes(model))
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="lac-c-gate-") as work_dir:
        work = Path(work_dir)

        builds: list[Path] = []
        compiler: dict[str, str | None] = {}  # per precision, the compiler its gated build used (gcc and clang
        # round differently in the last bit, so the check below compares builds by one compiler)

        def compile_and_run(precision: str, figures: dict | None):
            """Generate, compile (the flags the native backend uses) and load; the description carries ``figures``."""
            d = dict(desc, precision=precision, **(figures or {}))
            cal = calibration if precision == "int8" else None
            src, hdr, _ = generate(model, h_path.name, d, precision=precision, block=block, calibration=cal)
            tmp = work / str(len(builds))
            tmp.mkdir()
            (tmp / c_path.name).write_text(src)
            (tmp / h_path.name).write_text(hdr)
            if precision not in compiler:  # timed once per precision: the final build must use the gated one's
                compiler[precision] = choose_compiler(src.encode(), hdr.encode(), True)[0]
            lib = build(tmp / c_path.name, out=tmp / "policy.so", cc=compiler[precision])
            builds.append(lib)
            return src, hdr, NativeBackend(lib, source=str(tmp / c_path.name))

        _, _, float_c = compile_and_run("float32", None)
        tol = C_TOLERANCE if tolerance is None else float(tolerance)
        parity = measure(reference, float_c.run, obs)
        parity.update(tolerance=tol, source=how, reference=ref_name)
        if not parity["max_abs"] <= tol:
            raise ParityError(
                f"C export of {source} failed parity: max |C - {ref_name}| = {parity['max_abs']:.3g} > "
                f"{tol:g} (batch 64 mean {parity['batch_64']['mean_abs']:.3g}); no file was written"
            )
        quantization = None
        if quantize:
            _, _, int8_c = compile_and_run("int8", None)
            error = measure(reference, int8_c.run, obs)
            error.update(source=how, reference=ref_name)
            gate = success_gate(
                float_c.run, int8_c.run, meta["env_id"], gate_episodes, gate_seed, max_success_drop, progress
            )
            quantization = {
                "scheme": "int8",
                "recipe": "int8 weights per output channel, 7-bit activation codes (per feature at the input, "
                "per tensor after), int32 accumulation and fixed-point requantisation, float at the input and "
                "after the last layer; calibrated on 1,024 dataset observations (in-box random ones without a "
                "dataset)",
                "float_parity": parity,
                "action_error": error,
                "gate": gate,
            }
            if gate["success_drop"] > max_success_drop:
                raise QuantizationGateError(
                    f"int8 C export of {source} refused: success {100 * gate['int8_success']:.1f}% against "
                    f"{100 * gate['float_success']:.1f}% for float over the same {gate_episodes} episodes, a drop of "
                    f"{100 * gate['success_drop']:.1f} points > {100 * max_success_drop:g} allowed (max action error "
                    f"{error['max_abs']:.3g}); no file was written"
                )
            parity = {**error, "tolerance": None, "gated_by": "success (see quantization.gate)"}
        figures = {"parity": parity} if quantization is None else {"parity": parity, "quantization": quantization}
        src, hdr, final = compile_and_run(quantize or "float32", figures)
        # The final source differs from the gated one only in its description string: check it computes the same.
        check = np.abs(final.run(obs[:64]) - (int8_c if quantize else float_c).run(obs[:64])).max()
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
