"""Offline-to-online fine-tuning (lac/run/online.py): the buffer's windows, its bound, the mixed batches, and a
tiny run fine-tuned, killed, resumed and exported."""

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
from lac.data.dataset import NStepSampler, OfflineDataset
from lac.run import checkpoint
from lac.run.errors import OnlineError
from lac.run.finetune import finetune
from lac.run.online import MixedSampler, OnlineBuffer
from lac.run.rundir import RunDir, step_of
from lac.run.train import restore, train

ENV = "puzzle-3x3-play-singletask-task1-v0"


def episodes(rng, count, obs_dim=3, act_dim=2):
    """Random episodes: (observations [T+1], actions [T], rewards [T], terminated) with lengths 1-9."""
    out = []
    for _ in range(count):
        t = int(rng.integers(1, 10))
        out.append(
            (
                rng.normal(size=(t + 1, obs_dim)).astype(np.float32),
                rng.normal(size=(t, act_dim)).astype(np.float32),
                rng.normal(size=t).astype(np.float32),
                bool(rng.integers(0, 2)),
            )
        )
    return out


def fill(buffer, eps):
    for obs, act, rew, terminated in eps:
        buffer.begin(obs[0])
        for i in range(len(act)):
            last = i == len(act) - 1
            buffer.add(act[i], rew[i], 0.0 if (last and terminated) else 1.0, obs[i + 1])


def as_dataset(eps):
    """The same episodes as an offline dataset (rows: states then the final state, which is no transition)."""
    rows = {k: [] for k in ("obs", "act", "rew", "mask", "valid", "last")}
    for obs, act, rew, terminated in eps:
        t = len(act)
        rows["obs"].append(obs)
        rows["act"].append(np.vstack([act, np.zeros((1, act.shape[1]), np.float32)]))
        rows["rew"].append(np.append(rew, 0.0))
        rows["mask"].append(
            np.append(np.ones(t), 1.0) if not terminated else np.append(np.r_[np.ones(t - 1), 0.0], 1.0)
        )
        rows["valid"].append(np.r_[np.ones(t, bool), False])
        rows["last"].append(np.r_[np.zeros(t - 1, bool), True, False])
    c = {k: np.concatenate(v) for k, v in rows.items()}
    return OfflineDataset.from_trajectory_flags(c["obs"], c["act"], c["rew"], c["mask"], c["valid"], c["last"])


@pytest.mark.parametrize("n", [1, 4])
def test_the_buffers_n_step_windows_are_the_datasets_and_stop_at_each_episodes_end(n):
    """Every window drawn from the online buffer is the window the same episodes give as an offline dataset: the
    same return, discount and next state, never crossing into the next episode (a terminal ends it unbootstrapped,
    a truncation bootstraps from its final state); after the oldest episodes are dropped, the rest still match."""
    rng = np.random.default_rng(0)
    eps = episodes(rng, 40)
    for capacity, kept in ((10_000, eps), (60, None)):
        buffer = OnlineBuffer(capacity, 3, 2)
        fill(buffer, eps)
        if kept is None:  # the bound: the buffer holds the newest whole episodes that fit
            assert buffer.dropped_episodes > 0 and buffer.size <= capacity
            kept = eps[buffer.dropped_episodes :]
            assert buffer.size == sum(len(e[1]) + 1 for e in kept)
        ds = as_dataset(kept)
        assert buffer.n_valid == ds.size
        np.testing.assert_array_equal(buffer.valid_index, ds.valid_index)
        a = NStepSampler(buffer, n, 0.9, 8, next_actions=True).gather(buffer.valid_index)
        b = NStepSampler(ds, n, 0.9, 8, next_actions=True).gather(ds.valid_index)
        for key in b:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert (a["steps"] <= n).all() and (a["steps"] >= 1).all()


def test_a_buffer_smaller_than_one_episode_is_refused_by_name():
    buffer = OnlineBuffer(5, 3, 2)
    with pytest.raises(OnlineError, match="online-buffer-size"):
        fill(buffer, [(np.zeros((9, 3), np.float32), np.zeros((8, 2), np.float32), np.zeros(8, np.float32), False)])


def test_a_zoo_entry_or_an_exported_policy_is_refused_with_what_to_fine_tune_instead(tmp_path):
    """They keep the actor alone: the zoo's error gives the card's command that trains the run again."""
    from lac.runtime.zoo import ZooError, resolve

    card = json.loads(resolve("zoo:scene-task1/lac-s").with_name("card.json").read_text())
    for name in ("zoo:scene-task1/lac-s", resolve("zoo:scene-task1/lac-s")):
        with pytest.raises(OnlineError, match="zoo entry: it ships the actor alone") as e:
            finetune(name, 10, tmp_path / "out")
        assert card["reproduce"] in str(e.value)
    onnx = tmp_path / "policy.onnx"
    onnx.write_bytes(b"not read")
    with pytest.raises(OnlineError, match="exported policy: it holds the actor alone.*run directory it was exported"):
        finetune(onnx, 10, tmp_path / "out")
    with pytest.raises(ZooError, match="no zoo entry"):
        finetune("zoo:scene-task1/nothing", 10, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_buffer_round_trips_through_its_arrays():
    rng = np.random.default_rng(1)
    a = OnlineBuffer(50, 3, 2)
    fill(a, episodes(rng, 12))
    b = OnlineBuffer(50, 3, 2)
    b.load_arrays(a.to_arrays())
    assert a.dropped_episodes > 0  # (rows the dropped episodes left behind are not in the arrays)
    assert (b.size, b.n_valid, b.episode_start) == (a.size, a.n_valid, a.episode_start)
    s1, s2 = NStepSampler(a, 3, 0.9, 8, next_actions=True), NStepSampler(b, 3, 0.9, 8, next_actions=True)
    for key, v in s1.gather(a.valid_index).items():
        np.testing.assert_array_equal(v, s2.gather(b.valid_index)[key])


@pytest.mark.parametrize("half", [False, True])
def test_mixed_batches_draw_from_the_offline_and_online_transitions(half):
    """Uniform over both sets of transitions (the FQL paper's), or half of each batch from the buffer."""
    rng = np.random.default_rng(2)
    offline = as_dataset(episodes(rng, 300))
    buffer = OnlineBuffer(10_000, 3, 2)
    fill(buffer, episodes(rng, 100))
    sampler = MixedSampler(NStepSampler(offline, 2, 0.9, 256, seed=0), buffer, half=half)
    online_obs = {tuple(r) for r in buffer.observations[buffer.valid_index]}
    share = np.mean([np.mean([tuple(r) in online_obs for r in sampler.sample()["observations"]]) for _ in range(20)])
    expected = 0.5 if half else buffer.n_valid / (buffer.n_valid + offline.size)
    assert abs(share - expected) < 0.03, (share, expected)


def tiny(data_dir, **kw):
    base = dict(
        env=ENV,
        data_dir=str(data_dir),
        steps=30,
        eval_episodes=0,
        log_every=10,
        checkpoint_every=10,
        progress=False,
        batch_size=16,
    )
    return make_config("tiny", **{**base, **kw})


def leaves(state):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


def test_finetuning_continues_the_run_resumes_exactly_after_a_kill_and_exports(tmp_path, tiny_data_dir):
    """``lac finetune`` from a finished offline run: the buffer grows by one transition per step, the logs continue
    the offline curve, the run equals the same config trained straight through (``--online-steps``), a kill -9
    mid-way resumes to the same state bit for bit (the episode in progress is replayed), and the fine-tuned actor
    exports through the parity gate."""
    quiet = {"log": lambda *_: None}
    online = 200
    straight = tmp_path / "straight"
    train(tiny(tiny_data_dir, online_steps=online), run_dir=straight, **quiet)
    offline = tmp_path / "offline"
    train(tiny(tiny_data_dir), run_dir=offline, **quiet)
    tuned = tmp_path / "tuned"
    cmd = [
        sys.executable,
        "-m",
        "lac.cli.main",
        "finetune",
        str(offline),
        "--online-steps",
        str(online),
        "--run-dir",
        str(tuned),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:  # a checkpoint well into the online steps
        done = RunDir(tuned).checkpoints()
        if done and step_of(done[-1]) >= 30 + 40:
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = RunDir(tuned).last_checkpoint_step()
    assert 30 < killed_at < 30 + online
    summary = train(run_dir=tuned, resume=True, **quiet)
    assert summary["steps"] == 30 + online and summary["online_steps"] == online
    _, a, step_a, _ = restore(straight, make_env=False)
    _, b, step_b, _ = restore(tuned, make_env=False)
    assert step_a == step_b == 30 + online
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_array_equal(x, y)
    extra = checkpoint.load(RunDir(tuned).checkpoints()[-1], b)[1]
    with np.load(tuned / "checkpoints" / extra["online"]["buffer"]["file"]) as d:
        assert int(d["valids"].sum()) == online  # one transition per online step (no episode ended: 500 steps)
    steps = [json.loads(ln)["step"] for ln in (tuned / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(10, 30 + online + 1, 10))  # the offline run's logs, then the online ones, each once
    meta = json.loads((tuned / "metadata.json").read_text())
    assert meta["finetuned_from"]["run_dir"] == str(offline.resolve()) and meta["finetuned_from"]["step"] == 30
    assert not (offline / "checkpoints" / f"online_{30 + online:09d}.npz").exists()  # the offline run is untouched
    from lac.export.artifact import export_policy

    path, _ = export_policy(tuned, "onnx")
    import lac

    assert lac.load(path).metadata["training_step"] == 30 + online


def test_a_resume_mid_online_adds_no_evaluation(tmp_path, tiny_data_dir):
    """The evaluation before the first online step is at the last offline step only: a run resumed from a later
    checkpoint (here 40, between evaluations at 30 and 50) evaluates where the uninterrupted run did, no more."""
    quiet = {"log": lambda *_: None}
    cfg = tiny(tiny_data_dir, online_steps=20, eval_episodes=1, eval_every=25)
    train(cfg, run_dir=tmp_path / "r", **quiet)
    evals = [e["step"] for e in json.loads((tmp_path / "r" / "summary.json").read_text())["evals"]]
    assert evals == [25, 30, 50]  # 30: the offline policy, before its first online step
    RunDir(tmp_path / "r").checkpoint(50).unlink()  # as if killed after step 40
    summary = train(run_dir=tmp_path / "r", resume=True, **quiet)
    assert [e["step"] for e in summary["evals"]] == evals


def test_an_unfinished_run_and_a_changed_exploration_are_refused(tmp_path, tiny_data_dir):
    from lac.run.errors import RunDirError

    quiet = {"log": lambda *_: None}
    train(tiny(tiny_data_dir, steps=20), run_dir=tmp_path / "r", **quiet)
    RunDir(tmp_path / "r").checkpoint(20).unlink()  # as if killed after step 10
    with pytest.raises(RunDirError, match="finish it first"):
        finetune(tmp_path / "r", 10, **quiet)
    train(tiny(tiny_data_dir, online_steps=20), run_dir=tmp_path / "o", **quiet)  # 30 offline, 20 online
    with pytest.raises(RunDirError, match="online_noise"):
        train(run_dir=tmp_path / "o", resume=True, settings={"online_noise": 0.3, "online_steps": 40}, **quiet)
    summary = train(run_dir=tmp_path / "o", resume=True, settings={"online_steps": 30}, **quiet)  # more steps: fine
    assert summary["steps"] == 60 and summary["online_episodes"] == 0


# ---- a fine-tune killed at each of its phases (issue 58) -------------------------------------------------------
# The kill is a real SIGKILL at an exact point of the `lac finetune` process (tests/kill_at.py).
KILL_AT = str(Path(__file__).with_name("kill_at.py"))

FT_ONLINE = 60
FT_SETTINGS = {"eval_episodes": 1, "eval_every": 1000, "log_every": 10, "checkpoint_every": 10, "progress": False}
# where a kill lands: (module, function, which call, a substring its arguments must hold)
PHASES = {
    "copying the run": ("shutil", "copyfile", 1, ".msgpack"),  # the starting checkpoint's copy
    "building the run": ("lac.run.build", "load_singletask", 1, ""),  # the dataset's load, before any step
    "the before-evaluation": ("lac.run.bookkeeping", "evaluate", 1, ""),  # the offline policy's, at step 30
    "the first online steps": ("lac.run.online", "OnlineCollector.step", 3, ""),  # before any online checkpoint
    "mid-online": ("lac.run.online", "OnlineCollector.step", 45, ""),  # after the checkpoint at step 70
}


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory, tiny_data_dir):
    """An offline run of 30 steps and its uninterrupted fine-tune (60 online steps, an evaluation before them)."""
    root = tmp_path_factory.mktemp("finetune-kills")
    quiet = {"log": lambda *_: None}
    train(tiny(tiny_data_dir), run_dir=root / "offline", **quiet)
    summary = finetune(root / "offline", FT_ONLINE, root / "whole", FT_SETTINGS, **quiet)
    return root, summary


def final_buffer(run_dir, state):
    extra = checkpoint.load(RunDir(run_dir).checkpoints()[-1], state)[1]
    with np.load(run_dir / "checkpoints" / extra["online"]["buffer"]["file"]) as d:
        return {k: d[k] for k in d.files}


@pytest.mark.parametrize("phase", list(PHASES))
def test_a_finetune_killed_at_any_phase_resumes_to_the_uninterrupted_runs_state(phase, finetuned, tiny_data_dir):
    """kill -9 of ``lac finetune`` while it copies the run, builds it, evaluates the offline policy, takes its first
    online steps, or mid-online: the directory is either absent (``lac finetune`` again) or holds the whole plan, and
    ``lac train --resume`` ends in the uninterrupted fine-tune's state leaf for leaf, its online buffer row for row,
    with the same evaluations (the one before the online steps once)."""
    root, whole = finetuned
    out = root / phase.replace(" ", "-")
    module, attr, nth, match = PHASES[phase]
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in FT_SETTINGS.items() if k != "progress"]
    cli = ["finetune", str(root / "offline"), "--online-steps", str(FT_ONLINE), "--run-dir", str(out), "--no-progress"]
    proc = subprocess.run(
        [sys.executable, KILL_AT, module, attr, str(nth), match, *cli, *flags],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    quiet = {"log": lambda *_: None}
    if phase == "copying the run":
        assert not out.exists()  # nothing half-made in its place: the fine-tune is simply started again
        summary = finetune(root / "offline", FT_ONLINE, out, FT_SETTINGS, **quiet)
    else:
        plan = json.loads((out / "config.json").read_text())
        assert plan["online_steps"] == FT_ONLINE and plan["checkpoint_every"] == 10  # the whole plan, from the start
        summary = train(run_dir=out, resume=True, **quiet)
    assert summary["steps"] == 30 + FT_ONLINE and summary["online_steps"] == FT_ONLINE
    assert [e["step"] for e in summary["evals"]] == [e["step"] for e in whole["evals"]] == [30, 90]
    assert [json.loads(ln)["step"] for ln in (out / "eval.jsonl").read_text().splitlines()] == [30, 90]
    _, a, step_a, _ = restore(root / "whole", make_env=False)
    _, b, step_b, _ = restore(out, make_env=False)
    assert step_a == step_b == 30 + FT_ONLINE
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_array_equal(x, y)
    ref, got = final_buffer(root / "whole", a), final_buffer(out, b)
    assert ref.keys() == got.keys()
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)


def test_a_finetune_into_a_directory_that_is_not_a_run_is_refused(tmp_path, finetuned):
    root, _ = finetuned
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    from lac.run.errors import RunDirError

    with pytest.raises(RunDirError, match="not a run directory"):
        finetune(root / "offline", 10, tmp_path / "busy", log=lambda *_: None)
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"
