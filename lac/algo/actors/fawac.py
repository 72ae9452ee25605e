"""Flow AWAC (the FQL paper's FAWAC): FQL's critic, and a flow policy trained by advantage-weighted flow matching."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lac.algo.actors.base import FQL_ACTION_CLIP, Generative, LossInputs, Traits
from lac.algo.actors.fql import euler_flow, flow_matching_loss

MAX_WEIGHT = 100.0  # exp(beta * A) is clipped here, as in AWR/IQL implementations


def awr_weights(adv, temperature: float):
    """w = min(exp(beta * A(s, a)), 100): the advantage-weighted regression weight of a dataset action."""
    return jnp.minimum(jnp.exp(temperature * adv), MAX_WEIGHT)


def awac_advantage(q, obs, actions, policy_actions):
    """A(s, a) = Q(s, a) - V(s), with AWAC's V(s) = Q(s, a_pi), a_pi one draw of the current policy."""
    return q(obs, actions) - q(obs, policy_actions)


class FAWAC(Generative):
    """The FQL paper: FAWAC differs from FQL only in its policy extraction, on the same architectures and
    implementation. So the critic is FQL's (the target bootstraps from Q_target(s', a'), a' drawn from this flow
    policy), and the actor is flow matching weighted by exp(alpha * (Q(s, a) - V(s))).

    V(s), which the paper leaves open, is AWAC's: the critic at one action of the current policy (a 10-step
    flow sample with fresh noise). It is the estimate of AWAC, which FAWAC is named for; an IQL expectile value
    would train Q in-sample and make it a flow IQL instead.
    """

    name = "fawac"
    choices = (
        "advantage-weighted flow matching, w = min(exp(alpha * (Q - V)), 100), V(s) = Q(s, a_pi) for one flow "
        "sample a_pi (AWAC's estimate); Q toward G + gamma^n Q_target(s', a'), a' a flow sample with fresh "
        "noise (FQL's critic); one joint update, Glorot-uniform kernels, dataset actions clipped to "
        "+-(1 - 1e-5), as the FQL repository"
    )
    glorot = True

    def make_traits(self) -> Traits:
        return Traits(
            actor_sees="critic before update", data_action_clip=FQL_ACTION_CLIP, steps_at_inference=self.cfg.flow_steps
        )

    def act(self, params, obs, noise, q=None):
        return euler_flow(self.field(params), obs, noise, self.cfg.flow_steps)

    def loss(self, params, batch, inputs: LossInputs):
        q, key = inputs.q, inputs.key
        obs, actions = batch["observations"], batch["actions"]
        k_bc, k_pi = jax.random.split(key)
        a_pi = jax.lax.stop_gradient(self.sample(params, obs, k_pi))
        adv = jax.lax.stop_gradient(awac_advantage(q, obs, actions, a_pi))
        w = awr_weights(adv, self.cfg.alpha)
        # E[w(s, a) ||v(s, x_t, t) - (a - x0)||^2]: flow BC where each dataset action counts by its weight
        loss = flow_matching_loss(self.field(params), obs, actions, k_bc, weights=w)
        return loss, {"actor_bc_loss": loss, "adv_mean": jnp.mean(adv), "weight_mean": jnp.mean(w)}
