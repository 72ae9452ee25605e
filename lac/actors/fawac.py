"""Flow AWAC/AWR: a flow-matching policy trained with advantage-weighted flow matching; 10-step inference."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lac.actors import Generative
from lac.actors.fql import euler_flow, flow_matching_loss

MAX_WEIGHT = 100.0  # exp(beta * A) is clipped here, as in AWR/IQL implementations


def awr_weights(adv, temperature: float):
    """w = min(exp(beta * A(s, a)), 100): the advantage-weighted regression weight of a dataset action."""
    return jnp.minimum(jnp.exp(temperature * adv), MAX_WEIGHT)


class FAWAC(Generative):
    """In-sample: the advantage comes from an IQL-style value (the critic's expectile V), never from pi."""

    name = "fawac"
    choices = (
        "advantage-weighted flow matching, w = min(exp(alpha * (Q_target - V)), 100); Q toward "
        "G + gamma^n V(s'), V by expectile regression on Q_target (in-sample)"
    )
    in_sample = True

    @property
    def steps_at_inference(self):
        return self.cfg.flow_steps

    def act(self, params, obs, noise, q=None):
        return euler_flow(self.field(params), obs, noise, self.cfg.flow_steps)

    def loss(self, params, target_params, batch, key, q, adv, step=None):
        w = jax.lax.stop_gradient(awr_weights(adv, self.cfg.alpha))
        # E[w(s, a) ||v(s, x_t, t) - (a - x0)||^2]: flow BC where each dataset action counts by its weight
        loss = flow_matching_loss(self.field(params), batch["observations"], batch["actions"], key, weights=w)
        return loss, {"actor_bc_loss": loss, "adv_mean": jnp.mean(adv), "weight_mean": jnp.mean(w)}
