"""``lac bench``: per-action latency of LAC actors and reference generative actors, one protocol.

Every graph, LAC artifact or reference, runs through the same backend and the same timing loop.
Reference actors are exported with the same exporter (jax2onnx / jax2tf) as LAC actors.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

import lac
from lac.core.errors import UserError
from lac.run.rundir import RunDir
from lac.runtime.latency import (
    Protocol,
    machine_info,
    native_runner,
    onnx_runner,
    summarize,
    tflite_runner,
    time_interleaved,
)

BACKENDS = ("onnxruntime", "tflite", "native", "jax")
FORMAT_BACKEND = {"onnx": "onnxruntime", "tflite": "tflite", "c": "native"}
UNTRAINED_NOTE = (
    "Reference actors are untrained graphs with each method's inference structure (network "
    "size, denoising/integration steps, candidate sampling and critic selection): their latency "
    "depends on structure, not weights. LAC actors given as artifacts are the real exported actors."
)


def _jax_runner(fn, inputs):
    import jax  # (the train extra: JAX only where the training side runs)

    f = jax.jit(fn)
    dev = [jax.device_put(x) for x in inputs]

    def call():
        return f(*dev).block_until_ready()

    return call


# A trained family stands in for the untrained reference graph of the same name.
FAMILY_METHOD = {
    "deterministic": "LAC",
    "fql": "FQL",
    "fawac": "FAWAC",
    "idql": "IDQL",
    "cac": "CAC",
    "rebrac": "ReBRAC",
}


def method_name(preset: str, family: str) -> str:
    if preset in ("lac-s", "lac-l"):
        return preset.upper()
    if preset == "td3bc":
        return "TD3+BC"
    base = FAMILY_METHOD.get(family, preset)
    if family == "deterministic":
        return f"LAC ({preset})"
    return f"{base} + LAC critic" if preset.endswith("+lac") else (base if preset == family else f"{base} ({preset})")


def _actor_text(family: str, hidden, steps: int, noise: dict, critic_in_graph: bool = False) -> str:
    size = f"[{hidden[0]}]x{len(hidden)}" if hidden else ""
    if family in ("deterministic", "rebrac"):
        return f"Det. {size}".strip()
    kind = {"fql": "Distilled flow", "fawac": "Flow", "idql": "Diffusion", "cac": "Consistency"}.get(family, family)
    text = f"{kind} {size}, {steps} step{'s' if steps != 1 else ''}"
    shape = noise.get("shape") or []
    if critic_in_graph and len(shape) == 3:  # (candidates, steps, act_dim): the critic ranks the candidates
        text += f" x {shape[0]} candidates + critic"
    return text


def _artifact_entry(path: Path) -> dict:
    """A LAC policy artifact (``.onnx``/``.tflite``, or a run dir holding one) and what it says of itself."""
    policy = lac.load(path)
    meta = policy.metadata
    preset = str(meta.get("preset", "lac"))
    family = meta.get("family", "deterministic")
    name = method_name(preset, family)
    precision = meta.get("precision", "float32")
    if precision != "float32":
        name += f" {precision}"
    if meta.get("inference"):  # another inference of a trained run (lac export --num-samples ...)
        name += " (" + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in sorted(meta["inference"].items())) + ")"
    hidden = meta.get("actor_hidden", [])
    noise = meta.get("noise") or {}
    entry = {
        "method": name,
        "actor": _actor_text(
            family,
            hidden,
            meta.get("steps_at_inference", 1),
            noise,
            bool(meta.get("critic_in_graph", family == "idql")),
        ),
        "source": str(policy.source),
        "artifact": meta["artifact"],
        "preset": preset,
        "precision": precision,
        "family": family,
        "noise_shape": list(noise.get("shape", [])),
        "bytes": Path(getattr(policy._backend, "library", policy.source)).stat().st_size,
        "env_id": meta.get("env_id"),
        "training_step": meta.get("training_step"),
        "parity_max_abs": (meta.get("parity") or {}).get("max_abs"),
        "obs_dim": int(policy.observation_space.shape[0]),
    }
    entry.update(run_score(policy.source))
    return entry


def artifact_eval_path(artifact) -> Path:
    """Where an artifact's own evaluation is kept: beside it, ``.eval.json`` for its suffix."""
    return Path(artifact).with_suffix(".eval.json")


def _other_inference(artifact: Path) -> bool:
    """An artifact exported with other inference settings than its run's (``policy.num_samples-1.onnx`` ...)."""
    return artifact.suffix in (".onnx", ".tflite") and artifact.stem not in ("policy", "policy.int8")


def run_score(source) -> dict:
    """The success (%) an artifact is plotted with, the step it was scored at and where it comes from; {} if none.

    The run's artifact takes the run's score (summary.json beside it). An artifact with other inference settings
    (CAC's one pass, IDQL with one candidate) acts otherwise than the run was evaluated, so it takes only its own
    evaluation, ``lac eval --policy ARTIFACT --json`` written to `artifact_eval_path`.
    """
    source = Path(source)
    if _other_inference(source):
        own = artifact_eval_path(source)
        if not own.exists():
            return {}
        e = json.loads(own.read_text())
        if e.get("success") is None or Path(str(e.get("policy", ""))).name != source.name:
            return {}
        return {
            "score": 100.0 * e["success"],
            "score_step": e.get("training_step"),
            "score_from": f"the artifact's own evaluation ({e['episodes']} episode{'s' if e['episodes'] != 1 else ''}, "
            f"seed {e.get('seed')})",
        }
    summary = RunDir(source.parent).summary_file
    if not summary.exists():
        return {}
    s = json.loads(summary.read_text())
    if s.get("score") is None:
        return {}
    return {"score": 100.0 * s["score"], "score_step": s.get("steps"), "score_from": "the run's summary.json"}


def plot_inputs(paths, log=print) -> list[str]:
    """The artifacts Figure 1 can time (ONNX Runtime): a run directory without ``policy.onnx`` is skipped
    with a message saying how to export it; an error only when nothing is left."""
    keep = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "policy.onnx").exists():
            why = (
                "only policy.tflite (Figure 1 times ONNX Runtime)"
                if (p / "policy.tflite").exists()
                else "no exported policy"
            )
            log(f"skipped {p}: {why}; export it with `lac export {p}`")
            continue
        keep.append(str(p))
    if not keep:
        raise UserError("none of the run directories has a policy.onnx to time; run `lac export RUN_DIR` first")
    return keep


def refresh_scores(doc: dict, log=print) -> dict:
    """Success from each artifact's run as it is now (a latency JSON keeps what its runs had when measured);
    a warning where the score is from a later step than the exported artifact."""
    for r in doc["results"]:
        if r.get("artifact") and Path(str(r.get("source", ""))).exists():
            r.pop("score", None)
            r.update(run_score(r["source"]))
            if r.get("score") is None and _other_inference(Path(r["source"])):
                own = artifact_eval_path(r["source"])
                log(
                    f"no score for {r['method']}: it acts otherwise than its run was evaluated; evaluate the "
                    f"artifact itself: lac eval --policy {r['source']} --episodes 50 --json {own}"
                )
        step, scored = r.get("training_step"), r.get("score_step")
        if r.get("score") is not None and step is not None and scored is not None and int(step) != int(scored):
            log(
                f"warning: {r['method']}: the artifact is from step {step} but its run's score is from step "
                f"{scored}; export the run again (`lac export RUN_DIR`) to plot its final actor"
            )
    return doc


def run_latency(
    policies=(),
    baselines: str = "all",
    backends=("onnxruntime",),
    protocol: Protocol = Protocol(),  # noqa: B008 - a frozen dataclass: the default is never mutated
    obs_dim: int | None = None,
    act_dim: int = 5,
    candidates: int | None = None,
    hidden: tuple[int, ...] | None = None,
    progress: bool = True,
    log=print,
) -> dict:
    """Measure every (graph, backend) pair; return the results document (JSON-able)."""
    from lac.export import reference_actors as ref  # (JAX: lac.export's package imports it, so only where it is used)

    protocol.validate()
    for b in backends:
        if b not in BACKENDS:
            raise UserError(f"unknown backend {b!r}; choose from {', '.join(BACKENDS)} or all")
    artifacts = [_artifact_entry(Path(p)) for p in policies]
    if obs_dim is None:
        obs_dim = artifacts[0]["obs_dim"] if artifacts else 55  # puzzle-3x3's observation size
    specs = _reference_specs(baselines, artifacts, candidates, hidden, ref)
    rng = np.random.default_rng(0)
    jobs = []
    for spec in specs:
        fn, example = ref.build(spec, obs_dim, act_dim, batch=protocol.batch)
        inputs = tuple(rng.normal(size=x.shape).astype(np.float32) for x in example)
        entry = {
            "method": spec.name,
            "actor": spec.actor,
            "source": "reference graph (untrained)",
            "steps": spec.steps,
            "candidates": spec.candidates,
            "hidden": list(spec.hidden),
        }
        jobs.append((entry, fn, inputs))
    for art in artifacts:
        jobs.append((art, None, None))

    bar = None
    total = len(jobs) * len(backends) * (protocol.iters)
    if progress:
        from tqdm import tqdm  # (the train extra)

        bar = tqdm(total=total, desc="latency", unit="call", dynamic_ncols=True)
    results = []
    for backend in backends:  # every graph of a backend in the same interleaved rounds
        timed = []
        for entry, fn, inputs in jobs:
            call = _make_call(entry, fn, inputs, backend, protocol, ref)
            if call is not None:
                timed.append((entry, call))
            elif bar is not None:
                bar.update(protocol.iters)
        if bar is not None:
            bar.set_postfix_str(f"{len(timed)} graphs / {backend}")
        seconds = time_interleaved([c for _, c in timed], protocol, bar.update if bar is not None else None)
        results += [{**e, "backend": backend, **summarize(s, protocol.batch)} for (e, _), s in zip(timed, seconds)]
    if bar is not None:
        bar.close()
    for backend in backends:
        rows = [r for r in results if r["backend"] == backend]
        base = next((r for r in rows if r["method"] == "LAC-S" and "artifact" in r), None) or next(
            (r for r in rows if r["method"] == "LAC-S"), None
        )
        for r in rows:
            r["speedup_vs_lac_s"] = r["mean_ms"] / base["mean_ms"] if base else None
    return {
        "protocol": {**protocol.__dict__},
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "note": UNTRAINED_NOTE,
        "machine": machine_info(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": results,
    }


def _reference_specs(baselines: str, artifacts: list[dict], candidates: int | None, hidden, ref) -> list:
    """The untrained reference graphs to time: the baselines asked for (``all``, ``none`` or names), less the
    methods a trained artifact stands for, plus LAC-S (the reference point) unless an artifact is it."""
    if baselines in ("all", ""):
        names = list(ref.BASELINES)
    elif baselines == "none":
        names = []
    else:
        names = [n.strip() for n in baselines.split(",") if n.strip()]
        unknown = [n for n in names if n not in ref.BASELINES]
        if unknown:
            raise UserError(f"unknown baselines {unknown}; choose from {', '.join(ref.BASELINES)}")
    specs = [
        ref.with_fields(
            ref.BASELINES[n], candidates=candidates if ref.BASELINES[n].candidates > 1 else None, hidden=hidden
        )
        for n in names
    ]
    have = {a["method"] for a in artifacts}
    trained = {FAMILY_METHOD[a["family"]] for a in artifacts if a.get("family", "deterministic") != "deterministic"}
    specs = [s for s in specs if s.name not in trained]  # untrained graphs only for methods not trained
    return specs + [s for k, s in ref.LAC_REFERENCES.items() if k not in have]  # LAC-S is the reference point


def _make_call(entry, fn, inputs, backend, protocol: Protocol, ref):
    if fn is None:  # a LAC artifact: its own file, on the engine that reads its format
        if FORMAT_BACKEND.get(entry["artifact"]) != backend:
            return None
        rng = np.random.default_rng(1)
        inputs = [rng.normal(size=(protocol.batch, entry["obs_dim"])).astype(np.float32)]
        if entry.get("noise_shape"):
            inputs.append(rng.standard_normal((protocol.batch, *entry["noise_shape"]), dtype=np.float32))
        if backend == "native":
            return native_runner(entry["source"], tuple(inputs))
        model = Path(entry["source"]).read_bytes()
        runner = onnx_runner if backend == "onnxruntime" else tflite_runner
        return runner(model, tuple(inputs), protocol.threads)
    if backend == "native":  # a reference graph the C generator converts (the deterministic ones)
        return _native_reference(ref.to_onnx_bytes(fn, inputs), inputs)
    if backend == "onnxruntime":
        return onnx_runner(ref.to_onnx_bytes(fn, inputs), inputs, protocol.threads)
    if backend == "tflite":
        return tflite_runner(ref.to_tflite_bytes(fn, inputs), inputs, protocol.threads)
    return _jax_runner(fn, inputs)


_NATIVE_WORK: list = []  # the reference graphs' C sources, kept while their runners time them


def _native_reference(model: bytes, inputs):
    """A reference graph as C, compiled into the native cache; None for a graph the generator does not convert
    (a generative one: it takes noise, and its sampling loop uses operators beyond the deterministic set)."""
    # (JAX: lac.export's package imports it, so only where it is used)
    from lac.export.c_actor import CExportError, generate

    if len(inputs) > 1:
        return None
    try:
        src, hdr, _ = generate(model, "reference.h", {})
    except CExportError:
        return None
    work = tempfile.TemporaryDirectory(prefix="lac-bench-native-")  # removed when the command ends
    _NATIVE_WORK.append(work)
    d = Path(work.name)
    (d / "reference.c").write_text(src)
    (d / "reference.h").write_text(hdr)
    return native_runner(d / "reference.c", inputs)


def markdown_table(doc: dict) -> str:
    rows = [
        "| Method | Actor (inference) | Backend | Mean (ms) | p50 | p90 | p99 | Speed-up vs LAC-S | Size (KiB) "
        "| Source |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in doc["results"]:
        sp = r.get("speedup_vs_lac_s")
        src = f"artifact ({r.get('precision', 'float32')})" if "artifact" in r else "reference"
        size = f"{r['bytes'] / 1024:.1f}" if "bytes" in r else ""
        rows.append(
            f"| {r['method']} | {r['actor']} | {r['backend']} | {r['mean_ms']:.4f} | {r['p50_ms']:.4f} | "
            f"{r['p90_ms']:.4f} | {r['p99_ms']:.4f} | {'' if sp is None else f'{sp:.2f}x'} | {size} | {src} |"
        )
    p = doc["protocol"]
    m = doc["machine"]
    rows.append("")
    rows.append(
        f"Batch {p['batch']}, {p['warmup']} warm-up + {p['iters']} measured calls ({p.get('rounds', 1)} interleaved "
        f"round(s)), {p['threads']} thread(s); "
        f"{m['cpu']} ({m['cores']} cores). {doc['note']}"
    )
    return "\n".join(rows) + "\n"
