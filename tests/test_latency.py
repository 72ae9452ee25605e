import itertools
import json
import subprocess
import sys

import numpy as np
import pytest

from lac.export import reference_actors as ref
from lac.latency_bench import markdown_table, run_latency
from lac.latency_plot import plot
from lac.runtime.latency import Protocol, summarize, time_calls, time_interleaved

SMALL = dict(hidden=(64, 64), critic_hidden=(64, 64))


def test_time_calls_and_summary_are_ordered_and_non_negative():
    p = Protocol(warmup=3, iters=200)
    s = summarize(time_calls(lambda: sum(range(200)), p))
    assert s["iters"] == 200
    assert 0 <= s["min_ms"] <= s["p50_ms"] <= s["p90_ms"] <= s["p99_ms"]
    assert s["mean_ms"] > 0


def test_protocol_is_validated():
    with pytest.raises(ValueError):
        Protocol(iters=0).validate()
    with pytest.raises(ValueError, match="rounds"):
        Protocol(iters=5, rounds=6).validate()


def test_graphs_of_one_run_are_timed_in_interleaved_rounds():
    # each graph gets its warm-up and its slice of the timed calls in every round, the graphs taking turns, so that a
    # change of load during the run falls on all of them; the slices add up to iters for each graph
    order: list[int] = []
    calls = [lambda k=k: order.append(k) for k in range(3)]
    times = time_interleaved(calls, Protocol(warmup=2, iters=7, rounds=3))
    assert [len(t) for t in times] == [7, 7, 7] and all((t >= 0).all() for t in times)
    runs = [(k, len(list(g))) for k, g in itertools.groupby(order)]
    assert [k for k, _ in runs] == [0, 1, 2] * 3  # three rounds, the graphs in turn in each
    assert [n for _, n in runs] == [2 + 2] * 3 + [2 + 2] * 3 + [2 + 3] * 3  # warm-up + a slice of 2, 2 and 3
    alone: list[int] = []
    assert len(time_calls(lambda: alone.append(0), Protocol(warmup=2, iters=7, rounds=3))) == 7
    assert len(alone) == 2 + 7  # one graph alone is one round: one warm-up


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["flow", "diffusion"])
def test_the_ten_step_graph_runs_its_network_ten_times(kind):
    # what makes a 10-step generative actor slower at batch 1 is structural (ten passes of its network); that it
    # is slower in wall time is measured by the latency harness, not asserted here (shared machines are noisy)
    import collections

    import onnx
    import onnxruntime as ort

    gemms, outs = {}, {}
    for steps in (1, 10):
        spec = ref.ReferenceSpec(str(steps), f"{steps} steps", kind, steps=steps, **SMALL)
        fn, ex = ref.build(spec, 55, 5)
        inputs = tuple(np.random.default_rng(0).normal(size=x.shape).astype(np.float32) for x in ex)
        model = ref.to_onnx_bytes(fn, inputs)
        gemms[steps] = collections.Counter(n.op_type for n in onnx.load_from_string(model).graph.node)["Gemm"]
        sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
        outs[steps] = sess.run(None, dict(zip([i.name for i in sess.get_inputs()], inputs)))[0]
        np.testing.assert_allclose(outs[steps], np.asarray(fn(*inputs)), atol=1e-5)
    assert gemms[1] == len(SMALL["hidden"]) + 1 and gemms[10] == 10 * gemms[1], gemms
    assert np.all(np.abs(outs[10]) <= 1.0) and not np.allclose(outs[10], outs[1])


def test_reference_graphs_have_the_stated_structure():
    b = ref.BASELINES
    assert b["IDQL"].steps == 10 and b["IDQL"].candidates == 32
    assert b["IFQL"].steps == 10 and b["IFQL"].candidates == 32
    assert b["FBRAC"].steps == b["FAWAC"].steps == 10
    assert all(b[n].steps == 1 for n in ("IQL", "ReBRAC", "SRPO", "CAC", "FQL"))
    assert all(s.hidden == (512, 512, 512, 512) for s in b.values())
    fn, ex = ref.build(ref.with_fields(b["IDQL"], hidden=(32,), critic_hidden=(32,)), 7, 3, batch=4)
    out = np.asarray(fn(*[np.random.default_rng(0).normal(size=x.shape).astype(np.float32) for x in ex]))
    assert ex[1].shape == (4 * 32, 11, 3) and out.shape == (4, 3) and np.all(np.abs(out) <= 1)


def test_harness_json_schema_and_table(exported_runs, tmp_path):
    doc = run_latency(
        [exported_runs["lac-s"]["onnx"]],
        baselines="FBRAC",
        backends=("onnxruntime",),
        protocol=Protocol(warmup=2, iters=30),
        hidden=(64, 64),
        progress=False,
    )
    json.dumps(doc)  # JSON-able
    assert doc["protocol"] == {"warmup": 2, "iters": 30, "threads": 1, "batch": 1, "rounds": 10}
    assert {"cpu", "cores", "versions"} <= set(doc["machine"]) and "onnxruntime" in doc["machine"]["versions"]
    assert "untrained" in doc["note"]
    methods = [r["method"] for r in doc["results"]]
    assert methods.count("LAC-S") == 1 and "FBRAC" in methods and "LAC-L" in methods
    art = next(r for r in doc["results"] if r.get("artifact") == "onnx")  # the exported actor (preset tiny)
    assert art["method"] == "LAC (tiny)" and art["source"].endswith("policy.onnx") and art["training_step"] == 30
    assert 0 <= art["parity_max_abs"] <= 1e-5  # the export's parity, as the artifact records it
    for r in doc["results"]:
        assert 0 <= r["p50_ms"] <= r["p90_ms"] <= r["p99_ms"] and r["mean_ms"] > 0 and r["iters"] == 30
        assert r["speedup_vs_lac_s"] > 0
    lac_s = next(r for r in doc["results"] if r["method"] == "LAC-S")
    assert lac_s["source"] == "reference graph (untrained)" and lac_s["speedup_vs_lac_s"] == 1.0
    table = markdown_table(doc)
    assert "| FBRAC | Flow, 10 steps | onnxruntime |" in table
    out = plot(doc, tmp_path / "fig.png", scores={"FBRAC": 10.0, "LAC-S": 20.0})
    assert out.exists() and out.stat().st_size > 1000


@pytest.mark.slow
def test_bench_cli(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac.cli.main",
            "bench",
            "latency",
            "--baselines",
            "FQL",
            "--hidden",
            "32",
            "--warmup",
            "1",
            "--iters",
            "20",
            "--no-progress",
            "--json",
            str(tmp_path / "r.json"),
            "--markdown",
            str(tmp_path / "r.md"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((tmp_path / "r.json").read_text())
    assert {x["method"] for x in doc["results"]} == {"FQL", "LAC-S", "LAC-L"}
    assert "| FQL |" in (tmp_path / "r.md").read_text()
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "bench", "plot", str(tmp_path / "r.json"), "-o", str(tmp_path / "f.png")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "no method has a score" in r.stderr


def test_jax_backend_runs_the_same_graphs():
    doc = run_latency(
        [], baselines="FQL", backends=("jax",), protocol=Protocol(warmup=2, iters=20), hidden=(32,), progress=False
    )
    assert {r["method"] for r in doc["results"]} == {"FQL", "LAC-S", "LAC-L"}
    assert all(r["backend"] == "jax" and r["mean_ms"] > 0 for r in doc["results"])


def test_int8_artifact_is_timed_next_to_float_with_its_size(exported_runs, tmp_path):
    from lac.export.artifact import export_policy
    from lac.export.gate import ExportOptions

    run_dir = exported_runs["lac-s"]["run_dir"]
    int8, _ = export_policy(
        run_dir, "onnx", out=tmp_path / "p.int8.onnx", options=ExportOptions(quantize="int8", gate_episodes=1)
    )
    doc = run_latency(
        [exported_runs["lac-s"]["onnx"], int8],
        baselines="none",
        backends=("onnxruntime",),
        protocol=Protocol(warmup=2, iters=20),
        progress=False,
    )
    rows = {r["method"]: r for r in doc["results"] if "artifact" in r}
    assert set(rows) == {"LAC (tiny)", "LAC (tiny) int8"}
    assert rows["LAC (tiny) int8"]["precision"] == "int8" and rows["LAC (tiny)"]["precision"] == "float32"
    assert rows["LAC (tiny) int8"]["bytes"] < rows["LAC (tiny)"]["bytes"] / 2
    table = markdown_table(doc)
    assert "artifact (int8)" in table and f"{rows['LAC (tiny) int8']['bytes'] / 1024:.1f}" in table


def test_plot_from_run_directories_skips_unexported_runs_and_rereads_scores(exported_runs, tmp_path, capsys):
    """Figure 1 from run dirs: success from each run's summary.json, a run with no ONNX export skipped with
    the command that fixes it; a latency JSON's scores are re-read from the runs, stale ones warned about."""
    import shutil

    from lac import latency_bench as bench
    from lac.cli.main import main

    run = tmp_path / "run"
    shutil.copytree(exported_runs["lac-s"]["run_dir"], run)
    (run / "summary.json").write_text(json.dumps({"steps": 30, "score": 0.3}))
    bare = tmp_path / "bare"
    bare.mkdir()
    (tmp_path / "tflite_only").mkdir()
    shutil.copy(run / "policy.tflite", tmp_path / "tflite_only" / "policy.tflite")
    assert (
        main(
            [
                "bench",
                "plot",
                str(run),
                str(bare),
                str(tmp_path / "tflite_only"),
                "--warmup",
                "2",
                "--iters",
                "20",
                "--json",
                str(tmp_path / "lat.json"),
                "-o",
                str(tmp_path / "fig.png"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert f"skipped {bare}: no exported policy; export it with `lac export {bare}`" in out
    assert "only policy.tflite" in out and (tmp_path / "fig.png").stat().st_size > 1000
    doc = json.loads((tmp_path / "lat.json").read_text())
    art = next(r for r in doc["results"] if r.get("artifact"))
    assert art["score"] == pytest.approx(30.0) and art["score_step"] == 30
    (run / "summary.json").write_text(json.dumps({"steps": 60, "score": 0.5}))  # trained on, not re-exported
    warnings = []
    bench.refresh_scores(doc, log=warnings.append)
    art = next(r for r in doc["results"] if r.get("artifact"))
    assert art["score"] == pytest.approx(50.0)
    assert len(warnings) == 1 and "artifact is from step 30" in warnings[0] and "step 60" in warnings[0]
    with pytest.raises(Exception, match="none of the run directories has a policy.onnx"):
        bench.plot_inputs([bare])


def test_the_native_backend_times_c_artifacts_and_the_reference_graphs_that_convert(exported_runs, c_exports):
    doc = run_latency(
        [c_exports["float32"], exported_runs["lac-s"]["onnx"]],
        baselines="FQL,ReBRAC",
        backends=("native", "onnxruntime"),
        protocol=Protocol(warmup=2, iters=20),
        hidden=(32,),
        progress=False,
    )
    native = {r["method"]: r for r in doc["results"] if r["backend"] == "native"}
    # the C artifact, and the deterministic reference graphs; FQL's graph takes noise and does not convert
    assert set(native) == {"LAC (tiny)", "ReBRAC", "LAC-S", "LAC-L"}
    assert native["LAC (tiny)"]["artifact"] == "c" and native["LAC (tiny)"]["mean_ms"] > 0
    onnx = [r for r in doc["results"] if r["backend"] == "onnxruntime" and "artifact" in r]
    assert [r["artifact"] for r in onnx] == ["onnx"]  # each artifact runs on the engine of its format only


@pytest.mark.parametrize(("lo", "hi", "subs_kept"), [(0.004, 0.6, True), (0.0035, 200.0, False)])
def test_latency_ticks_stand_apart_over_any_range(lo, hi, subs_kept):
    # Figure 1's x axis: 1-2-5 ticks per decade while their labels fit, fewer once the range is too wide for them
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lac.latency_plot import latency_ticks

    fig, ax = plt.subplots(figsize=(7, 4.6))
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    latency_ticks(ax)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    shown = [(x, t) for x, t in zip(ax.get_xticks(), ax.get_xticklabels()) if lo <= x <= hi and t.get_text()]
    boxes = [t.get_window_extent(renderer) for _, t in shown]
    assert len(shown) >= 3
    assert not any(a.overlaps(b) for a, b in itertools.pairwise(boxes))
    texts = [t.get_text() for _, t in shown]
    assert ("20 us" in texts) == subs_kept  # a 2 of 1-2-5 is kept only where the labels fit
    assert all(t.endswith((" us", " ms")) for t in texts)
    plt.close(fig)


def test_figure1_labels_fit_inside_the_axes_over_no_other_point_or_label():
    # the scene figure's crowded corner: four methods within a decade and a few points of success, the slowest of
    # them with the longest label, where it once went to the left of its point, over another point's label
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.transforms import Bbox

    from lac.latency_plot import _fit_labels_right, _place_labels

    points = [
        (0.009, 89.3, "LAC-S"),
        (0.009, 31.0, "TD3+BC"),
        (0.0498, 68.0, "FQL"),
        (0.0499, 62.7, "FQL + LAC critic"),
        (2.21, 11.3, "CAC"),
        (3.18, 11.7, "CAC + LAC critic"),
        (10.1, 35.3, "IDQL"),
        (12.9, 17.3, "IDQL + LAC critic"),
    ]
    fig, ax = plt.subplots(figsize=(7, 4.6))
    ax.scatter([p[0] for p in points], [p[1] for p in points])
    ax.set_xscale("log")
    ax.set_xlim(0.009 / 2.5, 12.9 * 4)
    ax.set_ylim(-5, 110)
    fig.tight_layout()
    _fit_labels_right(ax, points)
    assert ax.get_xlim()[1] > 12.9 * 4  # widened for "IDQL + LAC critic"
    _place_labels(ax, points)
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    labels = {t.get_text(): t for t in ax.texts}
    assert set(labels) == {p[2] for p in points}
    boxes = {name: t.get_window_extent(renderer) for name, t in labels.items()}
    for *_, name in points:
        box = boxes[name]
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1
        assert not any(box.overlaps(b) for other, b in boxes.items() if other != name)
        for ox, oy, other in points:
            if other != name:
                px, py = ax.transData.transform((ox, oy))
                assert not box.overlaps(Bbox.from_extents(px - 5, py - 5, px + 5, py + 5)), (name, other)
    px, _ = ax.transData.transform((12.9, 17.3))
    assert boxes["IDQL + LAC critic"].x0 > px  # the slowest point's label is on its right
    plt.close(fig)
