"""Each family's update step (Algorithm 1, lines 3-9) on synthetic batches, without OGBench: what moves, what stays
and by how much, as the family's Traits say. Every preset, with its own critic and on the LAC critic."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lac.algo.agent import LAC
from lac.algo.losses import polyak
from lac.config import make_config
from lac.data.dataset import random_batch
from lac.presets import PRESETS

OBS, ACT, B = 6, 2, 16
# each family with its own critic in the fast tier; on the LAC critic (compiled through its deeper network) in the
# slow one
FAMILY_PRESETS = [
    p if "lac" not in p else pytest.param(p, marks=pytest.mark.slow) for p in PRESETS if p not in ("tiny", "lac-l")
]
SMALL = dict(
    env="puzzle-3x3-play-singletask-task1-v0",
    critic_width=32,
    critic_blocks=1,
    critic_sublayers=2,
    critic_depth=2,
    actor_hidden=(32, 32),
    num_atoms=11,
    batch_size=B,
    flow_steps=3,
    diffusion_steps=3,
    num_samples=4,
)


def synthetic_batch(seed: int, next_actions: bool) -> dict:
    """A batch of the n-step sampler's keys and shapes, drawn at random."""
    return random_batch(np.random.default_rng(seed), B, OBS, ACT, next_actions=next_actions)


def leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def moved(a, b) -> bool:
    return any(not np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b)))


def agent_of(preset: str) -> LAC:
    return LAC(make_config(preset, **SMALL), OBS, ACT, -10.0, 0.0)


@pytest.mark.parametrize("preset", FAMILY_PRESETS)
def test_one_update_moves_what_the_familys_traits_say_and_its_targets_by_polyak(preset):
    agent = agent_of(preset)
    traits, tau = agent.family.traits, agent.cfg.tau
    s0 = agent.init(0)
    update = jax.jit(agent.update)
    s1, info = update(s0, synthetic_batch(0, traits.needs_next_actions))
    assert int(s1.step) == 1 and int(s1.first_bad_step) == -1
    assert np.isfinite(float(info["critic_loss"])) and np.isfinite(float(info["actor_loss"]))
    assert moved(s0.critic_params, s1.critic_params) and moved(s0.rng, s1.rng)
    if traits.in_sample:  # IQL's V moves; the others carry none
        assert moved(s0.value_params, s1.value_params)
    else:
        assert not leaves(s1.value_params)
    if traits.actor_every == 1:  # line 9 on every step: both targets by Polyak at their rates
        for new, expect in zip(leaves(s1.critic_target), leaves(polyak(s0.critic_target, s1.critic_params, tau))):
            np.testing.assert_allclose(new, expect, rtol=1e-6, atol=1e-7)
        assert moved(s0.actor_params, s1.actor_params)
        if agent.family.name != "cac":  # (CAC's EMA teacher waits for its own schedule)
            actor_tau = traits.actor_tau or tau
            want = polyak(s0.actor_target, s1.actor_params, actor_tau)
            for new, expect in zip(leaves(s1.actor_target), leaves(want)):
                np.testing.assert_allclose(new, expect, rtol=1e-6, atol=1e-7)
    else:  # a delayed actor: off its turn neither it nor the targets move, on its turn all do
        assert not moved(s0.actor_params, s1.actor_params) and not moved(s0.critic_target, s1.critic_target)
        s2, _ = update(s1, synthetic_batch(1, traits.needs_next_actions))
        assert moved(s1.actor_params, s2.actor_params) and moved(s1.critic_target, s2.critic_target)


@pytest.mark.parametrize("preset", ["td3bc", "fql", "idql"])
def test_the_update_is_a_pure_function_of_state_and_batch(preset):
    """Same state and batch, same next state leaf for leaf; another batch, another state."""
    agent = agent_of(preset)
    s0, nxt = agent.init(3), agent.family.traits.needs_next_actions
    a, _ = jax.jit(agent.update)(s0, synthetic_batch(0, nxt))
    b, _ = jax.jit(agent.update)(s0, synthetic_batch(0, nxt))
    c, _ = jax.jit(agent.update)(s0, synthetic_batch(1, nxt))
    assert not moved(a, b) and moved(a.critic_params, c.critic_params)


@pytest.mark.parametrize("preset", ["fql", "rebrac", "td3bc"])
def test_the_actor_sees_the_critic_its_traits_name(preset, monkeypatch):
    """``actor_sees``: the Q the actor's loss reads is the critic before this step's update (FQL's, ReBRAC's joint
    loss) or the just-updated one (Algorithm 1, line 8): the loss's Q equals that critic's at the loss's inputs."""
    agent = agent_of(preset)
    s0 = agent.init(0)
    batch = synthetic_batch(0, agent.family.traits.needs_next_actions)
    seen = {}
    real_q = LAC.q_value

    def spy(self, params, obs, actions, agg="mean"):
        if agg == self.family.traits.actor_q_agg:  # (the last such call of the step is the actor's)
            seen["params"] = params
        return real_q(self, params, obs, actions, agg)

    monkeypatch.setattr(LAC, "q_value", spy)
    s1, _ = agent.update(s0, batch)  # (not jitted: the spy sees the concrete parameters)
    before = agent.family.traits.actor_sees == "critic before update"
    assert not moved(seen["params"], s0.critic_params if before else s1.critic_params)
    assert moved(seen["params"], s1.critic_params if before else s0.critic_params)


def test_the_deployed_parameters_and_inference_critic_are_chosen_by_the_traits():
    """``LAC.deployed``: IDQL acts with its actor's EMA and ranks with the target critic; CAC ranks only with more
    than one candidate; a deterministic actor acts alone."""
    for preset, actor, ranks in (("idql", "actor_target", True), ("cac", "actor_params", True),
                                 ("td3bc", "actor_params", False)):  # fmt: skip
        agent = agent_of(preset)
        s = agent.init(0)
        s = s.replace(actor_target=jax.tree_util.tree_map(lambda x: x + 1.0, s.actor_target))
        ap, cp = agent.deployed(s)
        assert not moved(ap, getattr(s, actor)), preset
        assert (cp is not None) == ranks, preset
        if ranks:
            assert not moved(cp, s.critic_target), preset
    one = LAC(make_config("cac", **{**SMALL, "num_samples": 1}), OBS, ACT, -10.0, 0.0)
    assert one.deployed(one.init(0))[1] is None
    obs = jnp.zeros((2, OBS))
    agent = agent_of("idql")
    noise = jnp.zeros((2, *agent.family.noise_shape()))
    assert agent.policy(agent.init(0))(obs, noise).shape == (2, ACT)
