"""Actor families (Table 5) end to end on tiny data: each trains, resumes bit for bit, exports within its gate and
acts reproducibly on every backend."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

FAMILY_RUN = dict(
    actor_hidden=(32, 32),
    num_samples=4,
    diffusion_steps=3,
    batch_size=32,
    eval_episodes=0,
    log_every=10,
    checkpoint_every=10,
    progress=False,
    env="puzzle-3x3-play-singletask-task1-v0",
)


RESUMED = ("fql", "fawac", "idql", "cac")  # every family: interrupted at 10 steps, resumed to 20


# IDQL and CAC put their critic in the graph: here their own critics' shape, a twin MLP with the min.
TWIN_MLP = dict(
    critic="mlp", critic_width=32, critic_depth=2, critic_loss="mse", n_step=1, critic_ensemble=2, q_agg="min"
)


@pytest.fixture(scope="module")
def family_runs(tiny_data_dir, tmp_path_factory):
    from lac.config import make_config
    from lac.run.train import train

    root = tmp_path_factory.mktemp("family-runs")
    out = {}
    for fam in ("fql", "fawac", "idql", "cac"):
        # FQL: 3 steps to distil; CAC: the schedule's horizon is the full run's for the interrupted one too
        extra = {"fql": {"flow_steps": 3}, "idql": TWIN_MLP, "cac": {**TWIN_MLP, "consistency_horizon": 20}}.get(
            fam, {}
        )
        cfg = make_config("tiny", family=fam, data_dir=str(tiny_data_dir), steps=20, **FAMILY_RUN, **extra)
        straight, split = root / f"{fam}-straight", root / f"{fam}-split"
        train(cfg, run_dir=straight, log=lambda *_: None)
        if fam in RESUMED:
            train(cfg, run_dir=split, steps=10, log=lambda *_: None)
            train(run_dir=split, resume=True, steps=20, log=lambda *_: None)
        out[fam] = (straight, split)
    return out


@pytest.mark.parametrize("fam", ["fql", "fawac", "idql", "cac"])
def test_family_trains_resumes_bit_exactly_exports_and_acts_reproducibly(family_runs, fam):
    import lac
    from lac.export.artifact import export_policy
    from lac.run.train import restore

    straight, split = family_runs[fam]
    run, state, step, _ = restore(straight, make_env=False)
    assert step == 20
    if fam in RESUMED:
        _, state2, step2, _ = restore(split, make_env=False)
        assert step2 == 20
        for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(state2)):
            assert np.array_equal(np.asarray(a), np.asarray(b))
    meta = json.loads((straight / "metadata.json").read_text())
    assert meta["family"]["name"] == fam and meta["family"]["noise_shape"]
    assert meta["family"]["in_sample_value"] == (fam == "idql")  # FAWAC bootstraps from its own policy (FQL's)
    assert ("value" in meta["critic"]) == (fam == "idql")  # the critic side's choices are recorded
    assert meta["family"]["actor_sees"].startswith("the critic before" if fam in ("fql", "fawac") else "the just")
    if fam in ("idql", "cac"):  # the metadata names the critic the artifact really ranks with
        assert "target critic" in meta["family"]["choices"] and "online" not in meta["family"]["choices"]

    path, desc = export_policy(straight, "onnx")
    gain = run.agent.family.traits.rounding_gain  # IDQL's sampler amplifies rounding by 1/sqrt(abar_T); the others: 1
    assert (gain > 2) == (fam == "idql") and desc["parity"]["tolerance"] == pytest.approx(1e-5 * gain)
    assert desc["family"] == fam and desc["parity"]["max_abs"] <= desc["parity"]["tolerance"]
    assert desc["noise"]["shape"] == list(run.agent.family.noise_shape())
    assert desc["critic_in_graph"] == (fam in ("idql", "cac"))  # both rank candidates with the critic
    obs = np.asarray(run.train_data.observations[:5], np.float32)
    policy = lac.load(path, seed=7)
    assert policy.stochastic
    first = [policy.act(o) for o in obs]
    again = lac.load(path, seed=7)
    assert all(np.array_equal(again.act(o), a) for o, a in zip(obs, first))
    other = lac.load(path, seed=8)
    assert not all(np.allclose(other.act(o), a) for o, a in zip(obs, first))
    # The runtime draws noise exactly as training's evaluation does: same seed, same actions.
    host = run.agent.host_policy()(state, 7)
    assert np.allclose(np.stack([host(o) for o in obs]), np.stack(first), atol=1e-5)
    batch = lac.load(path, seed=3).act(obs)
    assert batch.shape == (5, run.agent.act_dim) and np.all(np.abs(batch) <= 1)


def test_a_cac_run_keeps_its_noise_schedule_when_extended(tiny_data_dir, tmp_path):
    """CAC's 2 -> N schedule spans the steps first planned; --resume --steps N does not stretch it."""
    from lac.config import make_config
    from lac.run.errors import RunDirError
    from lac.run.train import train

    cfg = make_config(
        "tiny",
        family="cac",
        data_dir=str(tiny_data_dir),
        steps=4,
        **{**FAMILY_RUN, "checkpoint_every": 2, "log_every": 2},
        **TWIN_MLP,
    )
    train(cfg, run_dir=tmp_path / "r", log=lambda *_: None)
    assert json.loads((tmp_path / "r" / "config.json").read_text())["consistency_horizon"] == 4
    with pytest.raises(RunDirError, match=r"\['lr'\] cannot change"):  # what a run learns stays
        train(run_dir=tmp_path / "r", resume=True, steps=6, settings={"lr": 1.0}, log=lambda *_: None)
    train(run_dir=tmp_path / "r", resume=True, steps=6, settings={"eval_every": 3}, log=lambda *_: None)
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["steps"] == 6 and saved["consistency_horizon"] == 4 and saved["eval_every"] == 3


def _onnx(run_dir):
    """The run's ONNX artifact: the one an earlier test exported (and checked), else a new export."""
    from lac.export.artifact import export_policy

    path = run_dir / "policy.onnx"
    return path if path.exists() else export_policy(run_dir, "onnx")[0]


@pytest.mark.parametrize("fam", ["fql", "idql", "cac"])  # one pass; time inputs and candidates
def test_a_generative_artifact_runs_on_litert_with_the_same_noise_contract(family_runs, fam):
    import lac
    from lac.export.artifact import export_policy

    straight, _ = family_runs[fam]
    onnx_path = _onnx(straight)
    tfl_path, desc = export_policy(straight, "tflite")
    assert desc["parity"]["max_abs"] <= 1e-4
    obs = np.zeros((3, 55), np.float32) + 0.1
    a = lac.load(onnx_path, seed=1)
    b = lac.load(tfl_path, seed=1)
    assert b.stochastic and b.backend == "litert"
    assert np.allclose([a.act(o) for o in obs], [b.act(o) for o in obs], atol=1e-4)
    assert np.allclose(a.act(obs), b.act(obs), atol=1e-4)


def test_the_harness_times_a_ten_step_family_and_its_one_step_sibling_as_trained(family_runs):
    import collections

    import onnx

    from lac.latency_bench import run_latency
    from lac.runtime.latency import Protocol

    paths = [_onnx(family_runs[f][0]) for f in ("fql", "fawac")]
    doc = run_latency(paths, baselines="none", protocol=Protocol(warmup=20, iters=300), progress=False)
    rows = {r["method"]: r for r in doc["results"] if "artifact" in r}
    fql_row = next(r for r in rows.values() if r["family"] == "fql")
    fawac_row = next(r for r in rows.values() if r["family"] == "fawac")
    assert "1 step" in fql_row["actor"] and "10 steps" in fawac_row["actor"]
    assert fawac_row["p50_ms"] > 0 and fql_row["p50_ms"] > 0
    # the ten-step actor is ten passes of its network in the graph the harness timed (its wall time is the
    # harness's figure, not a unit test's: shared machines are noisy)
    gemms = [collections.Counter(n.op_type for n in onnx.load(str(p)).graph.node)["Gemm"] for p in paths]
    assert gemms[1] == 10 * gemms[0], gemms
    # A trained family replaces its untrained reference graph.
    assert not any(r["source"].startswith("reference") and r["method"] in ("FQL", "FAWAC") for r in doc["results"])


@pytest.mark.parametrize("fam", ["idql", "cac"])
def test_a_ranking_familys_gate_compares_its_candidates_and_scores_when_actions_differ(family_runs, fam):
    """``scored_policy`` binds the critic the deployed graph ranks with (its best candidate is the policy's
    action), and a gate that the actions fail (here a tolerance float arithmetic rarely meets) checks the
    exported candidates and scores themselves."""
    import re

    from lac.algo.actors.idql import select_best
    from lac.export.artifact import ParityError, export_policy
    from lac.export.gate import ExportOptions
    from lac.run.train import restore

    straight, _ = family_runs[fam]
    run, state, _, _ = restore(straight, make_env=False)
    obs = jnp.asarray(run.train_data.observations[:6], jnp.float32)
    noise = jax.random.normal(jax.random.PRNGKey(0), (6, *run.agent.family.noise_shape()))
    assert np.array_equal(
        np.asarray(select_best(*run.agent.scored_policy(state)(obs, noise))),
        np.asarray(run.agent.policy(state)(obs, noise)),
    )
    with pytest.raises(ParityError, match="candidates max") as err:
        export_policy(
            straight, "onnx", out=straight / "strict.onnx", options=ExportOptions(tolerance=1e-12, parity_n=64)
        )
    cand = float(re.search(r"candidates max ([0-9.e+-]+)", str(err.value)).group(1))
    # within the default gate's tolerance (1e-5, times the family's rounding gain: 12.2 for IDQL's 5 DDPM steps;
    # AVX-512 and AVX2 kernels round differently, 1.6e-5 against under 1e-5 for IDQL's candidates)
    from lac.export.parity import TOLERANCE

    assert cand <= TOLERANCE["onnx"] * run.agent.family.traits.rounding_gain and not (straight / "strict.onnx").exists()


def test_rebrac_smooths_and_penalises_its_target_and_delays_its_actor(tiny_data_dir, tmp_path):
    import lac
    from lac.algo.actors import rebrac
    from lac.config import make_config
    from lac.export.artifact import export_policy
    from lac.run.train import restore, train

    near_edge = np.asarray(rebrac.smoothed_target_action(jnp.full((4096, 2), 0.9), jax.random.PRNGKey(0)))
    assert near_edge.max() == 1.0 and near_edge.min() >= 0.4 - 1e-6  # noise clipped at 0.5, then the box
    centred = np.asarray(rebrac.smoothed_target_action(jnp.zeros((4096, 2)), jax.random.PRNGKey(1)))
    assert abs(np.std(centred) - 0.2) < 0.01 and np.abs(centred).max() <= 0.5
    q = rebrac.penalised_next_q(jnp.array([1.0, 1.0]), jnp.array([[0.5, 0.5], [0.0, 0.0]]), jnp.zeros((2, 2)), 2.0)
    assert np.allclose(q, [0.0, 1.0])

    cfg = make_config(
        "rebrac",
        data_dir=str(tiny_data_dir),
        steps=4,
        **{**FAMILY_RUN, "checkpoint_every": 1},
        critic_width=32,
        critic_depth=2,
    )
    assert cfg.gamma == 0.99 and cfg.alpha_critic == 0.01 and cfg.q_agg == "min"
    run_dir = tmp_path / "rebrac"
    train(cfg, run_dir=run_dir, log=lambda *_: None)
    ckpt = run_dir / "checkpoints"
    s2, s3, s4 = (restore(run_dir, ckpt / f"ckpt_{k:09d}.msgpack", make_env=False)[1] for k in (2, 3, 4))

    def moved(a, b, part):
        return not all(np.array_equal(x, y) for x, y in zip(*(jax.tree_util.tree_leaves(part(s)) for s in (a, b))))

    # step 3 is not the actor's: its targets stay, its parameters still move (Adam's momentum); step 4 is
    for part in (lambda s: s.actor_target, lambda s: s.critic_target):
        assert not moved(s2, s3, part) and moved(s3, s4, part)
    assert moved(s2, s3, lambda s: s.actor_params) and moved(s2, s3, lambda s: s.critic_params)
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["family"]["name"] == "rebrac" and meta["family"]["actor_every"] == 2
    assert meta["family"]["noise_shape"] == [] and meta["family"]["data_action_clip"] == 1 - 1e-5
    path, desc = export_policy(run_dir, "onnx")
    assert desc["family"] == "rebrac" and desc["parity"]["max_abs"] <= 1e-5
    obs = np.asarray(restore(run_dir, make_env=False)[0].train_data.observations[:3], np.float32)
    policy = lac.load(path)
    assert not policy.stochastic and np.array_equal(policy.act(obs), lac.load(path).act(obs))

    # rebrac+lac: ReBRAC's actor and target penalty on LAC's critic (categorical, n-step, Table 6's gamma)
    cfg = make_config("rebrac+lac", data_dir=str(tiny_data_dir), steps=2, **FAMILY_RUN, critic_width=32, critic_depth=2)
    assert (cfg.critic, cfg.critic_loss, cfg.gamma, cfg.alpha_critic) == ("resmlp", "categorical", 0.995, 0.01)
    run_dir = tmp_path / "rebrac+lac"
    train(cfg, run_dir=run_dir, log=lambda *_: None)
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["family"]["name"] == "rebrac" and meta["critic"]["loss"] == "categorical"
    path, desc = export_policy(run_dir, "onnx")
    assert desc["parity"]["max_abs"] <= 1e-5 and lac.load(path).act(obs).shape == (3, policy.action_space.shape[0])


def test_a_trained_cac_run_also_exports_and_evaluates_its_one_pass_inference(family_runs):
    import lac
    from lac.export.artifact import export_policy
    from lac.run.errors import RunDirError
    from lac.run.train import restore

    straight, _ = family_runs["cac"]
    one = {"num_samples": 1, "consistency_sample_steps": 1}
    path, desc = export_policy(straight, "onnx", inference=one)
    assert path.name == "policy.consistency_sample_steps-1.num_samples-1.onnx" and desc["inference"] == one
    assert desc["noise"]["shape"] == [1, 5] and not desc["critic_in_graph"] and desc["steps_at_inference"] == 1
    assert desc["parity"]["max_abs"] <= desc["parity"]["tolerance"]
    run, state, _, _ = restore(straight, make_env=False, inference=one)
    obs = np.asarray(run.train_data.observations[:4], np.float32)
    host = run.agent.host_policy()(state, 3)
    policy = lac.load(path, seed=3)
    assert np.allclose(np.stack([host(o) for o in obs]), np.stack([policy.act(o) for o in obs]), atol=1e-5)
    with pytest.raises(RunDirError, match="may change at inference"):
        restore(straight, make_env=False, inference={"lr": 1.0})


def test_the_one_pass_artifact_is_plotted_with_its_own_evaluation_not_its_runs(family_runs, tmp_path):
    """Figure 1 with CAC's two inferences: the run's artifact takes the run's score, the one-pass artifact only
    the success `lac eval --policy` measured of it; without that it has no score, and the plot says how to get one."""
    import shutil

    from lac import latency_bench as bench
    from lac.cli.main import main
    from lac.export.artifact import export_policy

    run = tmp_path / "cac"
    shutil.copytree(family_runs["cac"][0], run)
    (run / "summary.json").write_text(json.dumps({"steps": 20, "score": 0.9}))
    chains, _ = export_policy(run, "onnx")
    one, _ = export_policy(run, "onnx", inference={"num_samples": 1, "consistency_sample_steps": 1})
    assert bench.run_score(chains)["score"] == pytest.approx(90.0)
    assert bench.run_score(one) == {}  # not the run's 90%: the run was never evaluated acting this way
    doc = {"results": [{"method": "CAC (one pass)", "artifact": "onnx", "source": str(one)}]}
    said = []
    bench.refresh_scores(doc, log=said.append)
    own = bench.artifact_eval_path(one)
    assert "score" not in doc["results"][0] and f"--json {own}" in said[0]
    env = "puzzle-3x3-singletask-task1-v0"
    assert main(["eval", "--policy", str(one), "--env", env, "--episodes", "1", "--json", str(own)]) == 0
    measured = json.loads(own.read_text())
    score = bench.run_score(one)
    assert score["score"] == pytest.approx(100.0 * measured["success"]) and score["score_step"] == 20
    assert "own evaluation (1 episode," in score["score_from"]
    assert bench.run_score(chains)["score"] == pytest.approx(90.0)  # the run's artifact is unchanged
