import json

import pytest
from conftest import config_from_command
from hypothesis import given, settings
from hypothesis import strategies as st

from lac.config import make_config
from lac.report.runs import collect, markdown, reproduce_command


def test_reproduce_command_recreates_the_config(tmp_path):
    cfg = make_config(
        "lac-s",
        env="puzzle-3x3-play-singletask-task3-v0",
        steps=1234,
        support="scaled",
        actor_loss="rebrac",
        alpha=0.5,
        actor_hidden=(64, 32),
        seed=7,
        v_min=-5.0,
        v_max=1.0,
        progress=False,
        data_dir="/data/x",
    )
    cmd = reproduce_command(cfg, tmp_path / "r")
    back = config_from_command(cmd)
    expected = {k: v for k, v in cfg.__dict__.items() if k != "preset"}
    assert back == make_config("lac-s", **{**expected, "progress": True})
    assert "--run-dir" in cmd


def test_report_table_from_run_dirs(exported_runs):
    rows = collect([exported_runs["lac-s"]["run_dir"], exported_runs["lac-l"]["run_dir"]])
    assert [r["steps_done"] for r in rows] == [30, 30]
    text = markdown(rows)
    assert "| lac-s | tiny |" in text and "lac train --preset tiny" in text


def _copy_as_seed(src, dst, seed, success):
    """A copy of a run directory that claims another seed and another success at every evaluation."""
    import json
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoints", "export*", "*.png"))
    cfg = json.loads((dst / "config.json").read_text())
    cfg["seed"] = seed
    (dst / "config.json").write_text(json.dumps(cfg))
    evals = [{"step": s, "episodes": 50, "success": success} for s in (10, 20, 30)]
    (dst / "eval.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evals))
    return evals


def test_seed_means_group_runs_that_differ_only_in_the_seed(exported_runs, tmp_path):
    from lac.report.runs import seed_means

    src = exported_runs["lac-s"]["run_dir"]
    evals = _copy_as_seed(src, tmp_path / "a", 0, 0.2)
    _copy_as_seed(src, tmp_path / "b", 1, 0.5)
    last = evals[-1]["step"]
    rows = collect([tmp_path / "a", tmp_path / "b", exported_runs["lac-l"]["run_dir"]], at=(last, 10**9))
    groups = seed_means(rows, at=(last, 10**9))
    assert [g["seeds"] for g in groups] == [[0, 1], [0]]
    assert abs(groups[0]["success_at"][str(last)] - 35.0) < 1e-9
    assert groups[0]["success_at"][str(10**9)] is None  # no seed reached that step: no mean
    assert abs(groups[0]["score"] - 35.0) < 1e-9
    text = markdown(rows, at=(last, 10**9))
    assert "Mean over seeds" in text and "| 0, 1 | 35.0% | — | 35.0% |" in text


def test_a_run_recorded_before_a_field_existed_is_a_seed_of_the_current_default(exported_runs, tmp_path):
    """config.json from before ``expectile`` existed: not another configuration, no ``--expectile None``."""
    import json

    src = exported_runs["lac-s"]["run_dir"]
    _copy_as_seed(src, tmp_path / "new", 0, 0.2)
    _copy_as_seed(src, tmp_path / "old", 1, 0.4)
    cfg = json.loads((tmp_path / "old" / "config.json").read_text())
    del cfg["expectile"]
    (tmp_path / "old" / "config.json").write_text(json.dumps(cfg))
    new, old = collect([tmp_path / "new", tmp_path / "old"])
    assert old["configuration"] == new["configuration"] and old["method"] == new["method"]
    assert "--expectile" not in old["command"]
    recorded = json.loads((tmp_path / "new" / "config.json").read_text())["expectile"]
    assert config_from_command(old["command"]).expectile == recorded  # the command leaves it to the default


def test_the_report_says_which_data_file_each_run_trained_on(exported_runs, tmp_path):
    import json

    src = exported_runs["lac-s"]["run_dir"]
    for name, seed in (("a", 0), ("b", 1), ("old", 2)):
        _copy_as_seed(src, tmp_path / name, seed, 0.5)
    sha = json.loads((tmp_path / "a" / "metadata.json").read_text())["dataset_sha256"]
    meta = json.loads((tmp_path / "b" / "metadata.json").read_text())
    (tmp_path / "b" / "metadata.json").write_text(json.dumps({**meta, "dataset_sha256": "f" * 64}))
    meta = json.loads((tmp_path / "old" / "metadata.json").read_text())
    del meta["dataset_sha256"]  # a run from before runs recorded it
    (tmp_path / "old" / "metadata.json").write_text(json.dumps(meta))
    _copy_as_seed(src, tmp_path / "own", 3, 0.5)  # a run on the user's own data records no digest, and says so
    meta = json.loads((tmp_path / "own" / "metadata.json").read_text())
    meta.update(dataset_sha256=None, dataset_provenance="the user's own data: my.npz")
    (tmp_path / "own" / "metadata.json").write_text(json.dumps(meta))
    text = markdown(collect([tmp_path / "a", tmp_path / "b", tmp_path / "old", tmp_path / "own"]))
    line = next(ln for ln in text.splitlines() if ln.startswith("Training data"))
    assert f"`{sha[:12]}...` (a)" in line and "`ffffffffffff...` (b)" in line and "not recorded (1 run from" in line
    assert "the user's own data: my.npz (own)" in line
    assert "Training data" not in markdown(collect([tmp_path / "old"]))


def test_last_logs_average_the_tail_of_the_metrics(exported_runs):
    import json

    from lac.report.runs import DIAGNOSTICS, LAST_LOGS

    run_dir = exported_runs["lac-s"]["run_dir"]
    metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    (row,) = collect([run_dir])
    tail = metrics[-LAST_LOGS:]
    for k in DIAGNOSTICS:
        assert abs(row["last_logs"][k] - sum(m[k] for m in tail) / len(tail)) < 1e-9 * max(
            1.0, abs(row["last_logs"][k])
        )
    assert "| q_mean | target_mean |" in markdown([row])


def test_table5_pairs_each_family_with_its_lac_critic_preset_and_reports_the_gain():
    from lac.report.table5 import table5, table5_markdown

    def row(preset, seed, score, done=True):
        fam = preset.split("+")[0] if preset not in ("td3bc", "lac-s") else "deterministic"
        return {
            "env": "puzzle-3x3-play-singletask-task1-v0",
            "preset": preset,
            "family": fam,
            "seed": seed,
            "steps_done": 100 if done else 50,
            "steps_planned": 100,
            "score": score,
            "return_mean": -score,
            "command": f"lac train --preset {preset} --seed {seed}",
        }

    rows = [
        row("fql", 0, 10.0),
        row("fql", 1, 20.0),
        row("fql+lac", 0, 40.0),
        row("fql+lac", 1, 60.0, done=False),
        row("td3bc", 0, 30.0),
        row("lac-s", 0, 36.0),
        row("cac", 0, 5.0),
    ]
    t = {r["family"]: r for r in table5(rows)}
    assert set(t) == {"fql", "deterministic", "cac"}
    assert t["fql"]["baseline"]["mean"] == 15.0 and t["fql"]["lac_critic"]["mean"] == 40.0  # unfinished seed out
    assert t["fql"]["gain"] == 25.0 and t["deterministic"]["gain"] == 6.0
    assert t["cac"]["gain"] is None and t["cac"]["lac_critic"]["seeds"] == 0
    text = table5_markdown(rows)
    # fql+lac has one finished seed: the gain is not one the seeds can separate, so it is not in bold
    assert (
        "| +25.0 | one seed on a side |" in text and "not run" in text and "lac train --preset fql+lac --seed 1" in text
    )
    two = [*rows, row("fql+lac", 2, 30.0)]  # fql+lac seeds 40 and 30 against fql's 10 and 20: separated
    assert "**+20.0** | yes |" in table5_markdown(two)
    overlap = [*rows, row("fql+lac", 2, 15.0)]  # 40 and 15 against 10 and 20: the seeds overlap
    assert "| +12.5 | no |" in table5_markdown(overlap)
    below = [*rows, row("fql+lac", 2, 4.0)]  # 40 and 4 against 10 and 20: overlap; 5 and 4 would be below both
    assert "| +7.0 | no |" in table5_markdown(below)
    lower = [r for r in rows if r["preset"] != "fql+lac"] + [row("fql+lac", 0, 5.0), row("fql+lac", 1, 4.0)]
    assert "| -10.5 | yes, the other way (its own critic higher) |" in table5_markdown(lower)
    # a grid variant of both presets is its own row, paired with the same variant
    alpha = [
        {**row("fql", 0, 50.0), "method": "fql (alpha=3)"},
        {**row("fql+lac", 0, 45.0), "method": "fql+lac (alpha=3)"},
    ]
    fql = [r for r in table5(rows + alpha) if r["family"] == "fql"]
    assert [(r["variant"], r["gain"]) for r in fql] == [("", 25.0), ("(alpha=3)", -5.0)]
    assert "| FQL (distilled flow) (alpha=3) |" in table5_markdown(rows + alpha)
    assert "| -5.0 |" in table5_markdown(rows + alpha)  # only a gain is in bold
    # the controlled variant: the own critic at the LAC column's gamma pairs with the +lac default runs there
    lac_rows = [{**r, "gamma": 0.995} for r in rows if r["preset"] == "fql+lac"]
    controlled = [{**row("fql", 0, 30.0), "method": "fql (gamma=0.995)", "gamma": 0.995}]
    other = [r for r in rows if r["preset"] != "fql+lac"]
    fql = [r for r in table5(other + lac_rows + controlled) if r["family"] == "fql"]
    assert [(r["variant"], r["controlled"], r["gain"]) for r in fql] == [
        ("", False, 25.0),
        ("(gamma=0.995)", True, 10.0),
    ]
    assert "FQL (distilled flow) (controlled: both at gamma=0.995)" in table5_markdown(other + lac_rows + controlled)


def test_a_run_at_its_last_step_without_its_summary_is_still_running(exported_runs, tmp_path):
    """Training logged the planned steps but the final evaluation has not been written: not finished yet."""
    src = exported_runs["lac-s"]["run_dir"]
    _copy_as_seed(src, tmp_path / "a", 0, 0.2)
    (tmp_path / "a" / "summary.json").unlink()
    evals = (tmp_path / "a" / "eval.jsonl").read_text().splitlines()
    (tmp_path / "a" / "eval.jsonl").write_text("\n".join(evals[:-1]) + "\n")  # the 30-step evaluation is pending
    (row,) = collect([tmp_path / "a"])
    assert row["steps_done"] == 20 and row["steps_planned"] == 30
    assert "(running: 20.0% so far)" in markdown([row])


def test_objective_column_names_the_family_for_generative_actors():
    from lac.report.runs import _objective

    assert _objective({"family": "deterministic", "actor_loss": "fql", "alpha": 0.3}) == "fql (0.3)"
    assert _objective({"family": "fawac", "actor_loss": "fql", "alpha": 0.3}) == "fawac (0.3)"


def test_a_curve_legend_says_when_later_points_average_fewer_seeds():
    from lac.report.runs import seed_label

    assert seed_label([4, 4, 4]) == "4 seeds"
    assert seed_label([4, 4, 3, 3]) == "3-4 seeds per point"


def _row(env, method, seed, score, steps_done=100, evals=((50, 0.0), (100, 0.0))):
    return {
        "env": env,
        "method": method,
        "preset": method.split(" ")[0],
        "seed": seed,
        "score": score,
        "steps_done": steps_done,
        "steps_planned": 100,
        "return_mean": -1.0,
        "evals": list(evals),
        "run": f"{env}-{method}-{seed}",
        "started": True,
    }


def test_environment_row_is_mean_and_std_over_seeds_and_table3_compares_with_the_full_configuration(tmp_path):
    from lac.report.sweep import plot_seed_bands, sweep_markdown, sweep_tables

    t1, t2 = "puzzle-3x3-play-singletask-task1-v0", "puzzle-3x3-play-singletask-task2-v0"
    other = "cube-single-play-singletask-task1-v0"
    rows = [
        _row(t1, "td3bc", 0, 10.0),
        _row(t1, "td3bc", 1, 30.0),
        _row(t2, "td3bc", 0, 50.0),
        _row(t2, "td3bc", 1, 70.0),
        _row(t1, "lac-s", 0, 40.0),
        _row(t1, "lac-s", 1, 40.0),
        _row(t2, "lac-s", 0, 60.0),
        _row(t2, "lac-s", 1, 60.0, steps_done=50),
        _row(other, "td3bc", 0, 5.0),
    ]
    t = sweep_tables(rows)
    # td3bc on puzzle: task means 20 and 60; per-seed task averages 30 and 50 -> 40, sample std 14.1
    assert t["env_means"][("puzzle-3x3-play", "td3bc")] == 40.0
    assert t["env_std"][("puzzle-3x3-play", "td3bc")] == pytest.approx(200**0.5)
    # lac-s's seed 1 is unfinished on task 2: no environment mean yet
    assert ("puzzle-3x3-play", "lac-s") not in t["env_means"]
    text = sweep_markdown(rows, ["spec"])
    assert "| puzzle-3x3-play | **mean** | 40.0 ± 14.1 |" in text
    assert "sample std over seeds (ddof 1)" in text and "95% bootstrap confidence interval" in text
    # task 1: lac-s's seeds (40, 40) are above both of td3bc's (10, 30): bold; task 2 has one finished lac-s seed
    assert "| puzzle-3x3-play | task1 | 20.0 ± 14.1 [10.0, 30.0] | **40.0 ± 0.0 [40.0, 40.0]** |" in text
    assert "| puzzle-3x3-play | task2 | 60.0 ± 14.1 [50.0, 70.0] | 60.0 (one seed) (1/2 seeds done) |" in text
    table3 = text.split("Table 3 shape")[1].split("Per seed")[0]
    assert "against `lac-s` (the full configuration)" in table3 and "Δ vs lac-s" in table3
    assert "| puzzle-3x3-play | task1 | td3bc | 20.0 ± 14.1 [10.0, 30.0] | -20.0 (seeds separate) |" in table3
    # task 2: one finished lac-s seed, so the difference is neither separated nor an overlap
    assert "| task2 | td3bc | 60.0 ± 14.1 [50.0, 70.0] | +0.0 (one seed on a side: no spread to separate) |" in table3
    fig = plot_seed_bands(rows, tmp_path / "grid.png")
    from PIL import Image

    w, h = Image.open(fig).size
    assert h > w / 2  # two rows of panels (two environments), not one row of three


def test_table5_curves_get_a_panel_per_family_in_the_tables_order_own_critic_first(tmp_path):
    from PIL import Image

    from lac.report.sweep import curve_panels, plot_seed_bands
    from lac.report.table5 import family_panel, paired_families

    env = "scene-play-singletask-task1-v0"
    rows = [_row(env, m, s, 10.0 * s) for m in ("cac", "idql+lac", "idql", "lac-s", "td3bc", "lac-l") for s in (0, 1)]
    assert paired_families(rows) == 2  # TD3+BC/lac-s and IDQL; CAC has no LAC-critic runs
    assert paired_families([r for r in rows if r["preset"] != "idql+lac"]) == 1
    assert list(curve_panels(rows, family_panel).items()) == [
        (("scene-play", "task1", "TD3+BC (deterministic)"), ["td3bc", "lac-s"]),
        (("scene-play", "task1", "IDQL (diffusion)"), ["idql", "idql+lac"]),
        (("scene-play", "task1", "CAC (consistency)"), ["cac"]),
        (("scene-play", "task1", "lac-l"), ["lac-l"]),  # a preset in no pair: a panel of its own, last
    ]
    assert list(curve_panels(rows).values()) == [["cac", "idql+lac", "idql", "lac-s", "td3bc", "lac-l"]]
    w, h = Image.open(plot_seed_bands(rows, tmp_path / "t5.png", panel=family_panel)).size
    assert 1.2 * h < w < 2.5 * h  # two rows of three panels (four drawn), not one row of four


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=2, max_size=8))
def test_seed_stats_are_the_sample_std_and_a_bootstrap_interval_inside_the_seeds_range(values):
    import numpy as np

    from lac.report.sweep import seed_stats

    s = seed_stats(values)
    assert s["n"] == len(values) and s["std"] == pytest.approx(float(np.std(values, ddof=1)), abs=1e-9)
    lo, hi = s["ci95"]
    assert min(values) - 1e-9 <= lo <= s["mean"] + 1e-9 <= hi + 2e-9 <= max(values) + 3e-9
    assert seed_stats(values)["ci95"] == [lo, hi]  # seeded: the same seeds, the same interval


def test_seed_stats_of_two_seeds_span_them_and_of_one_seed_have_no_spread():
    from lac.report.sweep import seed_stats

    two = seed_stats([84.0, 91.33])
    assert two["ci95"] == [84.0, 91.33] and two["std"] == pytest.approx(7.33 / 2**0.5)
    one = seed_stats([50.0])
    assert one["std"] is None and one["ci95"] is None and one["n"] == 1


def test_figure1_from_runs_times_each_methods_trained_artifact_in_one_run(exported_runs, tmp_path):
    """Figure 1 from trained policies: each method's point is its runs' score and its own artifact's latency; a
    method without an artifact (no policy.onnx, no zoo entry) is left out by name."""
    import shutil

    from lac.figures import figure1_from_runs
    from lac.runtime.latency import Protocol

    rows = []
    for name, score in (("lac-s", 90.0), ("lac-l", 70.0)):
        run = tmp_path / name
        shutil.copytree(exported_runs[name]["run_dir"], run)
        rows += [
            {**_row("puzzle-3x3-play-singletask-task1-v0", name, seed, score + 4 * seed), "run_dir": str(run)}
            for seed in (0, 1)
        ]
    rows.append({**_row("puzzle-3x3-play-singletask-task1-v0", "fql", 0, 10.0), "run_dir": str(tmp_path / "none")})
    said = []
    path, doc = figure1_from_runs(
        rows, tmp_path / "fig1.png", zoo=tmp_path / "no-zoo", protocol=Protocol(warmup=5, iters=50),
        progress=False, log=said.append,
    )  # fmt: skip
    assert path.stat().st_size > 10_000 and json.loads(path.with_suffix(".json").read_text())["results"]
    points = {r["report_method"]: r for r in doc["results"]}
    assert set(points) == {"lac-s", "lac-l"} and any("skipped fql" in s for s in said)
    assert points["lac-s"]["score"] == 92.0 and points["lac-s"]["score_std"] == pytest.approx(8**0.5)
    assert points["lac-s"]["artifact"].endswith("lac-s/policy.onnx") and points["lac-l"]["p50_ms"] > 0
    assert points["lac-l"]["actor"].startswith("Det. [512]x4")


def _scaling_row(critic, loss, n, layers, seed, score, hidden=(256, 256), done=True):
    r = _row("scene-play-singletask-task1-v0", "lac-s", seed, score, steps_done=100 if done else 40)
    return {
        **r,
        "critic_recipe": (critic, loss, n),
        "critic_layers": layers,
        "critic_width": 256,
        "actor_hidden": list(hidden),
        "param_counts": {"actor": sum(hidden) * 10, "critic": 1},
        "steps_per_sec": 100.0 / layers,
        "cpu": "AuthenticAMD family 26 model 2" if layers == 4 else "unrecorded",
    }


def test_the_scaling_figures_group_runs_by_critic_depth_n_step_and_actor_size(tmp_path):
    """Figures 3, 4 and 6 from run rows: each point is its configuration's finished seeds, each critic its own line;
    an unfinished cell is queued, not a point; a step's cost per depth is the runs' logged rate."""
    from lac.report import scaling

    rows = [
        _scaling_row("mlp", "mse", 1, 4, 0, 30.0),
        _scaling_row("mlp", "mse", 1, 4, 1, 40.0),
        _scaling_row("resmlp", "mse", 1, 4, 0, 20.0),
        {**_scaling_row("resmlp", "categorical", 4, 4, 0, 10.0), "score_se": 2.5},
        _scaling_row("resmlp", "categorical", 4, 32, 0, 90.0),
        _scaling_row("resmlp", "categorical", 4, 32, 1, 80.0),
        _scaling_row("resmlp", "categorical", 1, 32, 0, 50.0),
        _scaling_row("resmlp", "categorical", 8, 4, 0, 5.0, done=False),
        _scaling_row("resmlp", "categorical", 4, 32, 0, 60.0, hidden=(64, 64)),
        _scaling_row("resmlp", "categorical", 4, 16, 0, 99.0, hidden=(64, 64)),  # not Figure 6's critic
        _scaling_row("resmlp", "categorical", 4, 64, 0, 70.0),  # one horizon at 64 layers: Figure 3's alone
    ]
    depth = scaling.depth_points(rows)
    lac = "LAC: residual + LayerNorm, n = 4, categorical"
    assert depth[(lac, 32)]["mean"] == 85.0 and depth[(lac, 32)]["n"] == 2 and depth[(lac, 4)]["n"] == 1
    assert depth[("plain MLP, 1-step MSE (TD3+BC's)", 4)]["steps_per_sec"] == 25.0
    table = scaling.depth_markdown(rows)  # a rate beside the CPU it was measured on
    assert (
        f"| {lac} | 4 | 10.0 (one seed: seed 0; episodes' s.e. 2.5) | 25.0 | AuthenticAMD family 26 model 2 |" in table
    )
    assert f"| {lac} | 32 | 85.0 ± 7.1 [80.0, 90.0] (2 seeds) | 3.1 | unrecorded |" in table
    assert all(k[0] != "x" for k in depth) and (lac, 16) not in depth  # the [64]x2 actor is not Figure 3's
    grid = scaling.nstep_points(rows)
    assert grid[(1, 32)]["mean"] == 50.0 and grid[(8, 4)]["mean"] is None  # unfinished: queued
    assert depth[(lac, 64)]["mean"] == 70.0 and {d for _, d in grid} == {4, 32}  # a depth of one n: no grid column
    assert "Left out of the grid, for it ran one horizon only: 64 layers (Figure 3 has it)." in scaling.nstep_markdown(
        rows
    )
    assert scaling.left_out_sentence([64, 128, 256]) == (
        "Left out of the grid, for they ran one horizon only: 64 layers, 128 layers and 256 layers (Figure 3 has them)."
    )
    assert "| 1 |  | 50.0 |" in scaling.nstep_markdown(rows) and "| 85.0 ± 7.1 (2 seeds) |" in scaling.nstep_markdown(
        rows
    )
    assert "| 8 | queued |  |" in scaling.nstep_markdown(rows)
    assert "own evaluation episodes alone (binomial, the last three evaluations) is 2.5 to 2.5 points" in (
        scaling.nstep_markdown(rows)
    )
    assert all(scaling.SE_FLOOR in t for t in (scaling.nstep_markdown(rows), scaling.actor_markdown(rows)))
    actor = scaling.actor_points(rows)
    assert sorted(actor) == [(1280, "64x64"), (5120, "256x256")]
    assert "| [256]x2 | 5,120 | 85.0 ± 7.1 [80.0, 90.0] (2 seeds) | 30.0 us |" in scaling.actor_markdown(
        rows, {"256x256": 0.03}
    )
    assert "| [64]x2 | 1,280 | 60.0 (one seed: seed 0) |" in scaling.actor_markdown(rows)
    assert [scaling.actor_shape(h) for h in ("64x64", "1024x1024x1024x1024", "512x256")] == [
        "[64]x2", "[1024]x4", "[512, 256]"
    ]  # fmt: skip
    for draw in (scaling.depth_figure, scaling.nstep_figure, scaling.actor_figure):
        assert draw(rows, tmp_path / f"{draw.__name__}.png").stat().st_size > 10_000


def test_a_scores_episode_standard_error_is_the_binomial_one_of_its_last_three_evaluations():
    """sqrt(sum p(1 - p) / episodes) / 3: zero where every episode agrees, largest at p = 0.5, shrinking as
    sqrt(episodes); unknown where an evaluation did not record its episodes or its success."""
    import math

    from lac.run.records import score_standard_error

    def ev(p, n=50):
        return {"step": 0, "success": p, "episodes": n}

    half = score_standard_error([ev(0.9), ev(0.5), ev(0.5), ev(0.5)])  # only the last three count
    assert half == pytest.approx(math.sqrt(3 * 0.25 / 50) / 3)
    assert score_standard_error([ev(1.0), ev(0.0), ev(1.0)]) == 0.0
    assert score_standard_error([ev(0.3)] * 3) < half
    assert score_standard_error([ev(0.5, 200)] * 3) == pytest.approx(half / 2)
    assert score_standard_error([ev(0.5), {"step": 1, "success": 0.5}]) is None
    assert score_standard_error([]) is None


def test_a_scaling_line_bars_only_its_points_of_two_seeds_and_draws_no_band_between_points():
    """A point of two seeds gets a ± sample-std bar and a mark per seed; a point of one seed a "1 seed" note, no bar;
    nothing is filled between points (a band would draw a spread where no run was)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from lac.report import scaling
    from lac.report.sweep import seed_stats

    two, one = {**seed_stats([80.0, 90.0]), "scores": [80.0, 90.0]}, {**seed_stats([50.0]), "scores": [50.0]}
    fig, ax = plt.subplots()
    scaling._line(ax, [4, 32], [one, two], "LAC")
    (bar,) = ax.containers
    ((x0, lo), (_, hi)) = bar.lines[2][0].get_segments()[0]
    assert x0 == 32 and (lo, hi) == pytest.approx((85.0 - two["std"], 85.0 + two["std"]))
    seeds = [ln for ln in ax.lines if ln.get_marker() == "x"]
    assert [list(ln.get_ydata()) for ln in seeds] == [[80.0, 90.0]]
    assert [t.get_text() for t in ax.texts] == ["1 seed"]
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]
    plt.close(fig)


def test_a_runs_cpu_is_its_segments_one_cpu_else_mixed_or_unrecorded():
    from lac.report.runs import _cpu

    one, other = "AuthenticAMD family 25 model 1", "AuthenticAMD family 26 model 2"
    assert _cpu({"history": [{"cpu": one}, {"cpu": one}]}) == one
    assert _cpu({"history": [{"cpu": one}, {"cpu": other}]}) == "mixed"
    assert _cpu({"history": [{"from_step": 0}, {"cpu": one}]}) == "mixed"  # a segment from before the record
    assert _cpu({"history": [{"from_step": 0}]}) == _cpu({}) == "unrecorded"


def test_lac_report_reads_runs_without_importing_jax():
    """`lac report` over run directories reads their files and prints the table without paying JAX's import."""
    import subprocess
    import sys
    from pathlib import Path

    stored = Path(__file__).parents[1] / "docs/results/runs"
    runs = [str(stored / f"scene-t5-{r}") for r in ("td3bc-s0", "td3bc-s1", "idql-s0")]  # two seeds: the bootstrap
    code = (
        "import sys; from lac.cli.main import main\n"
        "try:\n    main(['report', *sys.argv[1:]])\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'optax')))"
    )
    r = subprocess.run([sys.executable, "-c", code, *runs], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "| run |" in r.stdout and "Table 2 shape" in r.stdout and "[29.3, 32.7]" in r.stdout
    assert r.stdout.strip().splitlines()[-1] == "[]"
