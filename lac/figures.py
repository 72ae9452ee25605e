"""Figures of trained runs that the latency harness times: Figure 1 (each method's score against the batch-1
latency of its own artifact) and Figure 6's actor latencies (``lac report --figure1``, ``--actor-figure``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lac.core.atomic import atomic_write_text
from lac.core.errors import UserError
from lac.data.names import parse
from lac.latency_bench import run_latency
from lac.latency_plot import plot
from lac.report.scaling import actor_points
from lac.report.sweep import seed_stats
from lac.runtime.latency import Protocol, onnx_runner, summarize, time_interleaved
from lac.runtime.zoo import ZooError, resolve


def figure1_from_runs(
    rows: list[dict],
    out: Path,
    zoo: Path | None = None,
    protocol: Protocol = Protocol(),  # noqa: B008 - a frozen dataclass: the default is never mutated
    progress: bool = True,
    log=print,
) -> tuple[Path, dict]:
    """Figure 1 from trained policies: per method of the report's rows, its score over finished seeds (mean and
    sample std) against the batch-1 latency of its trained artifact (a run's ``policy.onnx``, else the zoo's entry
    for its task and preset), all timed in one run of the harness. Writes the figure and, beside it, a JSON of every
    point; returns both."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["method"], []).append(r)
    points = []
    for method, members in groups.items():
        done = [m["score"] for m in members if m["steps_done"] >= m["steps_planned"] and m["score"] is not None]
        if not done:
            log(f"skipped {method}: no finished run")
            continue
        exported = [Path(m["run_dir"]) / "policy.onnx" for m in members]
        artifact = next((p for p in exported if p.exists()), None)
        if artifact is None:
            name = f"{parse(members[0]['env']).task_label}/{members[0]['preset']}"
            try:
                artifact = resolve(name, zoo)
            except ZooError:
                log(f"skipped {method}: no policy.onnx in its runs and no zoo entry {name}; export one of its runs")
                continue
        st = seed_stats(done)
        points.append({"report_method": method, "artifact": str(artifact), "score": st["mean"],
                       "score_std": st["std"], "seeds": st["n"]})  # fmt: skip
    if not points:
        raise UserError("no method has both a finished run and a trained artifact to time")
    doc = run_latency([p["artifact"] for p in points], baselines="none", protocol=protocol, progress=progress)
    timed = [r for r in doc["results"] if "artifact" in r]  # the artifacts' rows, in the order given
    doc["results"] = [{**r, **p, "method": _figure1_label(p["report_method"], r)} for r, p in zip(timed, points)]
    doc["note"] = "Trained artifacts only, no reference graph: each method's own exported actor, timed here."
    env = rows[0]["env"].replace("-singletask", "").removesuffix("-v0")
    path = plot(doc, out, title=f"{env}: success vs batch-1 latency")
    atomic_write_text(Path(out).with_suffix(".json"), json.dumps(doc, indent=2) + "\n")
    return path, doc


def _figure1_label(method: str, timed: dict) -> str:
    """A point's label: the method as the harness names its artifact (LAC-S, FQL + LAC critic, ...), with the
    report's overrides where the method has any."""
    extra = method.split(" ", 1)[1] if " (" in method else ""
    return f"{timed['method']} {extra}".strip()


def actor_latencies(
    rows: list[dict],
    obs_dim: int,
    act_dim: int,
    protocol: Protocol = Protocol(),  # noqa: B008 - a frozen dataclass: the default is never mutated
) -> dict[str, dict]:
    """Figure 6's batch-1 latencies, all measured in this one call: per actor shape of the report's 32-layer LAC
    runs, its trained artifact where a run has ``policy.onnx`` (or its preset's zoo entry), else an untrained
    deterministic graph of the same shape (a deterministic actor's latency depends on its shape, not its
    weights); each says which it is."""
    from lac.export import reference_actors as ref  # (JAX: lac.export's package imports it, so only where it is used)

    calls, sources = {}, {}
    rng = np.random.default_rng(0)
    shapes = {hidden for _, hidden in actor_points(rows)}
    for hidden in sorted(shapes, key=lambda h: [int(x) for x in h.split("x")]):
        members = [r for r in rows if "x".join(map(str, r["actor_hidden"])) == hidden]
        artifact = next((p for p in (Path(r["run_dir"]) / "policy.onnx" for r in members) if p.exists()), None)
        if artifact is None:  # a preset as it is (no overrides) may have its zoo entry for the task
            artifact = next((a for a in map(_zoo_artifact, members) if a is not None), None)
        if artifact is not None:
            model, source = artifact.read_bytes(), str(artifact)
            inputs: tuple = (rng.normal(size=(protocol.batch, obs_dim)).astype(np.float32),)
        else:
            spec = ref.ReferenceSpec(
                hidden, f"Det. {hidden}", "deterministic", hidden=tuple(map(int, hidden.split("x")))
            )
            fn, example = ref.build(spec, obs_dim, act_dim, batch=protocol.batch)
            inputs = tuple(rng.normal(size=x.shape).astype(np.float32) for x in example)
            model, source = ref.to_onnx_bytes(fn, inputs), "untrained graph of the same shape"
        calls[hidden], sources[hidden] = onnx_runner(model, inputs, protocol.threads), source
    seconds = time_interleaved(list(calls.values()), protocol)
    return {h: {**summarize(s, protocol.batch), "source": sources[h]} for h, s in zip(calls, seconds)}


def _zoo_artifact(row: dict) -> Path | None:
    """The zoo's artifact of a run's task and preset when the run is the preset as it is (no overrides)."""
    if row["method"] != row["preset"]:
        return None
    try:
        return resolve(f"{parse(row['env']).task_label}/{row['preset']}")
    except ZooError:
        return None
