import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from lac.config import make_config
from lac.run import checkpoint
from lac.run.errors import DivergenceError, RunDirError
from lac.run.rundir import RunDir, list_checkpoints
from lac.run.train import restore, train

ENV = "puzzle-3x3-play-singletask-task1-v0"


def tiny_cfg(data_dir, **kw):
    base = dict(
        env=ENV,
        data_dir=str(data_dir),
        steps=60,
        eval_episodes=0,
        log_every=10,
        checkpoint_every=20,
        progress=False,
        batch_size=32,
    )
    base.update(kw)
    return make_config("tiny", **base)


def leaves(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


def test_interrupted_and_resumed_run_is_bit_identical(tmp_path, tiny_data_dir):
    full = train(tiny_cfg(tiny_data_dir), run_dir=tmp_path / "full", log=lambda *_: None)
    train(tiny_cfg(tiny_data_dir, steps=40), run_dir=tmp_path / "part", log=lambda *_: None)
    train(run_dir=tmp_path / "part", resume=True, steps=60, log=lambda *_: None)
    _, a, step_a, _ = restore(tmp_path / "full", make_env=False)
    _, b, step_b, _ = restore(tmp_path / "part", make_env=False)
    assert step_a == step_b == 60
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_array_equal(x, y)
    # the logs of the resumed run have each step once
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 60
    assert full["steps"] == 60
    # the metadata keeps one entry per start or resume: where it trained and from which step
    history = json.loads((tmp_path / "part" / "metadata.json").read_text())["history"]
    assert [h["from_step"] for h in history] == [0, 40] and all(h["engine"] is None for h in history)
    assert history[1]["run_dir"] == str((tmp_path / "part").resolve()) and history[1]["host"]
    from lac.runtime.compilers import cpu_identity

    assert all(h["cpu"] == cpu_identity() for h in history) and history[0]["cpu"]  # whose steps/s the logs hold


def test_a_run_records_the_dataset_file_it_trained_on_and_a_resume_on_another_says_so(tmp_path, tiny_data_dir):
    from lac.data.names import dataset_files, parse

    train(tiny_cfg(tiny_data_dir, steps=20), run_dir=tmp_path / "r", log=lambda *_: None)
    train_file, _ = dataset_files(parse(ENV), tiny_data_dir)
    sha = hashlib.sha256(train_file.read_bytes()).hexdigest()
    path = tmp_path / "r" / "metadata.json"
    meta = json.loads(path.read_text())
    assert meta["dataset_sha256"] == sha and [h["dataset_sha256"] for h in meta["history"]] == [sha]
    assert meta["dataset_provenance"]["recipe"] and meta["dataset_provenance"]["generated_by"].startswith("lac")
    # as if its first segment had trained on another machine's file: the resume notes it, the history keeps both
    other = "0" * 64
    meta["dataset_sha256"] = meta["history"][0]["dataset_sha256"] = other
    path.write_text(json.dumps(meta))
    lines: list[str] = []
    train(run_dir=tmp_path / "r", resume=True, steps=30, log=lambda *a: lines.append(" ".join(map(str, a))))
    assert any("sha256 000000000000..." in ln and f"{sha[:12]}..." in ln for ln in lines), lines
    after = json.loads(path.read_text())
    assert after["dataset_sha256"] == sha and [h["dataset_sha256"] for h in after["history"]] == [other, sha]


def test_existing_run_dir_is_not_overwritten(tmp_path, tiny_data_dir):
    train(tiny_cfg(tiny_data_dir, steps=10, checkpoint_every=10), run_dir=tmp_path / "r", log=lambda *_: None)
    with pytest.raises(RunDirError, match="--resume"):
        train(tiny_cfg(tiny_data_dir, steps=10), run_dir=tmp_path / "r", log=lambda *_: None)


def test_non_finite_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint(tmp_path, tiny_data_dir, monkeypatch):
    from lac.data.dataset import NStepSampler

    original = NStepSampler.sample
    calls = {"n": 0}

    def poisoned(self, batch_size=None):
        calls["n"] += 1
        batch = original(self, batch_size)
        if calls["n"] == 27:  # step 27 gets a NaN return
            batch["returns"] = np.full_like(batch["returns"], np.nan)
        return batch

    monkeypatch.setattr(NStepSampler, "sample", poisoned)
    with pytest.raises(DivergenceError, match="non-finite loss at step 27") as e:
        train(tiny_cfg(tiny_data_dir, checkpoint_every=10, log_every=5), run_dir=tmp_path / "nan", log=lambda *_: None)
    assert "ckpt_000000020" in str(e.value)
    ckpts = RunDir(tmp_path / "nan").checkpoints()
    assert [p.name for p in ckpts][-1] == "ckpt_000000020.msgpack"
    _, state, step, _ = restore(tmp_path / "nan", make_env=False)
    assert step == 20 and all(np.isfinite(x).all() for x in leaves(state))


def test_kill_9_at_any_moment_leaves_a_loadable_checkpoint(tmp_path, tiny_data_dir):
    run_dir = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "lac.cli.main",
        "train",
        "--preset",
        "tiny",
        "--env",
        ENV,
        "--data-dir",
        str(tiny_data_dir),
        "--steps",
        "100000",
        "--checkpoint-every",
        "1",
        "--eval-episodes",
        "0",
        "--log-every",
        "1",
        "--batch-size",
        "32",
        "--no-progress",
        "--run-dir",
        str(run_dir),
    ]
    rng = np.random.default_rng(0)
    for attempt in range(3):
        if attempt:
            cmd_now = [*cmd[:3], "--resume", str(run_dir), "--no-progress"]
        else:
            cmd_now = cmd
        proc = subprocess.Popen(cmd_now, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 120
        while time.time() < deadline and len(RunDir(run_dir).checkpoints()) < 2:
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 0.5))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        _, state, step, _ = restore(run_dir, make_env=False)
        assert step >= 1 and all(np.isfinite(x).all() for x in leaves(state))
        # old ones are pruned (a kill between a write and its pruning may leave keep + 1)
        assert len(RunDir(run_dir).checkpoints()) <= 3 + 1


def test_end_to_end_train_eval_checkpoint_resume_and_eval_from_run_dir(tmp_path, tiny_data_dir):
    run_dir = tmp_path / "e2e"
    s = train(
        tiny_cfg(tiny_data_dir, steps=200, eval_every=100, eval_episodes=2, checkpoint_every=100),
        run_dir=run_dir,
        log=lambda *_: None,
    )
    assert [e["step"] for e in s["evals"]] == [100, 200]
    assert 0.0 <= s["score"] <= 1.0
    for f in (
        "config.json",
        "metadata.json",
        "metrics.jsonl",
        "metrics.csv",
        "eval.jsonl",
        "summary.json",
        "learning_curve.png",
    ):
        assert (run_dir / f).exists(), f
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["support"]["v_min"] < 0 and meta["dataset_stats"]["reward_min"] >= -9
    s2 = train(run_dir=run_dir, resume=True, steps=300, log=lambda *_: None)
    assert [e["step"] for e in s2["evals"]] == [100, 200, 300]
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac.cli.main",
            "eval",
            str(run_dir),
            "--episodes",
            "2",
            "--seed",
            "5",
            "--json",
            str(tmp_path / "ev.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    ev = json.loads((tmp_path / "ev.json").read_text())
    assert ev["step"] == 300 and ev["episodes"] == 2 and 0.0 <= ev["success"] <= 1.0 and ev["seed"] == 5


def test_resume_with_only_unreadable_checkpoints_is_an_error_not_a_restart(tmp_path, tiny_data_dir):
    run_dir = tmp_path / "broken"
    train(tiny_cfg(tiny_data_dir, steps=20, checkpoint_every=10), run_dir=run_dir, log=lambda *_: None)
    for p in RunDir(run_dir).checkpoints():
        p.write_bytes(p.read_bytes()[:100])
    before = (run_dir / "metrics.jsonl").read_text()
    with pytest.raises(checkpoint.CheckpointError, match="truncated or corrupted"):
        train(run_dir=run_dir, resume=True, steps=40, log=lambda *_: None)
    assert (run_dir / "metrics.jsonl").read_text() == before  # nothing was wiped


def test_pruning_never_removes_the_checkpoint_just_written(tmp_path, tiny_data_dir):
    from lac.algo.agent import LAC

    cfg = tiny_cfg(tiny_data_dir)
    agent = LAC(cfg, 55, 5, -10.0, 0.0)
    state = agent.init(0)
    d = tmp_path / "ck"
    for step in (80, 90, 100):
        checkpoint.save(d, state, step, {}, keep=3)
    p = checkpoint.save(d, state, 10, {}, keep=3)  # an older step among newer files
    assert p.exists()
    assert [q.name for q in list_checkpoints(d)][-1] == "ckpt_000000100.msgpack"


def test_resume_refuses_a_dataset_that_changed_the_support(tmp_path, tiny_data_dir):
    run_dir = tmp_path / "changed"
    train(tiny_cfg(tiny_data_dir, steps=10, checkpoint_every=10), run_dir=run_dir, log=lambda *_: None)
    meta = json.loads((run_dir / "metadata.json").read_text())
    meta["support"]["v_min"] = -12345.0  # as if the run had been trained on other data
    (run_dir / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(RunDirError, match="Was the dataset replaced"):
        train(run_dir=run_dir, resume=True, steps=20, log=lambda *_: None)


def test_a_checkpoint_from_before_the_actor_families_still_loads(tmp_path):
    """Checkpoints written before TrainState gained the families' fields (rng, value head) restore as they were."""
    import jax
    import numpy as np
    from flax import serialization

    from lac.algo.agent import LAC
    from lac.config import make_config
    from lac.run import checkpoint

    agent = LAC(make_config("tiny"), 55, 5, -10.0, 0.0)
    state = agent.init(0)
    path = checkpoint.save(tmp_path, state, 7, {"note": "old"})
    payload = serialization.msgpack_restore(checkpoint._unseal(path, path.read_bytes()))
    for key in ("rng", "value_params", "value_opt"):
        del payload["state"][key]
    path.write_bytes(checkpoint.seal(serialization.msgpack_serialize(payload)))
    restored, extra, step = checkpoint.load(path, agent.init(1))
    assert step == 7 and extra == {"note": "old"}
    for a, b in zip(jax.tree_util.tree_leaves(state.actor_params), jax.tree_util.tree_leaves(restored.actor_params)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_cli_resume_takes_bookkeeping_options_and_refuses_learning_ones(tmp_path, tiny_data_dir, capsys):
    from lac.cli.main import main

    run_dir = tmp_path / "r"
    train(tiny_cfg(tiny_data_dir, steps=20, checkpoint_every=10), run_dir=run_dir, log=lambda *_: None)
    for bad in (["--n-step", "1"], ["--preset", "td3bc"], ["--run-dir", str(tmp_path / "other")]):
        assert main(["train", "--resume", str(run_dir), "--steps", "40", *bad]) == 2
        err = capsys.readouterr().err
        assert "resume" in err and bad[0] in err, err
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == 20  # refused before any step
    assert (
        main(
            [
                "train",
                "--resume",
                str(run_dir),
                "--steps",
                "40",
                "--checkpoint-every",
                "5",
                "--keep-checkpoints",
                "10",
                "--no-progress",
            ]
        )
        == 0
    )
    cfg = json.loads((run_dir / "config.json").read_text())
    assert (cfg["steps"], cfg["checkpoint_every"], cfg["keep_checkpoints"]) == (40, 5, 10)
    assert len(RunDir(run_dir).checkpoints()) >= 5  # 25, 30, 35, 40 besides the old


@pytest.mark.parametrize(
    "given, match",
    [
        (dict(v_min=-100.0), "give both v_min and v_max, or neither"),  # was a TypeError (float < None), found by mypy
        (dict(v_max=0.0), "give both v_min and v_max, or neither"),
        (dict(v_min=0.0, v_max=-1.0), "v_min must be < v_max"),
    ],
)
def test_a_half_given_value_support_is_a_config_error(given, match):
    from lac.config import ConfigError, make_config

    with pytest.raises(ConfigError, match=match):
        make_config("tiny", **given)


def _logged(run_dir):
    """metrics.jsonl without its timings."""
    rows = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("steps_per_sec", "wall_seconds")} for r in rows]


@pytest.mark.parametrize("preset", ["tiny", "fql+lac"])
def test_fused_updates_train_the_same_run_bit_for_bit_and_resume_exactly(tmp_path, tiny_data_dir, preset):
    """updates_per_call K > 1 (lax.scan over K updates, K batches sampled at once) gives the K = 1 run exactly:
    parameters, optimiser states, targets and every logged diagnostic; calls stop at the log and checkpoint
    steps (7 does not divide 10: 7 fused, then 3 single), and a fused run resumed from a checkpoint lands on the
    same state."""
    small = dict(critic_width=32, critic_blocks=1, critic_sublayers=1, actor_hidden=(32, 32))
    small = {} if preset == "tiny" else small

    def cfg(**kw):
        base = dict(env=ENV, data_dir=str(tiny_data_dir), steps=30, eval_episodes=0, log_every=10,
                    checkpoint_every=10, progress=False, batch_size=16, flow_steps=2, **small)  # fmt: skip
        return make_config(preset, **{**base, **kw})

    quiet = {"log": lambda *_: None}
    train(cfg(updates_per_call=1), run_dir=tmp_path / "k1", **quiet)
    train(cfg(updates_per_call=7), run_dir=tmp_path / "k7", **quiet)
    others = ["k7"]
    if preset == "tiny":  # a fused run resumed with another K (the families' resume is tests/test_families.py's)
        train(cfg(updates_per_call=7, steps=20), run_dir=tmp_path / "part", **quiet)
        train(run_dir=tmp_path / "part", resume=True, steps=30, settings={"updates_per_call": 4}, **quiet)
        others.append("part")
    _, ref, _, _ = restore(tmp_path / "k1", make_env=False)
    for other in others:
        _, st, step, _ = restore(tmp_path / other, make_env=False)
        assert step == 30
        for x, y in zip(leaves(ref), leaves(st)):
            np.testing.assert_array_equal(x, y)
        assert _logged(tmp_path / other) == _logged(tmp_path / "k1")


def test_fused_updates_at_batch_256_stay_within_float_rounding_of_one_per_call(tmp_path, tiny_data_dir):
    """Where XLA compiles the K steps as one program it may order a sum another way: at batch 256 the tiny run's
    state after 24 steps (3 calls of 8) is not the K = 1 run's bit for bit (105 of its 118 arrays differ), but
    within 1e-4 of each array's scale (measured: 5e-6), and the logged losses agree to 1e-4 relative. Two fused runs are
    identical (a run is reproducible at its K)."""
    base = dict(env=ENV, data_dir=str(tiny_data_dir), steps=24, eval_episodes=0, log_every=8, checkpoint_every=24,
                progress=False, batch_size=256)  # fmt: skip
    quiet = {"log": lambda *_: None}
    for name, k in (("k1", 1), ("k8", 8), ("k8b", 8)):
        train(make_config("tiny", updates_per_call=k, **base), run_dir=tmp_path / name, **quiet)
    states = [leaves(restore(tmp_path / n, make_env=False)[1]) for n in ("k1", "k8", "k8b")]
    for x, y in zip(states[1], states[2]):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(states[0], states[1]):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert np.max(np.abs(x - y), initial=0.0) <= 1e-4 * (np.max(np.abs(x), initial=0.0) + 1e-6)
    for a, b in zip(_logged(tmp_path / "k1"), _logged(tmp_path / "k8")):
        assert a["step"] == b["step"]
        for key in ("critic_loss", "actor_loss", "q_mean"):
            assert abs(a[key] - b[key]) <= 1e-4 * max(1.0, abs(a[key])), key


def test_a_call_runs_k_steps_where_they_fit_before_a_log_evaluation_or_checkpoint_else_one():
    from lac.run.train import steps_to_boundary

    assert steps_to_boundary(0, 100, 8, (10, 25)) == 8
    assert steps_to_boundary(2, 100, 8, (10, 25)) == 8  # 2 + 8 = the log at 10
    assert steps_to_boundary(8, 100, 8, (10, 25)) == 1  # 8 do not fit before the log at 10: one at a time
    assert steps_to_boundary(20, 100, 4, (10, 25)) == 4  # 20 + 4 < the log at 30 and the checkpoint at 25
    assert steps_to_boundary(22, 100, 4, (10, 25)) == 1  # 22 + 4 passes the checkpoint at 25
    assert steps_to_boundary(96, 100, 8, (1000,)) == 1  # nor before the run's end
    assert steps_to_boundary(92, 100, 8, (1000,)) == 8
    assert steps_to_boundary(5, 100, 1, (10,)) == 1


def test_a_run_evaluated_over_side_by_side_environments_trains_the_same_state(tmp_path, tiny_data_dir):
    """eval_envs > 1 evaluates with one batched policy call per step (its environments built once for the run);
    evaluation never touches the training stream, so the state is the serial-evaluation run's, and its record
    holds every episode."""
    quiet = {"log": lambda *_: None}
    base = dict(steps=20, eval_every=20, eval_episodes=2, checkpoint_every=10)
    train(tiny_cfg(tiny_data_dir, **base), run_dir=tmp_path / "serial", **quiet)
    train(tiny_cfg(tiny_data_dir, eval_envs=2, **base), run_dir=tmp_path / "side", **quiet)
    _, a, _, _ = restore(tmp_path / "serial", make_env=False)
    _, b, _, _ = restore(tmp_path / "side", make_env=False)
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_array_equal(x, y)
    evals = [json.loads(ln) for ln in (tmp_path / "side" / "eval.jsonl").read_text().splitlines()]
    assert [e["step"] for e in evals] == [20] and evals[0]["episodes"] == 2


@pytest.mark.parametrize("where", ["building the run", "before the first checkpoint"])
def test_a_train_killed_before_its_first_checkpoint_starts_again_to_the_same_state(where, tmp_path, tiny_data_dir):
    """kill -9 of ``lac train`` while it builds the run (no config written yet: the same command starts it) or after
    its first steps, before any checkpoint (``lac train --resume`` starts it from step 0): either way it ends in the
    uninterrupted run's state, leaf for leaf."""
    from pathlib import Path

    whole = tmp_path / "whole"
    train(tiny_cfg(tiny_data_dir, steps=30), run_dir=whole, log=lambda *_: None)
    out = tmp_path / "killed"
    cli = ["train", "--preset", "tiny", "--env", ENV, "--data-dir", str(tiny_data_dir), "--steps", "30"]
    cli += ["--eval-episodes", "0", "--log-every", "10", "--checkpoint-every", "20", "--batch-size", "32"]
    cli += ["--no-progress", "--run-dir", str(out)]
    hook = {
        "building the run": ("lac.run.build", "load_singletask"),
        "before the first checkpoint": ("lac.run.bookkeeping", "Bookkeeping.log_metrics"),  # at step 10
    }[where]
    kill_at = str(Path(__file__).with_name("kill_at.py"))
    r = subprocess.run([sys.executable, kill_at, *hook, "1", "", *cli], capture_output=True, text=True, timeout=300)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    assert RunDir(out).last_checkpoint_step() is None
    from lac.cli.main import main

    if where == "building the run":
        assert not (out / "config.json").exists()
        assert main(cli) == 0  # the same command: nothing there holds a run
    else:
        assert (out / "config.json").exists()
        assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    _, a, _, _ = restore(whole, make_env=False)
    _, b, step, _ = restore(out, make_env=False)
    assert step == 30
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_log_to_tensorboard_writes_the_runs_metrics_and_evaluations_at_their_steps(tmp_path, tiny_data_dir):
    """``--log-to tensorboard``: every number of every metrics.jsonl row under ``train/`` and each evaluation's
    success and return under ``eval/``, at the same steps, read back from the event file; a resume replaces what a
    killed process logged past its checkpoint. Without it, no event file."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from lac.run.records import read_jsonl

    run = tmp_path / "tb"
    cfg = tiny_cfg(tiny_data_dir, steps=40, log_to="tensorboard", eval_episodes=1, eval_every=20)
    train(cfg, run_dir=run, log=lambda *_: None)
    RunDir(run).checkpoint(40).unlink()  # as if killed after step 20: 40 again
    train(run_dir=run, resume=True, log=lambda *_: None)
    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    rows = read_jsonl(run / "metrics.jsonl")
    assert [r["step"] for r in rows] == [10, 20, 30, 40]
    for key in ("critic_loss", "actor_loss", "q_mean", "steps_per_sec"):
        events = acc.Scalars(f"train/{key}")
        assert [e.step for e in events] == [10, 20, 30, 40], key  # steps 30 and 40 once: the resume's
        assert [e.value for e in events] == pytest.approx([r[key] for r in rows], rel=1e-6), key
    evals = read_jsonl(run / "eval.jsonl")
    assert [(e.step, e.value) for e in acc.Scalars("eval/success")] == [(e["step"], e["success"]) for e in evals]
    assert {"train/critic_loss", "eval/return_mean"} <= set(acc.Tags()["scalars"])
    train(tiny_cfg(tiny_data_dir, steps=10), run_dir=tmp_path / "plain", log=lambda *_: None)
    assert not (tmp_path / "plain" / "tensorboard").exists()


def _wandb_history(run_file: Path) -> list[dict]:
    """The history rows of a W&B run file (``run-<id>.wandb``): a 7-byte header, then LevelDB-style log blocks of
    32 KiB whose records (CRC, length, kind; kind 1 whole, 2-4 first/middle/last piece) are protobuf Records."""
    import json
    import struct

    from wandb.proto import wandb_internal_pb2 as pb

    data = run_file.read_bytes()
    assert data[:4] == b":W&B", run_file
    pos, payloads, piece = 7, [], b""
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        _crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7]) if left >= 7 else (0, 0, 0)
        if kind == 0:  # a block's zero-filled tail
            pos += left
            continue
        body, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        piece = body if kind in (1, 2) else piece + body
        if kind in (1, 4):
            payloads.append(piece)
    rows = []
    for raw in payloads:
        rec = pb.Record()
        rec.ParseFromString(raw)
        if rec.WhichOneof("record_type") == "history":
            rows.append({i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item})
    return rows


def test_log_to_wandb_offline_writes_the_runs_metrics_and_evaluations_and_a_resume_continues_its_run(
    tmp_path, tiny_data_dir, monkeypatch
):
    """``--log-to wandb`` on a machine not logged in to W&B: an offline W&B run under RUN_DIR/wandb whose history
    holds every metrics.jsonl number under ``train/`` and each evaluation under ``eval/`` at their steps (read back
    from W&B's own run files); the resumed process logs to the same W&B run id."""
    from lac.run.records import read_jsonl

    for var in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_PROJECT"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc with W&B credentials: offline
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "wb"
    train(tiny_cfg(tiny_data_dir, steps=40, log_to="wandb", eval_episodes=1, eval_every=20), run_dir=run, log=print)
    RunDir(run).checkpoint(40).unlink()  # as if killed after step 20: 30 and 40 again
    train(run_dir=run, resume=True, log=print)
    run_id = (run / "wandb" / "run_id").read_text().strip()
    files = sorted((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert [f.name for f in files] == [f"run-{run_id}.wandb"] * 2  # one W&B run, two processes
    by_step: dict[int, dict] = {}
    for f in files:  # in time order: the resumed process's rows replace the killed one's
        for row in _wandb_history(f):
            by_step.setdefault(row["_step"], {}).update(row)
    rows = read_jsonl(run / "metrics.jsonl")
    assert sorted(by_step) == [10, 20, 30, 40]
    for r in rows:
        for key in ("critic_loss", "actor_loss", "q_mean", "steps_per_sec"):
            assert by_step[r["step"]][f"train/{key}"] == pytest.approx(r[key], rel=1e-6), (r["step"], key)
    for e in read_jsonl(run / "eval.jsonl"):
        assert by_step[e["step"]]["eval/success"] == e["success"]
        assert by_step[e["step"]]["eval/return_mean"] == pytest.approx(e["return_mean"])
