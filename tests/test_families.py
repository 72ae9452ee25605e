"""Actor families (Table 5): their losses on problems with known answers, and each family end to end."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from lac.algo.actors import cac, fawac, fql, idql
from lac.algo.networks import MLP

MODES = 0.6  # the bimodal action distribution: a = +-0.6 with equal probability (1-D, one state)


def _bimodal(key, n):
    return jnp.where(jax.random.bernoulli(key, 0.5, (n, 1)), MODES, -MODES)


def _fit(loss_of_params, params, steps, lr=3e-3, seed=0):
    opt = optax.adam(lr)
    state = opt.init(params)

    @jax.jit
    def step(params, state, key):
        loss, g = jax.value_and_grad(loss_of_params)(params, key)
        u, state = opt.update(g, state, params)
        return optax.apply_updates(params, u), state, loss

    key = jax.random.PRNGKey(seed)
    for _ in range(steps):
        key, k = jax.random.split(key)
        params, state, _ = step(params, state, k)
    return params


def _modes(samples):
    s = np.asarray(samples).ravel()
    return np.mean(np.abs(s - MODES) < 0.2), np.mean(np.abs(s + MODES) < 0.2)


NET = MLP((64, 64), 1)
OBS = jnp.zeros((256, 1))


def _init_velocity():
    z = jnp.zeros((1, 1))
    return NET.init(jax.random.PRNGKey(0), z, z, z)["params"]


@pytest.mark.slow
def test_flow_matching_fits_a_bimodal_action_distribution():
    def loss(p, key):
        k1, k2 = jax.random.split(key)
        v = lambda o, x, t: NET.apply({"params": p}, o, x, t)  # noqa: E731
        return fql.flow_matching_loss(v, OBS, _bimodal(k1, 256), k2)

    p = _fit(loss, _init_velocity(), 1500)
    v = lambda o, x, t: NET.apply({"params": p}, o, x, t)  # noqa: E731
    x0 = jax.random.normal(jax.random.PRNGKey(9), (2000, 1))
    up, down = _modes(fql.euler_flow(v, jnp.zeros((2000, 1)), x0, 10))
    assert up > 0.3 and down > 0.3, (up, down)  # both modes, not their mean
    assert up + down > 0.8


@pytest.mark.slow
def test_ddpm_fits_a_bimodal_action_distribution():
    steps = 10

    def loss(p, key):
        k1, k2 = jax.random.split(key)
        eps = lambda o, x, t: NET.apply({"params": p}, o, x, t)  # noqa: E731
        return idql.ddpm_loss(eps, OBS, _bimodal(k1, 256), k2, steps)

    p = _fit(loss, _init_velocity(), 2000)
    eps = lambda o, x, t: NET.apply({"params": p}, o, x, t)  # noqa: E731
    noise = jax.random.normal(jax.random.PRNGKey(9), (2000, steps, 1))
    up, down = _modes(idql.ddpm_sample(eps, jnp.zeros((2000, 1)), noise, steps))
    assert up > 0.3 and down > 0.3, (up, down)
    assert up + down > 0.8


def test_vp_schedule_ends_near_pure_noise():
    abar = np.cumprod(1 - idql.vp_schedule(10))
    assert 0 < abar[-1] < 0.01 and np.all(np.diff(abar) < 0)


def _family(name, **kw):
    from lac.algo.actors import make_family
    from lac.config import make_config

    cfg = make_config("tiny", family=name, actor_hidden=(64, 64), **kw)
    return make_family(cfg, 1)


@pytest.mark.slow
def test_fql_one_step_policy_matches_the_flow_policy_when_the_q_term_is_off():
    fam = _family("fql", alpha=10.0)
    params = fam.init(jax.random.PRNGKey(0), OBS[:1])
    zero_q = lambda o, a: jnp.zeros(o.shape[0])  # noqa: E731

    def loss(p, key):
        k1, k2 = jax.random.split(key)
        batch = {"observations": OBS, "actions": _bimodal(k1, 256)}
        return fam.loss(p, batch, q=zero_q, key=k2)[0]

    params = _fit(loss, params, 2000)
    z = jax.random.normal(jax.random.PRNGKey(5), (1000, 1))
    obs = jnp.zeros((1000, 1))
    one = np.asarray(fam.act(params, obs, z))
    flow = np.asarray(fam.flow_actions(params, obs, z))
    # the modes sit at +-0.6: a one-step policy that had not distilled the flow (a mean, or noise) is ~0.6 off;
    # 2000 steps of this small network get within 0.08 (0.052 with the FQL repository's Glorot init, 0.045 with
    # lecun-normal)
    assert np.mean(np.abs(one - flow)) < 0.08, np.mean(np.abs(one - flow))
    up, down = _modes(one)  # the distilled policy keeps both modes: a noise-to-action map, not a mean
    assert up > 0.3 and down > 0.3, (up, down)


@pytest.mark.slow
def test_advantage_weighting_moves_mass_to_the_higher_q_mode():
    fam = _family("fawac", alpha=3.0)
    params = fam.init(jax.random.PRNGKey(0), OBS[:1])

    q = lambda o, a: jnp.where(a[:, 0] > 0, 1.0, -1.0)  # noqa: E731  (a known critic: the + mode is better)

    def loss(p, key):
        k1, k2 = jax.random.split(key)
        return fam.loss(p, {"observations": OBS, "actions": _bimodal(k1, 256)}, q=q, key=k2)[0]

    params = _fit(loss, params, 1500)
    up, down = _modes(fam.act(params, jnp.zeros((2000, 1)), jax.random.normal(jax.random.PRNGKey(3), (2000, 1))))
    assert up > 0.8 and down < 0.1, (up, down)
    w = fawac.awr_weights(jnp.array([-1.0, 0.0, 1.0, 100.0]), 3.0)
    assert np.allclose(w, [np.exp(-3), 1, np.exp(3), fawac.MAX_WEIGHT])
    # AWAC's advantage: Q of the dataset action minus Q of the policy's action, both from the critic given
    a, a_pi = jnp.array([[0.5], [-0.5]]), jnp.array([[-0.2], [-0.2]])
    assert np.allclose(fawac.awac_advantage(q, OBS[:2], a, a_pi), [2.0, 0.0])
    assert not fam.traits.in_sample and fam.traits.actor_sees == "critic before update"  # FQL's critic, FQL's update


@pytest.mark.slow
def test_idql_selection_picks_the_argmax_of_a_known_critic():
    rng = np.random.default_rng(0)
    cand = jnp.asarray(rng.uniform(-1, 1, (8, 16, 2)), jnp.float32)
    scores = jnp.asarray(rng.normal(size=(8, 16)), jnp.float32)
    picked = np.asarray(idql.select_best(cand, scores))
    best = np.argmax(np.asarray(scores), axis=1)
    assert np.array_equal(picked, np.asarray(cand)[np.arange(8), best])
    # Through the family: Q = -(a - 0.3)^2 must pick, per state, the candidate nearest 0.3.
    fam = _family("idql", num_samples=16, diffusion_steps=3)
    params = fam.init(jax.random.PRNGKey(0), OBS[:1])
    obs, noise = jnp.zeros((4, 1)), jax.random.normal(jax.random.PRNGKey(1), (4, 16, 3, 1))
    q = lambda o, a: -jnp.sum((a - 0.3) ** 2, axis=-1)  # noqa: E731
    chosen = np.asarray(fam.act(params, obs, noise, q))
    cands = np.asarray(fam.candidates(params, obs, noise))
    nearest = cands[np.arange(4), np.argmin(np.abs(cands[..., 0] - 0.3), axis=1)]
    assert np.allclose(chosen, nearest)


def test_consistency_function_is_the_identity_at_sigma_min_and_the_schedule_grows_to_n():
    net = lambda o, x, c: jnp.full_like(x, 123.0)  # noqa: E731  (any network: the boundary condition holds)
    x = jnp.linspace(-1, 1, 7)[:, None]
    out = cac.consistency_fn(net, jnp.zeros((7, 1)), x, jnp.float32(cac.SIGMA_MIN))
    assert np.allclose(out, x)
    levels = [int(cac.num_levels(k, 1000, 150)) for k in (0, 1, 500, 999)]
    assert levels[0] == 2 and levels[-1] == 150 and levels == sorted(levels)
    # the ramp restarts every K steps, as CAC's code does with each train() call
    assert [int(cac.num_levels(k, 1000, 150)) for k in (1000, 1500, 1999)] == [2, levels[2], 150]
    sig = [float(cac.karras_sigma(i, 150)) for i in (0, 149)]
    assert np.allclose(sig, [cac.SIGMA_MIN, cac.SIGMA_MAX], rtol=1e-4)


# ---- end to end: train, checkpoint, resume, export, load, act ---------------------------------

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

    from lac.bench import run_latency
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


@pytest.mark.slow
def test_cac_samples_chains_and_its_critic_draws_among_them_by_softmax():
    fam = _family("cac", num_samples=8, consistency_sample_steps=2)
    params = fam.init(jax.random.PRNGKey(0), OBS[:1])
    obs = jnp.zeros((3, 1))
    noise = jax.random.normal(jax.random.PRNGKey(1), (3, 8, 4, 1))  # 2 chain rows + 2 rows for the draw (A = 1)
    assert fam.noise_shape() == (8, 4, 1) and fam.traits.ranks_at_inference and fam.traits.steps_at_inference == 2
    q = lambda o, a: -jnp.sum((a - 0.2) ** 2, axis=-1)  # noqa: E731
    chosen = np.asarray(fam.act(params, obs, noise, q))
    chains = np.asarray(fam.chain(params, obs[:, None, :] + jnp.zeros((8, 1)), noise[..., :2, :]))
    e = 0.5 * np.asarray(noise[..., 2, 0] ** 2 + noise[..., 3, 0] ** 2)
    race = -((chains[..., 0] - 0.2) ** 2) - np.log(e)
    assert np.allclose(chosen, chains[np.arange(3), np.argmax(race, axis=1)])
    # the race picks candidate i with probability softmax(Q)_i
    qs = jnp.array([0.0, 1.0, 2.0])
    z = jax.random.normal(jax.random.PRNGKey(4), (200_000, 3, 2))
    picks = np.bincount(np.asarray(jnp.argmax(cac.race_scores(qs, z), axis=-1)), minlength=3) / 200_000
    assert np.allclose(picks, np.asarray(jax.nn.softmax(qs)), atol=0.005), picks
    one = _family("cac", num_samples=1, consistency_sample_steps=1)
    z = jax.random.normal(jax.random.PRNGKey(2), (3, 1, 1))
    direct = cac.consistency_fn(one._f(params), obs, cac.SIGMA_MAX * z[:, 0], jnp.float32(cac.SIGMA_MAX))
    assert one.noise_shape() == (1, 1) and not one.traits.ranks_at_inference
    assert np.allclose(one.act(params, obs, z), np.clip(direct, -1, 1))


def test_cac_backs_up_the_max_per_critic_then_the_min_and_moves_its_ema_on_schedule():
    fam = _family("cac", num_samples=4)
    # two critics over 10 actions: member 0 peaks at 5, member 1 at 3; max each, then the min -> 3
    table = jnp.stack([jnp.arange(10.0).at[7].set(5.0) % 6, jnp.full(10, 1.0).at[2].set(3.0)])

    def q_members(o, a, agg):
        assert agg == "members"
        return jnp.tile(table, (1, o.shape[0] // 10))

    batch = {"next_observations": jnp.zeros((2, 1))}
    params = fam.init(jax.random.PRNGKey(0), OBS[:1])
    assert np.allclose(fam.bootstrap(q_members, params, params, batch, jax.random.PRNGKey(0)), [3.0, 3.0])
    t, o = {"w": jnp.zeros(2)}, {"w": jnp.ones(2)}
    assert np.array_equal(fam.update_actor_target(jnp.int32(995), t, o, 0.005)["w"], [0, 0])  # before step 1000
    assert np.array_equal(fam.update_actor_target(jnp.int32(1001), t, o, 0.005)["w"], [0, 0])  # not a 5th step
    assert np.allclose(fam.update_actor_target(jnp.int32(1005), t, o, 0.005)["w"], [0.005, 0.005])
    assert int(cac.num_levels(50_000, 50_000, 150)) == 2 and int(cac.num_levels(49_999, 50_000, 150)) == 150


@pytest.mark.slow
def test_cacs_q_term_takes_a_random_critic_over_the_others_scale_and_its_critic_loss_sums_the_two():
    """CAC's code: q_loss = -Q_i.mean() / |Q_j|.mean().detach() with i drawn at random each step, and the
    critic loss F.mse(Q_1, y) + F.mse(Q_2, y) before the gradient clip."""
    from lac.algo.agent import LAC, scaled_loss
    from lac.config import make_config

    qs = jnp.array([[1.0, 3.0], [-4.0, -8.0]])  # critic 0: mean 2; critic 1: mean -6, mean |Q| 6
    seen = {round(float(cac.normalised_q(qs, jax.random.PRNGKey(k))), 4) for k in range(40)}
    assert seen == {round(2.0 / 6.0, 4), -3.0}  # both draws occur, each normalised by the other critic
    one = jnp.array([[-2.0, -4.0]])
    assert np.isclose(float(cac.normalised_q(one, jax.random.PRNGKey(0))), -1.0)  # one critic (cac+lac): i = j

    cfg = make_config("cac", env="puzzle-3x3-play-singletask-task1-v0")
    agent = LAC(cfg, 3, 2, -100.0, 0.0)
    assert agent.family.traits.critic_members == "summed" and agent.family.traits.actor_q_agg == "members"
    assert agent.family.describe()["critic_members"] == "summed"
    assert LAC(make_config("fql", env=cfg.env), 3, 2, -100.0, 0.0).family.traits.critic_members == "averaged"
    state = agent.init(0)
    obs, act, y = jnp.ones((4, 3)), jnp.zeros((4, 2)), jnp.full(4, -5.0)
    mean_loss, _ = agent.critic_side.loss(state.critic_params, obs, act, y)
    qm = agent.critic_side.q(state.critic_params, obs, act, "members")
    summed = sum(jnp.mean((qm[e] - y) ** 2) for e in range(2))
    loss, info = scaled_loss(agent.critic_side.loss, cfg.critic_ensemble)(state.critic_params, obs, act, y)
    assert np.isclose(loss, summed, rtol=1e-6) and np.isclose(loss, 2 * mean_loss) and info["critic_loss"] == loss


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


def test_the_own_critic_presets_take_the_fql_papers_values_and_the_lac_ones_table_6s():
    from lac.config import ConfigError, make_config

    p3 = "puzzle-3x3-play-singletask-task1-v0"
    for fam in ("fql", "fawac", "idql", "cac", "rebrac"):
        own, lac_ = make_config(fam, env=p3), make_config(f"{fam}+lac", env=p3)
        assert (own.gamma, lac_.gamma) == (0.99, 0.995), fam  # the FQL paper's protocol vs Table 6
        assert own.alpha == lac_.alpha and own.family == lac_.family  # the actor's objective is the family's
        assert make_config(fam, env=p3, gamma=0.995).gamma == 0.995  # the controlled variant: --gamma
    assert make_config("td3bc", env=p3).gamma == 0.995  # the paper re-ran TD3+BC under its own setup
    hm = "humanoidmaze-medium-navigate-singletask-v0"
    assert make_config("fql", env=hm).gamma == 0.995 and make_config("fql", env=hm).alpha == 30.0
    assert make_config("fql", env="antmaze-giant-navigate-singletask-v0").gamma == 0.995
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0").gamma == 0.99
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0").q_agg == "min"  # FQL's README
    assert make_config("fql+lac", env="antmaze-large-navigate-singletask-v0").q_agg == "mean"
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0", q_agg="mean").q_agg == "mean"
    assert make_config("fawac", env=p3).alpha == 0.3 and make_config("fawac", env=hm).alpha == 3.0
    assert make_config("fawac", env="cube-single-play-singletask-v0").alpha == 1.0
    assert make_config("cac", env=p3).alpha == 0.01 and make_config("cac", env=hm).alpha == 0.03
    assert (make_config("rebrac", env=p3).alpha, make_config("rebrac", env=p3).alpha_critic) == (0.3, 0.01)
    assert make_config("rebrac", env=hm).alpha_critic == 0.01
    assert make_config("idql", env=p3).expectile == 0.9 and make_config("idql", env=hm).expectile == 0.7
    assert make_config("lac-s", env=p3).alpha_critic is None
    cac_cfg, idql_cfg = make_config("cac", env=p3), make_config("idql", env=p3)
    assert (cac_cfg.critic, cac_cfg.critic_init, cac_cfg.grad_clip) == ("mlp_mish", "torch", 5.0)
    assert cac_cfg.consistency_horizon == 50_000 and cac_cfg.actor_hidden == (256, 256, 256)
    assert make_config("cac+lac", env=p3).grad_clip == 5.0 and make_config("cac+lac", env=p3).critic == "resmlp"
    assert (idql_cfg.diffusion_steps, idql_cfg.num_samples, idql_cfg.critic_init) == (5, 32, "glorot")
    assert idql_cfg.critic_width == 256 and make_config("idql", env=hm).critic_width == 512
    assert make_config("idql+lac", env=hm).critic_width == 256  # the LAC critic stays LAC's
    # the clip reaches the optimiser: a gradient of norm 1e6 moves SGD exactly as the same direction at norm 5
    from lac.algo.actors import clipped

    opt = clipped(cac_cfg, __import__("optax").sgd(1.0))
    g = {"w": jnp.array([6e5, 8e5])}
    step, _ = opt.update(g, opt.init(g))
    assert np.allclose(step["w"], [-3.0, -4.0])
    with pytest.raises(ConfigError, match="--alpha"):  # no published value: the user gives one
        make_config("cac", env="cube-triple-play-singletask-v0")
    with pytest.raises(ConfigError, match="--alpha-critic"):  # Table 6 has no ReBRAC value for cube-triple
        make_config("rebrac", env="cube-triple-play-singletask-v0", alpha=1.0)


# The FQL paper's per-environment values (arXiv 2502.02538, Appendix E, Table 6), each family on each OGBench
# environment of the paper; FQL's alpha agrees with the FQL repository's README. ReBRAC: (alpha_1, alpha_2).
_T6_ENVS = ("antmaze-large", "antmaze-giant", "humanoidmaze-medium", "humanoidmaze-large", "cube-single",
            "cube-double", "scene", "puzzle-3x3", "puzzle-4x4")  # fmt: skip
_T6_VALUES = {
    "fql": (10, 10, 30, 30, 300, 300, 300, 1000, 1000),
    "fawac": (3, 3, 3, 3, 1, 0.3, 0.3, 0.3, 0.3),
    "cac": (1, 1, 0.03, 1, 0.003, 0.3, 0.3, 0.01, 0.01),
    "rebrac": (
        (0.003, 0.01),
        (0.003, 0.01),
        (0.01, 0.01),
        (0.01, 0.01),
        (1, 0),
        (0.1, 0),
        (0.1, 0.01),
        (0.3, 0.01),
        (0.3, 0.01),
    ),
}
TABLE6 = {(fam, env): v for fam, values in _T6_VALUES.items() for env, v in zip(_T6_ENVS, values)}


@pytest.mark.parametrize(("family", "env"), sorted(TABLE6))
def test_each_environment_takes_the_fql_papers_table_6_value(family, env):
    from lac.config import make_config

    kind = "navigate" if "maze" in env else "play"
    cfg = make_config(family, env=f"{env}-{kind}-singletask-task1-v0")
    want = TABLE6[(family, env)]
    assert ((cfg.alpha, cfg.alpha_critic) if family == "rebrac" else cfg.alpha) == want
    # the FQL paper's discount: 0.99, 0.995 on humanoidmaze and antmaze-giant
    assert cfg.gamma == (0.995 if env.startswith(("humanoidmaze", "antmaze-giant")) else 0.99)
    if family == "idql":
        assert cfg.num_samples == 32


def test_idql_ranks_32_candidates_on_every_ogbench_environment():
    from lac.config import make_config

    for env in _T6_ENVS:
        kind = "navigate" if "maze" in env else "play"
        assert make_config("idql", env=f"{env}-{kind}-singletask-task1-v0").num_samples == 32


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

    from lac import bench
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


def test_every_family_has_one_loss_interface_and_its_traits_in_one_record():
    """One family interface: ``loss(params, batch, inputs)`` with the fixed `LossInputs`; every answer the update
    branches on is a field of the family's frozen `Traits` (no loose class attributes), and the table in
    docs/families.md is generated from them."""
    import ast
    import dataclasses
    import inspect
    import textwrap
    from pathlib import Path

    from lac.algo.actors import FAMILY_CLASSES, make_family
    from lac.algo.actors.base import Family, Traits
    from lac.cli.reference import families_table
    from lac.config import FAMILIES, make_config

    assert set(FAMILY_CLASSES) == set(FAMILIES)
    fields = {f.name for f in dataclasses.fields(Traits)}
    for name in FAMILIES:
        preset = {"deterministic": "lac-s"}.get(name, name)
        fam = make_family(make_config(preset, env="puzzle-3x3-play-singletask-task1-v0"), 5)
        assert type(fam).loss is not Family.loss, name
        fn = ast.parse(textwrap.dedent(inspect.getsource(type(fam).loss))).body[0]
        assert [a.arg for a in fn.args.args] == ["self", "params", "batch", "inputs"], name
        assert isinstance(fam.traits, Traits), name
        with pytest.raises(dataclasses.FrozenInstanceError):
            fam.traits.actor_every = 3  # type: ignore[misc]
        loose = {k for c in type(fam).__mro__ for k in vars(c) if k in fields or k in ("in_sample", "joint_update")}
        assert not loose, f"{name}: {loose} outside its Traits"
    doc = (Path(__file__).resolve().parents[1] / "docs" / "families.md").read_text()
    assert families_table() in doc, "regenerate the table: python -m lac.cli.reference --families (docs/families.md)"
