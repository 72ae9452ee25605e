"""Seeds in one process (lac train --seeds): one vmapped state, one standard run directory per seed."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from lac.config import make_config
from lac.core.errors import UserError
from lac.run.multiseed import parse_seeds, train_seeds
from lac.run.train import restore, train

ENV = "puzzle-3x3-play-singletask-task1-v0"


def test_seeds_are_parsed_as_ranges_and_lists():
    assert parse_seeds("0-3,8") == [0, 1, 2, 3, 8] and parse_seeds("5") == [5]
    for bad in ("", "1,1", "a-b", "-1"):
        with pytest.raises(UserError):
            parse_seeds(bad)


def test_vmapped_seeds_match_their_single_seed_runs_and_each_is_a_standard_run(tmp_path, tiny_data_dir):
    """Each seed of a vmapped run (also at 8 steps per call, bit for bit at this size) matches the same seed
    trained alone within 1e-4 of each array's largest magnitude (XLA gives a vmapped matmul another accumulation
    order than a single one, so not bit for bit; 30 tiny steps measured 3.5e-6) and plays the same evaluation
    episodes; each seed's directory is an ordinary run (it resumes alone, and lac report reads the two as seeds of
    one configuration)."""
    cfg = make_config(
        "tiny",
        env=ENV,
        data_dir=str(tiny_data_dir),
        steps=20,
        eval_every=20,
        eval_episodes=1,
        log_every=10,
        checkpoint_every=10,
        progress=False,
        batch_size=16,
    )
    quiet = {"log": lambda *_: None}
    for s in (0, 1):
        train(dataclasses.replace(cfg, seed=s), run_dir=tmp_path / f"single{s}", **quiet)
    dirs = [tmp_path / f"v{s}" for s in (0, 1)]
    summaries = train_seeds(cfg, [0, 1], dirs, **quiet)
    assert [s["seed"] for s in summaries] == [0, 1] and all(s["steps"] == 20 for s in summaries)
    # 8 steps of every seed per call (where 8 fit): the vmapped seeds of one step per call, bit for bit at this size
    # (not evaluated: the evaluation reads the state and changes none of it)
    k8 = dataclasses.replace(cfg, updates_per_call=8, eval_episodes=0)
    train_seeds(k8, [0, 1], [tmp_path / "k8-0", tmp_path / "k8-1"], **quiet)
    for s in (0, 1):
        _, a, _, _ = restore(tmp_path / f"k8-{s}", make_env=False)
        _, b, _, _ = restore(tmp_path / f"v{s}", make_env=False)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for s in (0, 1):
        _, a, _, _ = restore(tmp_path / f"single{s}", make_env=False)
        _, b, step, _ = restore(dirs[s], make_env=False)
        assert step == 20
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            assert np.max(np.abs(x - y), initial=0.0) <= 1e-4 * (np.max(np.abs(x), initial=0.0) + 1e-6)
        ea, eb = (
            [json.loads(ln) for ln in (d / "eval.jsonl").read_text().splitlines()]
            for d in (tmp_path / f"single{s}", dirs[s])
        )
        assert [(e["step"], e["success"], e["episodes"]) for e in ea] == [
            (e["step"], e["success"], e["episodes"]) for e in eb
        ]
    assert train(run_dir=dirs[1], resume=True, steps=30, **quiet)["steps"] == 30  # a seed resumes on its own
    from lac.report.runs import collect, seed_means

    groups = seed_means(collect([dirs[0], tmp_path / "single1"]))
    assert len(groups) == 1 and groups[0]["seeds"] == [0, 1]
    with pytest.raises(UserError, match="trains offline"):
        train_seeds(
            make_config("tiny", env=ENV, data_dir=str(tiny_data_dir), online_steps=10),
            [0, 1],
            [tmp_path / "x0", tmp_path / "x1"],
            **quiet,
        )
