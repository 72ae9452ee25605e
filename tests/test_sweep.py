"""Sweeps: a spec's cross product as run directories, resumable, idempotent, on local processes and Ray."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lac.report import runs as report
from lac.report import sweep as report_sweep
from lac.sweep.cell import load_cells
from lac.sweep.engine import SweepSpecError, expand, run_sweep

ENV = "puzzle-3x3-play-singletask-task1-v0"


def write_spec(path, data_dir, grid="n_step = [1, 4]", seeds="[0, 1]", extra="", lr_line=""):
    path.write_text(f"""
name = "t"
envs = ["{ENV}"]
presets = ["tiny"]
seeds = {seeds}
retries = 1
{extra}
[set]
steps = 30
{lr_line}
data_dir = "{data_dir}"
eval_every = 30
eval_episodes = 1
log_every = 10
checkpoint_every = 10
batch_size = 32
[grid]
{grid}
""")
    return path


def table_from_summaries(sweep_dir):
    """Per configuration, straight from the runs' summary.json files: score mean and std over seeds, and the
    mean return of the last three evaluations (the tiny runs solve nothing, so returns carry the signal)."""
    scores, returns = {}, {}
    for cell in load_cells(sweep_dir):
        summary = json.loads((sweep_dir / "runs" / cell.name / "summary.json").read_text())
        key = cell.name.rsplit("-s", 1)[0]
        scores.setdefault(key, []).append(100 * summary["score"])
        returns.setdefault(key, []).append(np.mean([e["return_mean"] for e in summary["evals"][-3:]]))
    out = {}
    for k in scores:
        out[f"{k} mean"], out[f"{k} std"] = float(np.mean(scores[k])), float(np.std(scores[k]))
        out[f"{k} return"] = float(np.mean(returns[k]))
    return out


def table_from_report(sweep_dir):
    dirs, _, _ = report_sweep.expand_run_dirs([sweep_dir])
    t = report_sweep.sweep_tables(report.collect(dirs))
    by_method = {m: c for (_, _, m), c in t["cells"].items()}
    names = {c.name.rsplit("-s", 1)[0]: c for c in load_cells(sweep_dir)}
    out = {}
    for key, cell in names.items():
        from lac.config import Config

        c = by_method[report.method_label(Config.from_dict(cell.config))]
        out[f"{key} mean"], out[f"{key} std"], out[f"{key} return"] = c["mean"], c["std"], c["mean_return"]
    return out


def test_only_runs_the_named_cells_and_refuses_a_name_the_spec_lacks(tiny_data_dir, tmp_path):
    """``--only``: the queue's one cell at a time; the record still holds every cell of the spec."""
    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir, grid="n_step = [1]")
    sweep_dir = tmp_path / "sweep"
    with pytest.raises(SweepSpecError, match="--only names cells the spec does not have: nothing"):
        run_sweep(spec, sweep_dir, progress=False, log=lambda *_: None, only=["nothing"])
    names = [c.name for c in load_cells(sweep_dir)]
    assert len(names) == 2
    result = run_sweep(spec, sweep_dir, progress=False, log=lambda *_: None, only=[names[1]])
    assert result["done"] == [names[1]] and not (sweep_dir / "runs" / names[0] / "summary.json").exists()
    assert [c.name for c in load_cells(sweep_dir)] == names


def test_plain_run_directories_with_seeds_print_the_table_shapes(tiny_data_dir, tmp_path, capsys):
    """``lac report`` over harvested run directories (no sweep record): seeds of one configuration get Table 2's
    and Table 3's shapes, as a sweep does; a single run gets only the per-run table."""
    from lac.cli.main import main

    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir, grid="n_step = [1]", seeds="[0, 1]")
    run_sweep(spec, tmp_path / "sweep", jobs=2, progress=False, log=lambda *_: None)
    runs = sorted(str(p) for p in (tmp_path / "sweep" / "runs").iterdir())
    assert main(["report", *runs]) == 0
    out = capsys.readouterr().out
    assert "Table 2 shape" in out and "| seed 0 | seed 1 |" in out and "one seed" not in out
    assert main(["report", runs[0]]) == 0
    assert "Table 2 shape" not in capsys.readouterr().out


def test_local_sweep_runs_every_cell_and_a_rerun_retrains_nothing(tiny_data_dir, tmp_path):
    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir)
    sweep_dir = tmp_path / "sweep"
    result = run_sweep(spec, sweep_dir, jobs=2, progress=False, log=lambda *_: None)
    assert sorted(result["done"]) == sorted(c.name for c in load_cells(sweep_dir)) and not result["failed"]
    assert len(result["done"]) == 4 and {c.config["n_step"] for c in load_cells(sweep_dir)} == {1, 4}
    stamps = {p: p.stat().st_mtime_ns for p in sweep_dir.glob("runs/*/checkpoints/*.msgpack")}
    again = run_sweep(spec, sweep_dir, progress=False, log=lambda *_: None)
    assert sorted(again["skipped"]) == sorted(result["done"])
    assert {p: p.stat().st_mtime_ns for p in sweep_dir.glob("runs/*/checkpoints/*.msgpack")} == stamps
    assert table_from_report(sweep_dir) == pytest.approx(table_from_summaries(sweep_dir))
    ident = json.loads((sweep_dir / "sweep.json").read_text())["id"]
    assert {
        (h["engine"], h["sweep_id"])
        for m in sweep_dir.glob("runs/*/metadata.json")
        for h in json.loads(m.read_text())["history"]
    } == {("local", ident)}
    text = report_sweep.sweep_markdown(report.collect(report_sweep.expand_run_dirs([sweep_dir])[0]), ["spec"])
    assert "Table 2 shape" in text and "Table 3 shape" in text and "seed 1" in text


def test_seeds_together_train_each_configurations_seeds_in_one_process(tiny_data_dir, tmp_path):
    """--seeds-together: each configuration's two seeds are one vmapped process (lac train --seeds), each seed
    its own finished run directory, the same cells done as one by one, and a rerun trains nothing."""
    from lac.sweep.engine import seed_groups

    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir, grid="n_step = [1, 4]", seeds="[0, 1]")
    sweep_dir = tmp_path / "sweep"
    result = run_sweep(spec, sweep_dir, jobs=2, progress=False, log=lambda *_: None, seeds_together=True)
    cells = load_cells(sweep_dir)
    groups = {tuple(g) for g in seed_groups(cells).values()}
    assert len(groups) == 2 and all(len(g) == 2 for g in groups)
    assert sorted(result["done"]) == sorted(c.name for c in cells) and not result["failed"]
    for c in cells:
        run_dir = sweep_dir / "runs" / c.name
        assert json.loads((run_dir / "summary.json").read_text())["steps"] == 30
        assert json.loads((run_dir / "config.json").read_text())["seed"] == c.config["seed"]
    notes = [p.read_text() for p in (sweep_dir / "logs").glob("*.log") if "trained in one process" in p.read_text()]
    assert len(notes) == 2  # the second seed of each group points to the first one's log
    again = run_sweep(spec, sweep_dir, progress=False, log=lambda *_: None, seeds_together=True)
    assert sorted(again["skipped"]) == sorted(result["done"])


def test_ray_engine(tiny_data_dir, tmp_path):
    ray = pytest.importorskip("ray")  # the dev extra installs it, so CI runs this
    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir, grid="n_step = [1]")  # seeds 0 and 1 of n_step 1
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_sweep(spec, tmp_path / "sweep", engine="ray", progress=False, log=lambda *_: None)
    finally:
        ray.shutdown()
    assert len(result["done"]) == 2 and not result["failed"]
    assert table_from_report(tmp_path / "sweep") == pytest.approx(table_from_summaries(tmp_path / "sweep"))
    for name in result["done"]:
        summary = json.loads((tmp_path / "sweep" / "runs" / name / "summary.json").read_text())
        assert summary["steps"] == 30 and summary["score"] is not None
        history = json.loads((tmp_path / "sweep" / "runs" / name / "metadata.json").read_text())["history"]
        assert [(h["from_step"], h["engine"]) for h in history] == [(0, "ray")]


def _pids_of(pattern):
    r = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
    return [int(p) for p in r.stdout.split()]


def test_kill_9_of_the_driver_and_of_a_run_then_rerun(tiny_data_dir, tmp_path):
    spec = write_spec(tmp_path / "spec.toml", tiny_data_dir, grid="steps = [30, 300]", seeds="[0]")
    sweep_dir = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "lac.cli", "sweep", str(spec), "--dir", str(sweep_dir), "--jobs", "2", "--no-progress"]
    driver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    long_runs = ["task1-tiny-steps300-s0"]
    deadline = time.time() + 300
    # wait until both short runs finished and a long one has written a checkpoint
    while time.time() < deadline:
        short_done = (sweep_dir / "runs" / "puzzle-3x3-task1-tiny-steps30-s0" / "summary.json").exists()
        ckpts = list(sweep_dir.glob("runs/*steps300*/checkpoints/ckpt_*.msgpack"))
        if short_done and ckpts:
            break
        time.sleep(0.2)
    assert short_done and ckpts, "the sweep did not get going"
    finished = {p: p.stat().st_mtime_ns for p in sweep_dir.glob("runs/*steps30-*/summary.json")}
    victims = [p for name in long_runs for p in _pids_of(f"lac.sweep.cell _cell {sweep_dir} puzzle-3x3-{name}")]
    assert victims
    os.kill(victims[0], signal.SIGKILL)  # one run dies...
    time.sleep(1.0)
    os.killpg(driver.pid, signal.SIGKILL)  # ...then the driver
    driver.wait()
    time.sleep(1.0)
    assert _pids_of(f"lac.sweep.cell _cell {sweep_dir}") == []  # no orphan trains on
    result = run_sweep(spec, sweep_dir, jobs=2, progress=False, log=lambda *_: None)
    assert len(result["done"]) == 2 and not result["failed"]
    assert {p: p.stat().st_mtime_ns for p in sweep_dir.glob("runs/*steps30-*/summary.json")} == finished
    for name in long_runs:
        summary = json.loads((sweep_dir / "runs" / f"puzzle-3x3-{name}" / "summary.json").read_text())
        assert summary["steps"] == 300
    assert table_from_report(sweep_dir) == pytest.approx(table_from_summaries(sweep_dir))


def test_a_failing_run_is_reported_and_the_others_finish(tiny_data_dir, tmp_path):
    spec = write_spec(
        tmp_path / "spec.toml",
        tiny_data_dir,
        seeds="[0]",
        grid=f'data_dir = ["{tiny_data_dir}", "{tmp_path / "nowhere"}"]',
    )
    result = run_sweep(spec, tmp_path / "sweep", progress=False, log=lambda *_: None)
    assert len(result["done"]) == 1 and len(result["failed"]) == 1
    ((name, error),) = result["failed"].items()
    assert "nowhere" in name and "is not in" in error  # the dataset error, from the run's log
    status = json.loads((tmp_path / "sweep" / "status.json").read_text())
    assert status[name]["attempts"] == 2 and status[name]["state"] == "failed"  # retried once
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "sweep", str(spec), "--dir", str(tmp_path / "sweep"), "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and "1 failed" in r.stdout and "is not in" in r.stdout


def test_a_run_directory_of_another_configuration_is_not_resumed_as_the_cell(tmp_path, capsys):
    """A copied or edited run directory whose learning fields differ from its cell's, finished or not, fails
    without a retry and keeps its files; steps, evaluation and fields added to Config later do not count."""
    from lac.cli.main import main
    from lac.sweep.cell import config_conflicts, sweep_id
    from lac.sweep.engine import prepare

    spec = write_spec(tmp_path / "spec.toml", tmp_path, grid="n_step = [4]", seeds="[0]")
    (cell,), _ = prepare(spec, tmp_path / "sweep")
    assert config_conflicts(cell.config, {**cell.config, "steps": 100, "eval_every": 50}) == []
    assert config_conflicts(cell.config, {**cell.config, "seed": 1, "n_step": 1}) == ["n_step", "seed"]
    older = {k: v for k, v in cell.config.items() if k != "consistency_sample_steps"}  # written before it existed
    assert config_conflicts(cell.config, older) == []
    run_dir = tmp_path / "sweep" / "runs" / cell.name
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({**cell.config, "seed": 3}))
    (run_dir / "summary.json").write_text(json.dumps({"steps": cell.config["steps"], "score": 0.5}))  # "finished"
    result = run_sweep(spec, tmp_path / "sweep", progress=False, log=lambda *_: None)
    assert (
        result["done"] == []
        and result["skipped"] == []
        and "differs from this cell in seed" in result["failed"][cell.name]
    )
    status = json.loads((tmp_path / "sweep" / "status.json").read_text())
    assert status[cell.name]["attempts"] == 1  # the spec allows a retry; it cannot help here
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 3 and not (run_dir / "checkpoints").exists()
    assert main(["report", str(tmp_path / "sweep")]) == 0
    assert f"warning: {run_dir} differs from its sweep cell in seed" in capsys.readouterr().err
    ident = sweep_id(tmp_path / "sweep")
    prepare(spec, tmp_path / "sweep")  # the sweep keeps its id when it is prepared again
    assert sweep_id(tmp_path / "sweep") == ident and len(ident) == 32


def test_an_unset_cac_horizon_matches_a_run_this_sweep_started_not_one_copied_in():
    """CAC's schedule spans the steps its run started with: a cell's unset horizon matches the run's own when
    that equals the cell's steps, when this sweep started the run, or when the run's start was not recorded."""
    from lac.config import Config
    from lac.sweep.cell import config_conflicts

    cell = {**json.loads(Config(family="cac").to_json()), "steps": 100_000}
    run = {**cell, "consistency_horizon": 20_000}
    began = lambda sweep: [{"from_step": 0, "sweep_id": sweep}, {"from_step": 20_000, "sweep_id": "this"}]  # noqa
    assert config_conflicts(cell, {**cell, "consistency_horizon": 100_000}, began("other"), "this") == []
    assert config_conflicts(cell, run, began("this"), "this") == []  # this sweep's steps were raised
    assert config_conflicts(cell, run, began("other"), "this") == ["consistency_horizon"]  # copied in
    assert config_conflicts(cell, run, began(None), "this") == ["consistency_horizon"]  # a lac train run
    assert config_conflicts(cell, run, None, "this") == []  # no history: older runs cannot tell
    assert config_conflicts(cell, run, [{"from_step": 20_000, "sweep_id": "this"}], "this") == []
    assert config_conflicts({**cell, "consistency_horizon": 500}, run, began("this"), "this") == ["consistency_horizon"]


@pytest.mark.parametrize(
    "spec, match",
    [
        ({"envs": [ENV], "set": {"n_stepp": 4}}, "n_stepp: not a Config field"),
        ({"envs": [ENV], "grid": {"n_step": [0, 4]}}, "n_step must be >= 1"),
        ({"envs": [ENV], "seeds": []}, "cross product is empty"),
        ({"envs": [ENV], "grid": {"n_step": []}}, "non-empty list"),
        ({"envs": [ENV], "set": {"seed": 3}}, "'seeds' list"),
        ({"envs": [ENV], "steps": 10}, "unknown spec keys"),
        ({"envs": ["nope-v0"]}, "unknown dataset"),
        ({"presets": ["lac-s"]}, "needs 'envs'"),
        ({"envs": [ENV], "presets": ["lac-xl"]}, "unknown preset"),
        ({"envs": [ENV], "retries": -1}, "retries"),
        ({"envs": [ENV], "seeds": [0, 1], "zoo_seed": {"lac-s": 2}}, "zoo_seed"),
        ({"envs": [ENV], "zoo_seed": {"td3bc": 0}}, "zoo_seed"),
        ({"envs": [ENV], "zoo_seed": [1]}, "zoo_seed"),
        ({"envs": [ENV], "zoo_seed": {"lac-s": True}}, "zoo_seed"),
        ({"envs": [ENV], "set": {"steps": 1.5}}, "steps must be an integer, got 1.5"),
        ({"envs": [ENV], "grid": {"actor_hidden": [[64, 64], [64.5]]}}, "actor_hidden must be a list of integers"),
        ({"envs": [ENV], "set": {"lr": "fast"}}, "lr must be a number"),
    ],
)
def test_spec_errors_are_clear_before_any_run(spec, match):
    with pytest.raises(SweepSpecError, match=match):
        expand(spec)


def test_a_spec_may_card_no_seed_of_a_preset():
    """``[zoo_seed] preset = false``: the harvest cards none of that preset's runs; the cells train as before."""
    assert len(expand({"envs": [ENV], "seeds": [0, 1], "zoo_seed": {"lac-s": False}})) == 2


def test_spec_error_from_the_cli_starts_nothing(tmp_path):
    (tmp_path / "bad.toml").write_text(f'envs = ["{ENV}"]\n[grid]\ncritic = ["resmlp", "transformer"]\n')
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "sweep", str(tmp_path / "bad.toml"), "--dir", str(tmp_path / "sw")],
        capture_output=True,
        text=True,
    )
    assert (
        r.returncode == 2
        and "critic must be resmlp, mlp, mlp_ln or mlp_mish" in r.stderr
        and "Traceback" not in r.stderr
    )
    assert not (tmp_path / "sw").exists()


def test_a_started_run_keeps_its_configuration_an_unstarted_one_may_change(tmp_path):
    """The recorded configuration binds only runs that exist; fields added to Config later count as defaults."""
    import json

    from lac.sweep.engine import prepare
    from lac.sweep.spec import SweepSpecError

    sweep = tmp_path / "sweep"
    spec = write_spec(tmp_path / "spec.toml", tmp_path, grid="n_step = [1, 4]", seeds="[0]")
    cells, _ = prepare(spec, sweep)
    record = json.loads((sweep / "sweep.json").read_text())
    for c in record["cells"]:
        del c["config"]["consistency_sample_steps"]  # as written before that field existed
    (sweep / "sweep.json").write_text(json.dumps(record))
    started = cells[0].name
    (sweep / "runs" / started).mkdir(parents=True)
    (sweep / "runs" / started / "config.json").write_text(json.dumps(cells[0].config))
    prepare(spec, sweep)  # unchanged spec: the missing field is its default
    write_spec(spec, tmp_path, grid="n_step = [1, 4]", seeds="[0]", extra="", lr_line="lr = 0.001")
    with pytest.raises(SweepSpecError, match="different configuration"):
        prepare(spec, sweep)
    (sweep / "runs" / started / "config.json").unlink()
    (sweep / "runs" / started).rmdir()
    cells2, _ = prepare(spec, sweep)  # nothing started: the new configuration is taken
    assert all(c.config["lr"] == 0.001 for c in cells2)


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "docs" / "sweeps").glob("*.toml")), ids=lambda p: p.stem
)
def test_the_documented_sweep_specs_are_valid(path):
    from lac.sweep.spec import expand, read_spec

    spec, _ = read_spec(path)
    cells = expand(spec)
    assert cells and len({c.name for c in cells}) == len(cells)


def test_report_shows_a_cell_not_started_as_not_started(exported_runs, tmp_path, capsys):
    """A spec's cell without a run directory is in the report, marked, and keeps its method's mean unfinished."""
    import shutil

    from lac.cli.main import main
    from lac.sweep.engine import prepare

    sweep = tmp_path / "sweep"
    spec = write_spec(tmp_path / "spec.toml", tmp_path, grid="n_step = [1, 4]", seeds="[0, 1]")
    cells, _ = prepare(spec, sweep)
    started = next(c.name for c in cells if c.config["n_step"] == 1 and c.config["seed"] == 0)
    shutil.copytree(exported_runs["lac-s"]["run_dir"], sweep / "runs" / started)
    cell = next(c for c in cells if c.name == started)
    (sweep / "runs" / started / "config.json").write_text(json.dumps(cell.config))  # a run of that cell
    assert main(["report", str(sweep), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    table2 = out.split("Table 3 shape")[0]
    # neither configuration has all its seeds: one has a finished run, the other none started
    assert "unfinished (1/2 seeds done)" in table2 and "unfinished (0/2 seeds done)" in table2, table2
    per_run = out.split("| run | preset")[1].split("Success:")[0]
    assert per_run.count("| not started |") == 3  # the steps column, one row per unstarted cell
    per_seed = out.split("Per seed")[1].split("Reproduce")[0]
    assert per_seed.count("| not started") == 3 and "step 30" not in per_seed
    rows = json.loads((tmp_path / "r.json").read_text())["runs"]
    assert sorted(r["run"] for r in rows) == sorted(c.name for c in cells)
    assert [r["run"] for r in rows if r["started"]] == [started]


def test_a_started_cell_is_finished_only_at_the_sweeps_steps(exported_runs, tmp_path, capsys):
    """A cell's run that stopped short of the sweep's steps (a shorter run copied in, or a spec whose steps were
    raised) is unfinished in the report, even though its own summary is complete."""
    import shutil

    from lac.cli.main import main
    from lac.sweep.engine import prepare

    sweep = tmp_path / "sweep"
    spec = write_spec(tmp_path / "spec.toml", tmp_path, grid="n_step = [1]", seeds="[0]")
    (cell,), _ = prepare(spec, sweep)
    shutil.copytree(exported_runs["lac-s"]["run_dir"], sweep / "runs" / cell.name)
    (sweep / "runs" / cell.name / "config.json").write_text(json.dumps(cell.config))  # a finished 30-step run
    record = json.loads((sweep / "sweep.json").read_text())
    record["cells"][0]["config"]["steps"] = 60  # the sweep goes on to 60
    (sweep / "sweep.json").write_text(json.dumps(record))
    assert main(["report", str(sweep), "--json", str(tmp_path / "r.json")]) == 0
    assert "unfinished (0/1 seeds done)" in capsys.readouterr().out.split("Table 3 shape")[0]
    (row,) = json.loads((tmp_path / "r.json").read_text())["runs"]
    assert row["started"] and row["steps_planned"] == 60 and row["steps_done"] == 30


def test_a_cac_sweep_whose_steps_are_raised_carries_its_runs_on(tiny_data_dir, tmp_path):
    """The legitimate case the configuration check must let through: this sweep started the CAC run (its horizon
    resolved to the first steps), then the spec's steps were raised; the run resumes and keeps its schedule."""

    def spec(steps):
        return (tmp_path / "cac.toml").write_text(f"""
name = "c"
envs = ["{ENV}"]
presets = ["tiny"]
seeds = [0]
retries = 0
[set]
family = "cac"
steps = {steps}
data_dir = "{tiny_data_dir}"
eval_episodes = 0
log_every = 2
checkpoint_every = 2
batch_size = 32
actor_hidden = [32, 32]
num_samples = 4
critic = "mlp"
critic_width = 32
critic_depth = 2
critic_loss = "mse"
n_step = 1
critic_ensemble = 2
q_agg = "min"
""")

    spec(4)
    first = run_sweep(tmp_path / "cac.toml", tmp_path / "sweep", progress=False, log=lambda *_: None)
    (name,) = first["done"]
    spec(6)
    again = run_sweep(tmp_path / "cac.toml", tmp_path / "sweep", progress=False, log=lambda *_: None)
    assert again["done"] == [name] and not again["failed"] and again["skipped"] == []
    run_dir = tmp_path / "sweep" / "runs" / name
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["steps"] == 6 and saved["consistency_horizon"] == 4
    ident = json.loads((tmp_path / "sweep" / "sweep.json").read_text())["id"]
    history = json.loads((run_dir / "metadata.json").read_text())["history"]
    assert [(h["from_step"], h["sweep_id"]) for h in history] == [(0, ident), (4, ident)]


def test_a_run_started_under_nice_keeps_its_niceness_in_its_own_session():
    """A run is its own session (its own autogroup on Linux): ``nice lac sweep`` must still yield the CPU."""
    code = (
        "import os; from lac.sweep.cell import keep_niceness; keep_niceness(); p = '/proc/self/autogroup'; "
        "print(os.nice(0), open(p).read().split()[-1] if os.path.exists(p) else 'none')"
    )
    out = subprocess.run(
        ["nice", "-n", "7", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        start_new_session=True,
        check=True,
    ).stdout.split()
    want = str(min(19, os.nice(0) + 7))  # `nice -n 7` adds to the niceness the tests run at
    assert out[0] == want and out[1] in (want, "none"), out  # "none": no autogroups, the nice value alone counts


def test_a_process_sharing_its_session_leaves_the_session_autogroup_alone(tmp_path):
    """Only a session leader renices its autogroup: a child of a shell must not renice the shell's session."""
    code = (
        "import os, subprocess, sys; p = '/proc/self/autogroup'; "
        'child = "from lac.sweep.cell import keep_niceness; keep_niceness()"; '
        "subprocess.run(['nice', '-n', '7', sys.executable, '-c', child], check=True); "
        "print(os.getsid(0) == os.getpid(), open(p).read().split()[-1] if os.path.exists(p) else 'none')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, start_new_session=True, check=True
    ).stdout.split()
    assert out[0] == "True" and out[1] in ("0", "none"), out  # the leader's group keeps nice 0


def test_a_missing_dataset_is_generated_once_on_all_the_sweeps_cores_before_its_runs(tmp_path, monkeypatch):
    """Queued runs that would each generate the same dataset get it from the driver, once, with every core;
    runs that are done, do not generate, or train on their own data ask for nothing."""
    import lac.data.generate
    from lac.sweep.engine import _generate_data

    calls = []
    monkeypatch.setattr(
        lac.data.generate, "generate", lambda name, data_dir, **kw: calls.append((name.base, data_dir, kw))
    )
    spec = {
        "envs": [ENV, "puzzle-3x3-play-singletask-task2-v0", "cube-single-play-singletask-task1-v0"],
        "presets": ["tiny"],
        "seeds": [0, 1],
        "set": {"generate_data": True, "data_dir": str(tmp_path)},
    }
    cells = expand(spec)
    state = {c.name: "queued" for c in cells}
    for c in cells:
        if c.config["env"].startswith("cube"):
            state[c.name] = "done"

    class View:
        bar = None

        def write(self, msg, log):
            log(msg)

    lines = []
    _generate_data(cells, state, View(), lines.append)
    assert calls == [
        ("puzzle-3x3-play-v0", str(tmp_path), {"workers": len(os.sched_getaffinity(0)), "progress": False})
    ]
    assert "generating puzzle-3x3-play-v0" in lines[0]
    calls.clear()
    no_gen = expand({**spec, "set": {"data_dir": str(tmp_path)}})
    _generate_data(no_gen, {c.name: "queued" for c in no_gen}, View(), lines.append)
    assert calls == []


def test_a_sweeps_runs_never_preallocate_a_shared_gpus_memory(monkeypatch):
    """JAX preallocates 75% of a GPU per process: a sweep's runs allocate as they need, unless the user chose."""
    from lac.sweep.cell import thread_env

    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    env = thread_env(2)
    assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false" and env["OMP_NUM_THREADS"] == "2"
    monkeypatch.setenv("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.3")  # the user's own split of the GPU stands
    assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in thread_env(2)
