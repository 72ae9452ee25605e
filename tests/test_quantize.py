"""int8 artifacts: quantized with the run's own observations, gated by success against the float artifact."""

import shutil
from pathlib import Path

import numpy as np
import pytest

import lac
import lac.export.artifact as art
import lac.export.gate as gate
from lac.export.artifact import export_policy
from lac.export.gate import ExportOptions, QuantizationGateError
from lac.run.train import restore

INT8_1 = ExportOptions(quantize="int8", gate_episodes=1)


def jax_actor(run_dir):
    run, state, _, _ = restore(run_dir, make_env=False)
    return lambda x: np.asarray(run.agent.sample_actions(state.actor_params, x))


@pytest.mark.parametrize("fmt", ["onnx", "tflite"])
def test_int8_export_records_its_error_and_gate(exported_runs, fmt, tmp_path):
    # a copy: the export writes beside the checkpoints, and the session's runs are only read
    run_dir = Path(shutil.copytree(exported_runs["lac-s"]["run_dir"], tmp_path / "run"))
    path, meta = export_policy(run_dir, fmt, options=ExportOptions(quantize="int8", gate_episodes=2))
    assert path.name == f"policy.int8.{fmt}"
    q = meta["quantization"]
    assert meta["precision"] == "int8" and q["scheme"] == "int8"
    gate = q["gate"]
    assert gate["episodes"] == 2 and 0.0 <= gate["int8_success"] <= 1.0 and 0.0 <= gate["float_success"] <= 1.0
    assert gate["success_drop"] == gate["float_success"] - gate["int8_success"] <= gate["max_success_drop"]
    err = q["action_error"]
    assert 0.0 < err["max_abs"] < 0.3, err  # quantized: not exact, not broken
    assert q["float_parity"]["max_abs"] <= art.TOLERANCE[fmt]
    float_size = exported_runs["lac-s"][fmt].stat().st_size
    assert path.stat().st_size < 0.5 * float_size
    policy = lac.load(path)
    assert policy.integrity == "verified" and policy.metadata["quantization"]["gate"] == gate
    x = np.random.default_rng(3).normal(size=(16, 55)).astype(np.float32)
    a = policy.act(x)
    assert a.shape == (16, 5) and np.all(np.abs(a) <= 1.0)
    np.testing.assert_allclose(policy.act(x[2]), a[2], atol=1e-6)  # batch 1 and batch 16 agree
    assert np.abs(a - jax_actor(run_dir)(x)).max() < 0.3


def _probe_evaluator(run_dir):
    """A stand-in for the episodes: "success" when the policy reproduces the JAX actor's actions on a probe
    set within 0.2. (A CI-sized run solves no puzzle, so real episodes give 0% to both artifacts.)"""
    ref = jax_actor(run_dir)
    probe = np.random.default_rng(11).normal(size=(32, 55)).astype(np.float32)
    target = ref(probe)

    def evaluate(act, env, episodes, seed=0, progress=False):
        ok = float(np.abs(np.stack([act(o) for o in probe]) - target).max() < 0.2)
        return {"episodes": episodes, "success": ok, "return_mean": 0.0, "length_mean": 0.0}

    return evaluate


@pytest.mark.parametrize("fmt", ["onnx", "tflite"])
def test_broken_calibration_is_refused_and_nothing_is_written(exported_runs, tmp_path, monkeypatch, fmt):
    run_dir = exported_runs["lac-s"]["run_dir"]
    monkeypatch.setattr(gate, "_evaluate", _probe_evaluator(run_dir))
    # the stand-in passes a well-calibrated int8 artifact...
    _, meta = export_policy(run_dir, fmt, out=tmp_path / f"good.{fmt}", options=INT8_1)
    assert meta["quantization"]["gate"]["int8_success"] == 1.0
    # ...and a calibration on zeros collapses the actor, which the gate refuses
    monkeypatch.setattr(art, "calibration_observations", lambda d, lo, hi: (np.zeros((64, 55), np.float32), "zeros"))
    out = tmp_path / f"broken.{fmt}"
    with pytest.raises(QuantizationGateError, match=r"refused: success 0.0% against 100.0%.*no artifact was written"):
        export_policy(run_dir, fmt, out=out, options=INT8_1)
    assert not out.exists() and not (tmp_path / f"broken.{fmt}.json").exists()


def test_int8_cli_prints_the_gate(exported_runs, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "p.int8.onnx"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac.cli.main",
            "export",
            str(exported_runs["lac-s"]["run_dir"]),
            "--quantize",
            "int8",
            "--gate-episodes",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "success gate over 1 episodes" in r.stdout and "int8 action error" in r.stdout and out.exists()
