"""A run directory's layout (lac.run.rundir): one place names a run's files, checkpoints and buffers, and answers
whether it is a run, how far it got and whether it finished, for training, the sweep, the queue and the reports."""

import json
import subprocess
import sys

import pytest

from lac.run.rundir import RunDir, buffer_name, checkpoint_name, list_checkpoints, step_of


def test_checkpoint_and_buffer_names_round_trip_and_a_stranger_is_refused():
    assert checkpoint_name(1000) == "ckpt_000001000.msgpack" and step_of(checkpoint_name(1000)) == 1000
    assert buffer_name(70) == "online_000000070.npz"
    with pytest.raises(ValueError, match="not named as a checkpoint"):
        step_of("ckpt_12.msgpack")


def test_a_run_directory_answers_from_its_files(tmp_path):
    run = RunDir(tmp_path / "r")
    assert not run.is_run() and run.checkpoints() == [] and run.last_checkpoint_step() is None
    assert run.planned_steps() is None and not run.finished() and run.logged_step() == 0 and run.metadata() == {}
    run.path.mkdir()
    run.config_file.write_text(json.dumps({"steps": 30, "online_steps": 20}))
    assert run.is_run() and run.planned_steps() == 50
    run.checkpoints_dir.mkdir()
    for step in (40, 10, 20):
        run.checkpoint(step).write_bytes(b"")
    (run.checkpoints_dir / "ckpt_000000030.msgpack.tmp").write_bytes(b"")  # a write a kill left: not a checkpoint
    run.buffer(40).write_bytes(b"")
    assert [step_of(p) for p in run.checkpoints()] == [10, 20, 40] == [step_of(p) for p in list_checkpoints(
        run.checkpoints_dir)]  # fmt: skip
    assert run.last_checkpoint_step() == 40
    run.metrics_file.write_text('{"step": 10}\n{"step": 20}\n{"ste')  # the last line cut by a kill
    assert run.logged_step() == 20
    run.summary_file.write_text(json.dumps({"steps": 30}))
    assert not run.finished() and run.finished(30)  # at its offline end, not at its planned one
    run.summary_file.write_text(json.dumps({"steps": 50}))
    assert run.finished() and run.summary() == {"steps": 50}
    run.summary_file.write_text('{"steps": 5')  # cut short: not finished, no error
    assert run.summary() is None and not run.finished()


def test_the_layout_module_imports_neither_jax_nor_numpy():
    """The queue's scripts read runs through it beside the lanes: it stays standard library."""
    code = "import sys, lac.run.rundir; print(sorted(m for m in ('jax', 'numpy', 'flax') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr
