"""The experiment queue's order file names real cells, and docs/sweeps/queue_status.py reports where each stands."""

import fcntl
import importlib.util
import json
import os
import subprocess
from pathlib import Path

from lac.sweep.engine import expand
from lac.sweep.spec import read_spec

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("queue_status", ROOT / "docs" / "sweeps" / "queue_status.py")
queue_status = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(queue_status)


def test_every_line_of_the_order_file_is_a_cell_of_its_spec_and_names_its_copy_uniquely():
    rows = queue_status.order_lines(ROOT / "docs" / "sweeps" / "queue_order.txt")
    assert len(rows) >= 20
    copies = [f"{prefix}-{queue_status.short_name(cell)}" for _, prefix, cell in rows]
    assert len(set(copies)) == len(copies), "two cells would harvest into one docs/results/runs directory"
    cells = {}
    for spec, _, cell in rows:
        if spec not in cells:
            cells[spec] = {c.name for c in expand(read_spec(ROOT / "docs" / "sweeps" / spec)[0])}
        assert cell in cells[spec], f"{cell} is not a cell of {spec}"


def _run(path: Path, steps: int, online: int = 0, at: int | None = None, summary: bool = False):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"steps": steps, "online_steps": online}))
    if at is not None:
        lines = [json.dumps({"step": s}) for s in range(500, at + 1, 500)]
        (path / "metrics.jsonl").write_text("\n".join(lines) + '\n{"step": 99')  # the last line cut by a kill
    if summary:
        (path / "summary.json").write_text(json.dumps({"steps": at}))


def test_queue_status_tells_done_running_started_and_queued_cells_apart(tmp_path, capsys):
    repo, root = tmp_path / "repo", tmp_path / "sweeps"
    (repo / "docs" / "sweeps").mkdir(parents=True)
    (repo / "docs" / "sweeps" / "a.toml").write_text('name = "sweep-a"\n')
    (repo / "docs" / "sweeps" / "b.toml").write_text('name = "sweep-b"\n')
    order = repo / "docs" / "sweeps" / "order.txt"
    order.write_text(
        "# a comment\n"
        "a.toml  pre  scene-task1-lac-s-s0\n"  # harvested: done
        "a.toml  pre  scene-task2-lac-s-s1\n"  # a copy at its offline steps only: not done; a lane holds it
        "b.toml  pre  scene-task1-td3bc-s0\n"  # interrupted at 1500 of 20000
        "b.toml  pre  scene-task1-fql-s0\n"  # not begun
    )
    _run(repo / "docs/results/runs/pre-lac-s-s0", 20000, at=20000, summary=True)
    _run(repo / "docs/results/runs/pre-lac-s-s1", 20000, online=20000, at=20000, summary=True)
    _run(root / "sweep-a/runs/scene-task2-lac-s-s1", 20000, online=20000, at=25000)
    _run(root / "sweep-b/runs/scene-task1-td3bc-s0", 20000, at=1500)
    lock = root / "sweep-a/runs/scene-task2-lac-s-s1/.lock"
    lock.touch()
    (root / "sweep-b/runs/scene-task1-td3bc-s0/.lock").touch()  # left behind by a killed lane: nobody holds it
    with open(lock) as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert queue_status.main(["--root", str(root), "--order", str(order), "--repo", str(repo)]) == 0
    out = capsys.readouterr().out
    assert "| scene-task1-lac-s-s0 | a.toml | done | 20000/20000 |" in out
    assert "| scene-task2-lac-s-s1 | a.toml | running | 25000/40000 |" in out
    assert "| scene-task1-td3bc-s0 | b.toml | started | 1500/20000 |" in out
    assert "| scene-task1-fql-s0 | b.toml | queued |  |" in out
    assert out.rstrip().endswith("1 of 4 cells done")
    assert queue_status.main(["--root", str(root), "--order", str(order), "--repo", str(repo), "--specs", "b*"]) == 0
    assert capsys.readouterr().out.rstrip().endswith("0 of 2 cells done")


def _finished_run(sweep: Path, cell: str, preset: str, seed: int, steps: int = 200, online: int = 0):
    run = sweep / "runs" / cell
    run.mkdir(parents=True)
    cfg = {"preset": preset, "seed": seed, "steps": steps, "online_steps": online}
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "summary.json").write_text(json.dumps({"steps": steps + online}))
    (run / "eval.jsonl").write_text('{"step": 200, "success": 0.5}\n')
    return run


def _harvest_setup(tmp_path: Path, stand_in: str, spec: str) -> tuple[Path, Path, dict]:
    """A results repository, a sweep directory with ``spec``, and an environment whose ``lac`` is the shell script
    ``stand_in`` (the harvest's export and zoo calls go to it)."""
    repo, sweep, bin_ = tmp_path / "repo", tmp_path / "sweep", tmp_path / "bin"
    for d in (repo, sweep, bin_):
        d.mkdir()
    (bin_ / "lac").write_text("#!/bin/sh\n" + stand_in)
    (bin_ / "lac").chmod(0o755)
    (sweep / "spec.toml").write_text(spec)
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "LAC_RESULTS_REPO": str(repo)}
    env.pop("LAC_ZOO_DIR", None)
    return repo, sweep, env


def test_harvest_copies_finished_runs_and_cards_the_zoo_seed_of_each_preset(tmp_path):
    """docs/sweeps/harvest.sh end to end, with a stand-in `lac` that records what it was asked to export and card."""
    # the stand-in's export writes the artifact (a second pass exports nothing again); its zoo add writes no card
    repo, sweep, env = _harvest_setup(
        tmp_path,
        f'echo "$@" >> {tmp_path}/carded\n[ "$1" = export ] && touch "$2/policy.onnx"\nexit 0\n',
        'name = "z"\nseeds = [0, 1]\n[zoo_seed]\nlac-s = 1\nidql = false\n',
    )
    _finished_run(sweep, "scene-task1-lac-s-s0", "lac-s", 0)  # not the spec's zoo seed for lac-s
    _finished_run(sweep, "scene-task1-lac-s-s1", "lac-s", 1)  # the zoo seed; its entry was carded at 40 steps
    td3bc = _finished_run(sweep, "scene-task1-td3bc-s0", "td3bc", 0)  # the default zoo seed, carded at its steps
    (td3bc / "policy.onnx").write_bytes(b"exported before")  # and exported: not exported again
    _finished_run(sweep, "scene-task1-fql-s0", "fql", 0)  # no entry yet
    _finished_run(sweep, "scene-task1-idql-s0", "idql", 0)  # no entry yet, but the spec cards no idql
    _finished_run(sweep, "scene-task1-lac-s-n_step1-s0", "lac-s", 0)  # an ablation stays a run
    _finished_run(sweep, "scene-task2-lac-s-s1", "lac-s", 1, online=100)  # fine-tuned: stays a run
    unfinished = _finished_run(sweep, "scene-task1-rebrac-s0", "rebrac", 0)
    (unfinished / "summary.json").write_text(json.dumps({"steps": 100}))
    zoo = repo / "lac" / "runtime" / "zoo_entries"
    for name, step in (("scene-task1/lac-s", 40), ("scene-task1/td3bc", 200)):
        (zoo / name).mkdir(parents=True)
        (zoo / name / "card.json").write_text(json.dumps({"training_step": step}))
    harvest = ROOT / "docs" / "sweeps" / "harvest.sh"
    for _ in range(2):  # idempotent: the second pass copies nothing again
        r = subprocess.run(["bash", str(harvest), str(sweep), "pre", "--zoo"], env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    copies = sorted(p.name for p in (repo / "docs" / "results" / "runs").iterdir())
    # every finished run is copied, the unfinished rebrac not; task 2's fine-tuned run would be copied to the same
    # pre-lac-s-s1 as task 1's, which came first and is kept (so an order file never puts two tasks under one prefix)
    assert copies == [
        "pre-fql-s0",
        "pre-idql-s0",
        "pre-lac-s-n_step1-s0",
        "pre-lac-s-s0",
        "pre-lac-s-s1",
        "pre-td3bc-s0",
    ]
    assert (repo / "docs/results/runs/pre-fql-s0/eval.jsonl").exists()
    asked = (tmp_path / "carded").read_text().splitlines()
    # the first pass exports every finished run without an artifact, the unfinished rebrac's and the exported
    # td3bc's not; each pass cards what is due (the stand-in writes no card, so the second pass asks again)
    exported = ["scene-task1-fql-s0", "scene-task1-idql-s0", "scene-task1-lac-s-n_step1-s0", "scene-task1-lac-s-s0",
                "scene-task1-lac-s-s1", "scene-task2-lac-s-s1"]  # fmt: skip
    due = ("scene-task1-fql-s0", "scene-task1-lac-s-s1")

    def card(c):
        return f"zoo add {sweep}/runs/{c} --episodes 50 --seed 0"

    first = [line for c in exported for line in [f"export {sweep}/runs/{c}"] + [card(c)] * (c in due)]
    assert asked == first + [card(c) for c in due]
    assert (sweep / "runs/scene-task1-td3bc-s0/policy.onnx").read_bytes() == b"exported before"
    assert queue_status.main(["--finished", str(sweep / "runs" / "scene-task1-fql-s0")]) == 0
    assert queue_status.main(["--finished", str(unfinished)]) == 1


def test_a_harvest_killed_mid_copy_leaves_no_half_copy_and_the_next_pass_copies_the_run_whole(tmp_path):
    """kill -9 of harvest.sh while it copies a run's files: no docs/results/runs copy is left that later passes
    would take for done (they skip an existing copy), and the next pass copies the run whole."""
    repo, sweep, bin_ = tmp_path / "repo", tmp_path / "sweep", tmp_path / "bin"
    repo.mkdir()
    bin_.mkdir()
    # a stand-in cp that kills the harvest (its parent shell) the first time it is asked to copy summary.json
    (bin_ / "cp").write_text(
        f'#!/bin/sh\ncase "$1" in *summary.json) if [ ! -e {tmp_path}/killed ]; then touch {tmp_path}/killed; '
        'kill -9 $PPID; exit 1; fi ;; esac\nexec /bin/cp "$@"\n'
    )
    (bin_ / "cp").chmod(0o755)
    sweep.mkdir()
    (sweep / "spec.toml").write_text('name = "z"\nseeds = [0]\n')
    _finished_run(sweep, "scene-task1-lac-s-n_step1-s0", "lac-s", 0)
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "LAC_RESULTS_REPO": str(repo)}
    harvest = ROOT / "docs" / "sweeps" / "harvest.sh"
    killed = subprocess.run(["bash", str(harvest), str(sweep), "pre"], env=env, capture_output=True, text=True)
    assert killed.returncode == -9 and (tmp_path / "killed").exists()
    runs = repo / "docs" / "results" / "runs"
    assert not (runs / "pre-lac-s-n_step1-s0").exists()
    again = subprocess.run(["bash", str(harvest), str(sweep), "pre"], env=env, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in (runs / "pre-lac-s-n_step1-s0").iterdir()) == [
        "config.json",
        "eval.jsonl",
        "summary.json",
    ]
    assert [p.name for p in runs.iterdir()] == ["pre-lac-s-n_step1-s0"]  # the half copy is gone
    assert queue_status.main(["--finished", str(runs / "pre-lac-s-n_step1-s0")]) == 0


def test_harvest_exports_again_after_a_newer_checkpoint_and_goes_on_past_a_failed_export(tmp_path):
    """An artifact older than the run's last checkpoint (a run continued past an earlier export) is exported again;
    an export that fails is reported and the harvest goes on to the next run, which it exports."""
    # the stand-in export fails for the run named "broken" and writes the artifact for the others
    repo, sweep, env = _harvest_setup(
        tmp_path,
        f'echo "$@" >> {tmp_path}/asked\ncase "$2" in *broken*) exit 1 ;; esac\ntouch "$2/policy.onnx"\n',
        'name = "z"\nseeds = [0]\n',
    )
    broken = _finished_run(sweep, "scene-task1-broken-s0", "lac-s", 0)
    current = _finished_run(sweep, "scene-task1-current-s0", "lac-s", 0)
    stale = _finished_run(sweep, "scene-task1-stale-s0", "lac-s", 0)
    for run, artifact_first in ((current, False), (stale, True)):
        (run / "checkpoints").mkdir()
        first, then = ("policy.onnx", "checkpoints/ckpt_000000200.msgpack")[:: 1 if artifact_first else -1]
        (run / first).write_bytes(b"old")
        os.utime(run / first, (1_000_000, 1_000_000))
        (run / then).write_bytes(b"new")
    r = subprocess.run(["bash", str(ROOT / "docs/sweeps/harvest.sh"), str(sweep), "pre"], env=env, capture_output=True,
                       text=True)  # fmt: skip
    assert r.returncode == 0 and f"could not export {broken}" in r.stderr
    assert (tmp_path / "asked").read_text().splitlines() == [f"export {broken}", f"export {stale}"]
    assert (current / "policy.onnx").read_bytes() == b"new"  # newer than its checkpoint: kept
    assert sorted(p.name for p in (repo / "docs/results/runs").iterdir()) == ["pre-broken-s0", "pre-current-s0",
                                                                             "pre-stale-s0"]  # fmt: skip
