"""The zoo: an entry written from a run directory, listed, loaded as zoo:..., and its card reproduced by lac eval."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import config_from_command


def test_a_card_from_a_run_stopped_before_its_planned_steps_reproduces_that_step():
    """The card's command trains the carded checkpoint: a run planned for 100 steps and carded at 40 says 40; CAC
    keeps the schedule horizon it planned (it reads the steps); a finished run's command is the run's own."""
    from lac.cli.zoo import reproduce_card
    from lac.config import make_config

    cfg = make_config("lac-s", env="puzzle-3x3-play-singletask-task1-v0", steps=100, seed=1)
    stopped = config_from_command(reproduce_card(cfg, Path("runs/r"), 40))
    assert stopped.steps == 40 and stopped.seed == 1 and stopped.consistency_horizon is None
    assert reproduce_card(cfg, Path("runs/r"), 100) == reproduce_card(cfg, Path("runs/r"), None)
    assert config_from_command(reproduce_card(cfg, Path("runs/r"), 100)).steps == 100
    tuned = dataclasses.replace(cfg, online_steps=50)  # carded in its offline phase: no online steps yet
    assert config_from_command(reproduce_card(tuned, Path("r"), 40)).online_steps == 0
    assert config_from_command(reproduce_card(tuned, Path("r"), 100)).online_steps == 0  # at the switch
    midway = config_from_command(reproduce_card(tuned, Path("r"), 120))  # 20 of its 50 online steps
    assert (midway.steps, midway.online_steps) == (100, 20)
    assert config_from_command(reproduce_card(tuned, Path("r"), 150)).online_steps == 50  # carded after them
    cac = make_config("cac", env="puzzle-3x3-play-singletask-task1-v0", steps=100)
    back = config_from_command(reproduce_card(cac, Path("runs/r"), 40))
    assert back.steps == 40 and back.consistency_horizon == cac.consistency_horizon == 50_000
    unset = config_from_command(reproduce_card(dataclasses.replace(cac, consistency_horizon=None), Path("r"), 40))
    assert unset.steps == 40 and unset.consistency_horizon == 100  # the horizon it planned: its 100 steps


def test_a_card_shows_its_first_episode_and_its_first_success_and_says_when_it_is_a_baseline():
    from lac.cli.zoo import showcase_line, video_episodes

    assert video_episodes([5, 6, 7], [1.0, 0.0, 1.0]) == [5]  # the first one succeeds: it alone
    assert video_episodes([5, 6, 7, 8], [0.0, 0.0, 1.0, 1.0]) == [5, 7]  # it fails: and the first success
    assert video_episodes([5, 6], [0.0, None]) == [5] and video_episodes([], []) == []
    assert showcase_line({"name": "a/b", "success": 0.3}) == "# zoo:a/b (a baseline: 30% success, below 50%)"
    assert showcase_line({"name": "a/b", "success": 0.5}) == "# zoo:a/b"


def test_a_zoo_card_is_reproduced_by_lac_eval_on_its_seeds(exported_runs, tmp_path, monkeypatch, capsys):
    import lac
    from lac.cli.main import main
    from lac.runtime.zoo import ZooError, entries, resolve

    monkeypatch.setenv("LAC_ZOO_DIR", str(tmp_path / "zoo"))
    run_dir = exported_runs["lac-s"]["run_dir"]
    # --name names one entry: with two run directories nothing is written
    assert main(["zoo", "add", str(run_dir), str(run_dir), "--name", "a/b", "--episodes", "1", "--no-video"]) == 2
    assert entries() == []
    assert main(["zoo", "add", str(run_dir), str(run_dir), "--episodes", "1", "--no-video"]) == 2  # one name twice
    assert entries() == []
    assert main(["zoo", "add", str(run_dir), "--episodes", "2", "--seed", "3", "--iters", "50"]) == 0
    (card,) = entries()
    gif = tmp_path / "zoo" / card["name"] / card["video"]  # the card's first episode, linked from card.md
    assert gif.stat().st_size == card["video_bytes"] > 5000
    assert f"]({card['video']})" in (tmp_path / "zoo" / card["name"] / "card.md").read_text()
    assert card["name"] == "puzzle-3x3-task1/tiny" and card["episode_seeds"] == [300_009, 300_010]
    from lac.cli.zoo import video_episodes

    assert card["video_seeds"] == video_episodes(card["episode_seeds"], card["episode_success"])
    assert card["reproduce"].startswith("lac train --preset tiny") and card["bytes"] > 10_000
    import re

    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", card["trained_at_commit"][0])  # the checkout that trained it
    assert re.fullmatch(r"[0-9a-f]{64}", card["dataset_sha256"]) and card["dataset_provenance"]["seed"] == 0
    run_meta = json.loads((run_dir / "metadata.json").read_text())  # the file the run trained on, as it recorded it
    assert (card["dataset_sha256"], card["dataset_provenance"]) == (
        run_meta["dataset_sha256"],
        run_meta["dataset_provenance"],
    )
    assert (tmp_path / "zoo" / card["name"] / "card.md").read_text().startswith(f"# zoo:{card['name']}")
    capsys.readouterr()
    assert main(["zoo", "list"]) == 0
    assert f"zoo:{card['name']}" in capsys.readouterr().out

    policy = lac.load(f"zoo:{card['name']}")  # the base install's loader resolves the name
    obs = np.zeros(policy.observation_space.shape, np.float32)
    assert np.array_equal(policy.act(obs), lac.load(resolve(card["name"])).act(obs))
    with pytest.raises(ZooError, match="no zoo entry"):
        lac.load("zoo:puzzle-3x3-task1/nothing")

    # the card's command, in a fresh process: the same success and return on the same seeds
    out = tmp_path / "eval.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac.cli",
            "eval",
            "--policy",
            f"zoo:{card['name']}",
            "--episodes",
            "2",
            "--seed",
            "3",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, "LAC_ZOO_DIR": str(tmp_path / "zoo")},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["success"] == card["success"] and res["return_mean"] == card["return_mean"]


def test_the_demo_measures_the_zoo_on_its_own_episodes(exported_runs, tmp_path, monkeypatch):
    """The demo's zoo step: every entry for the task on the same seeded episodes, timed at batch 1, a table,
    Figure 1 from those measurements and a video of the deterministic actor; without entries it says so."""
    from lac.cli.demo import zoo_showcase
    from lac.cli.zoo import add_entry

    monkeypatch.setenv("LAC_ZOO_DIR", str(tmp_path / "empty"))
    assert zoo_showcase(tmp_path, episodes=1, seed=5, iters=20) is None
    zoo = tmp_path / "zoo"
    monkeypatch.setenv("LAC_ZOO_DIR", str(zoo))
    for name in ("lac-s", "lac-l"):
        add_entry(exported_runs[name]["run_dir"], zoo, f"puzzle-3x3-task1/{name}-tiny", episodes=1, seed=0, iters=20)
    out = tmp_path / "demo"
    out.mkdir()
    res = zoo_showcase(out, episodes=1, seed=5, iters=20)
    assert [r["name"] for r in res["rows"]] == ["puzzle-3x3-task1/lac-l-tiny", "puzzle-3x3-task1/lac-s-tiny"]
    (shown,) = [r for r in res["rows"] if "video" in r]  # one video: of the best reference entry, its episodes
    assert shown["video_seeds"][0] == 5 * 100_003
    assert all(r["p50_ms"] > 0 and 0 <= r["success"] <= 1 for r in res["rows"])
    assert (out / "figure1.png").stat().st_size > 5000 and (out / "tiny.gif").stat().st_size > 5000
    assert "zoo:puzzle-3x3-task1/lac-s-tiny" in (out / "zoo.md").read_text()
    assert json.loads((out / "zoo.json").read_text())["episodes"] == 1
    import lac
    from lac.core.evaluate import evaluate

    for r in res["rows"]:  # the worker processes' episodes are this process's, outcome for outcome
        here = evaluate(lac.load(f"zoo:{r['name']}", seed=5).act, "puzzle-3x3-singletask-task1-v0", 1, seed=5)
        assert (r["success"], r["return_mean"]) == (here["success"], here["return_mean"])


@pytest.mark.slow
def test_every_shipped_card_is_reproduced_on_its_first_episodes():
    """The zoo the package ships: each card's first episode, replayed twice from fresh processes through the
    base install's loader on the card's seeds, give the same returns both times and the card's outcomes; on the
    platform the card was made on (its ``replay_platform``: the CPU's family and model and its vector extension pick
    ONNX Runtime's and MuJoCo's kernels, and a rounding apart in one action parts a closed-loop episode), the card's
    returns exactly."""
    from lac.runtime.zoo import entries, replay_platform, zoo_dir

    shipped = entries(zoo_dir())
    assert shipped, "the package ships at least one zoo entry"
    here = replay_platform()
    assert here["machine"] and here["cpu"] and here["onnxruntime"] and here["mujoco"]
    env = {k: v for k, v in __import__("os").environ.items() if k != "LAC_ZOO_DIR"}
    code = (
        "import json, sys, lac; from lac.core.evaluate import evaluate; from lac.runtime.zoo import entries, zoo_dir\n"
        "for c in entries(zoo_dir()):\n"
        "    p = lac.load('zoo:' + c['name'], seed=c['eval_seed'])\n"
        "    print(json.dumps(evaluate(p.act, c['env_id'], 1, seed=c['eval_seed'], per_episode=True)))\n"
    )
    replays = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        replays.append([json.loads(line) for line in r.stdout.strip().splitlines()[-len(shipped) :]])
    for card, res, again in zip(shipped, *replays, strict=True):
        assert again["episode_return"] == res["episode_return"], card["name"]  # deterministic on any platform
        assert res["episode_seeds"] == card["episode_seeds"][:1]
        assert res["episode_success"] == card["episode_success"][:1], card["name"]
        if card.get("replay_platform") == here:
            assert res["episode_return"] == card["episode_return"][:1], card["name"]


@pytest.mark.slow
def test_the_readme_closed_loop_example_runs_as_written(tmp_path):
    """The README's closed-loop example, exactly as printed there, in a fresh process with the package's own zoo:
    it makes the environment, loads the zoo's policy, steps to the episode's end and prints the outcome."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    marker = "<!-- closed-loop example: tests/test_zoo.py runs this block -->"
    assert marker in readme, "the README's closed-loop example lost its marker"
    code = re.search(r"```python\n(.*?)```", readme[readme.index(marker) :], re.S).group(1)
    env = {k: v for k, v in __import__("os").environ.items() if k != "LAC_ZOO_DIR"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert re.fullmatch(r"success [01] after \d+ steps", r.stdout.strip().splitlines()[-1]), r.stdout[-500:]


def test_every_shipped_card_md_is_its_card_json_as_the_code_writes_it():
    """card.md is generated from card.json, never edited: each shipped one is what card_markdown writes today."""
    from lac.cli.zoo import card_markdown
    from lac.runtime.zoo import zoo_dir

    cards = sorted(zoo_dir().glob("*/*/card.json"))
    assert cards
    for card in cards:
        expected = card_markdown(json.loads(card.read_text()))
        assert card.with_name("card.md").read_text() == expected, f"regenerate {card.with_name('card.md')}"


def test_a_zoo_add_killed_at_any_moment_leaves_the_old_entry_or_the_new_one_whole(exported_runs, tmp_path):
    """kill -9 of ``lac zoo add`` refreshing an entry from another run: while it writes, the old entry is there as it
    was (its card the card of its artifact); killed while it swaps the entries, the next ``lac zoo add`` puts the new
    one in place whole, and nothing is left aside."""
    import lac
    from lac.cli.main import main
    from lac.runtime.zoo import entries

    zoo = tmp_path / "zoo"
    add = ["zoo", "add", "--name", "puzzle-3x3-task1/mine", "--episodes", "1", "--no-video", "--iters", "20"]
    add += ["--zoo", str(zoo)]
    assert main([*add, str(exported_runs["lac-s"]["run_dir"])]) == 0
    entry = zoo / "puzzle-3x3-task1" / "mine"
    before = {p.name: p.read_bytes() for p in entry.iterdir()}

    def consistent():
        (card,) = entries(zoo)
        artifact = entry / "policy.onnx"
        return card, (card["bytes"], card["parity"]) == (artifact.stat().st_size, lac.load(artifact).metadata["parity"])

    kill_at = str(Path(__file__).with_name("kill_at.py"))
    for where in (("shutil", "copyfile", "1", "policy.onnx"), ("lac.core.atomic", "atomic_write_text", "1", "card")):
        r = subprocess.run(
            [sys.executable, kill_at, *where, *add, str(exported_runs["lac-l"]["run_dir"])],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == -9, r.stderr[-2000:]
        assert {p.name: p.read_bytes() for p in entry.iterdir()} == before, where  # the old entry, untouched
        assert consistent() == (json.loads(before["card.json"]), True)
    r = subprocess.run(
        [sys.executable, kill_at, "os", "rename", "1", ".staging", *add, str(exported_runs["lac-l"]["run_dir"])],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -9, r.stderr[-2000:]
    assert main([*add, str(exported_runs["lac-l"]["run_dir"])]) == 0  # after a kill mid-swap: in place, whole
    card, ok = consistent()
    assert ok and card["bytes"] != len(before["policy.onnx"])  # the lac-l run's entry now
    assert sorted(p.name for p in zoo.iterdir()) == ["puzzle-3x3-task1"]  # no staging or old entry left aside


def test_a_card_carries_three_figures_and_annotate_adds_them_to_an_older_card(exported_runs, tmp_path, capsys):
    """A card's own evaluation, the run's own at the carded step and fresh seeds (from 1000): ``lac zoo add`` writes
    all three; ``lac zoo annotate NAME --run RUN`` adds the last two to a card written before, from the run it was
    carded from (or its harvested copy), and refuses a run that is not that one."""
    import shutil

    from lac.cli.main import main
    from lac.cli.zoo import FRESH_SEED
    from lac.runtime.zoo import entries

    zoo = tmp_path / "zoo"
    run = tmp_path / "run"
    shutil.copytree(exported_runs["lac-s"]["run_dir"], run)
    (run / "eval.jsonl").write_text(json.dumps({"step": 30, "episodes": 2, "success": 0.5, "return_mean": -1}) + "\n")
    args = ["--zoo", str(zoo)]
    assert main(["zoo", "add", str(run), "--name", "p/x", "--episodes", "1", "--no-video", "--iters", "20", *args]) == 0
    (card,) = entries(zoo)
    assert card["run_evaluation"] == {"step": 30, "episodes": 2, "success": 0.5, "source": "run/eval.jsonl"}
    assert card["fresh_evaluation"]["seed"] == FRESH_SEED and card["fresh_evaluation"]["episodes"] == 1
    assert "the run's own evaluation at step 30: 50.0% (2 episodes)" in (zoo / "p" / "x" / "card.md").read_text()
    # an older card, written before the figures existed
    older = {k: v for k, v in card.items() if k not in ("run_evaluation", "fresh_evaluation")}
    (zoo / "p" / "x" / "card.json").write_text(json.dumps(older))
    with pytest.raises(Exception, match="is not the run"):
        from lac.cli.zoo import annotate_entry

        annotate_entry(zoo, "p/x", exported_runs["lac-l"]["run_dir"])
    assert main(["zoo", "annotate", "p/x", "--run", str(run), *args]) == 0
    (again,) = entries(zoo)
    assert again["run_evaluation"] == card["run_evaluation"]
    assert again["fresh_evaluation"] == card["fresh_evaluation"]  # the artifact on the same fresh episodes
    assert main(["zoo", "list", *args]) == 0
    listed = capsys.readouterr().out
    assert "| 50.0% |" in listed and f"(from seed {FRESH_SEED})" in listed and "Three figures per policy" in listed


def test_a_card_of_a_run_that_recorded_no_data_file_says_so_and_names_the_carding_file_apart(tmp_path):
    """A run from before runs recorded their data file: its card's digest is None (not the file that happens to be
    in the data directory when it is carded), and that file is named apart, as the one that was there."""
    from lac.cli.zoo import _dataset_record, card_markdown
    from lac.config import make_config
    from lac.data.loading import dataset_files, provenance_path
    from lac.data.names import parse

    cfg = make_config("tiny", env="puzzle-3x3-play-singletask-task1-v0", data_dir=str(tmp_path))
    train, _ = dataset_files(parse(cfg.env), str(tmp_path))
    train.parent.mkdir(parents=True, exist_ok=True)
    prov = {
        "generated_by": "lac-rl 0.1.0",
        "ogbench_version": "1.2.2",
        "seed": 0,
        "files": {train.name: {"sha256": "ab" * 32}},
    }
    provenance_path(train).write_text(json.dumps(prov))
    recorded = {"dataset_sha256": "cd" * 32, "dataset_provenance": {"seed": 0}}
    assert _dataset_record(cfg, recorded) == recorded  # what the run recorded, as it recorded it
    rec = _dataset_record(cfg, {})
    assert rec["dataset_sha256"] is None and "not recorded" in rec["dataset_provenance"]
    assert rec["dataset_at_carding"]["dataset_sha256"] == "ab" * 32
    line = next(x for x in card_markdown(_card_for_markdown(rec)).splitlines() if x.startswith("- data:"))
    assert line.startswith("- data: not recorded by the run") and "the file here when carded: sha256 `abababab" in line
    own = make_config("tiny", env="puzzle-3x3-play-singletask-task1-v0", dataset=str(tmp_path / "mine.npz"))
    assert _dataset_record(own, {})["dataset_provenance"].startswith("the user's own data")  # its config names it


def _card_for_markdown(data: dict) -> dict:
    """A shipped card with its data record replaced."""
    from lac.runtime.zoo import zoo_dir

    card = json.loads(next(iter(sorted(zoo_dir().glob("*/*/card.json")))).read_text())
    card = {k: v for k, v in card.items() if k not in ("dataset_sha256", "dataset_provenance", "dataset_at_carding")}
    return {**card, **data}
