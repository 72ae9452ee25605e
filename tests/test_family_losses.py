"""Actor families (Table 5): their losses, samplers and schedules on problems with known answers, and the one
family interface."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from lac.algo.actors import cac, fawac, fql, idql
from lac.algo.actors.base import LossInputs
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
        return fam.loss(p, batch, LossInputs(q=zero_q, key=k2, target_params=None, step=0))[0]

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
        batch = {"observations": OBS, "actions": _bimodal(k1, 256)}
        return fam.loss(p, batch, LossInputs(q=q, key=k2, target_params=None, step=0))[0]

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
