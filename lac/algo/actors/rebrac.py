"""ReBRAC (Tarasov et al., 2023) as the FQL repository runs it: TD3+BC with a LayerNorm critic, a BC penalty on
both the actor (alpha_1) and the critic's target (alpha_2), target-policy smoothing and a delayed actor."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lac.algo import losses
from lac.algo.actors.base import FQL_ACTION_CLIP, LossInputs, Traits, clip_action
from lac.algo.actors.deterministic import DPG

TARGET_NOISE, TARGET_NOISE_CLIP = 0.2, 0.5  # TD3's target-policy smoothing (actor_noise, actor_noise_clip)


def smoothed_target_action(target_action, key):
    """a' = clip(pi_target(s') + clip(0.2 eps, -0.5, 0.5), -1, 1), eps ~ N(0, I) (TD3's target smoothing)."""
    eps = jnp.clip(TARGET_NOISE * jax.random.normal(key, target_action.shape), -TARGET_NOISE_CLIP, TARGET_NOISE_CLIP)
    return clip_action(target_action + eps)


def penalised_next_q(q_next, next_action, next_data_action, alpha_critic: float):
    """ReBRAC's critic penalty: Q_target(s', a') - alpha_2 ||a' - a'_data||^2 (summed over action dims)."""
    return q_next - alpha_critic * jnp.sum((next_action - next_data_action) ** 2, axis=-1)


class ReBRAC(DPG):
    """pi(s) = tanh(MLP(s)) (the mode of the FQL repository's tanh-Gaussian actor); the actor's loss is
    -Q / stopgrad(mean |Q|) + alpha_1 * ||pi(s) - a||^2, with the critics' min; the actor and both targets move
    every second step (on the others Adam still applies the actor's momentum, as one optimiser over both
    networks does in the source), in one joint update."""

    name = "rebrac"
    actor_final_scale = 0.01  # the FQL repository's ReBRAC actor: its last kernel at scale 0.01
    choices = (
        "-Q/stopgrad(mean|Q|) + alpha_1 ||pi(s) - a||^2 (Q the min of the critics); target "
        "G + gamma^n (Q_target(s', a') - alpha_2 ||a' - a'_data||^2) with a' = pi_target(s') + clipped noise "
        "(0.2, 0.5); actor and targets updated every 2nd step; one joint update; Glorot-uniform kernels, the "
        "actor's last at scale 0.01; dataset actions clipped to +-(1 - 1e-5), as the FQL repository"
    )

    def make_traits(self) -> Traits:
        return Traits(
            actor_sees="critic before update",
            actor_every=2,
            data_action_clip=FQL_ACTION_CLIP,
            needs_next_actions=True,
            actor_q_agg=self.cfg.q_agg,
        )

    def bootstrap(self, q_target, params, target_params, batch, key):
        obs = batch["next_observations"]
        a_next = smoothed_target_action(self.act(target_params, obs), key)
        return penalised_next_q(q_target(obs, a_next), a_next, batch["next_actions"], self.cfg.alpha_critic)

    def loss(self, params, batch, inputs: LossInputs):
        q = inputs.q
        pi = self.act(params, batch["observations"])
        return losses.actor_dpg_bc(q(batch["observations"], pi), pi, batch["actions"], self.cfg.alpha, "rebrac")
