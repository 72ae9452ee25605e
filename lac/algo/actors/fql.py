"""Flow Q-learning (Park, Li and Levine, 2025): a flow BC policy distilled into a one-step policy against Q."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lac.algo.actors.base import FQL_ACTION_CLIP, Generative, LossInputs, Traits, clip_action


def flow_matching_loss(velocity, obs, actions, key, weights=None):
    """Rectified-flow BC: E_t,x0 [w(s, a) || v(s, x_t, t) - (a - x0) ||^2] with x_t = (1 - t) x0 + t a
    (w = 1: plain BC)."""
    k0, kt = jax.random.split(key)
    x0 = jax.random.normal(k0, actions.shape)
    t = jax.random.uniform(kt, (*actions.shape[:-1], 1))
    x_t = (1.0 - t) * x0 + t * actions
    per_sample = jnp.mean((velocity(obs, x_t, t) - (actions - x0)) ** 2, axis=-1)
    return jnp.mean(per_sample if weights is None else weights * per_sample)


def euler_flow(velocity, obs, x0, steps: int):
    """Integrate dx/dt = v(s, x, t) from noise x0 at t=0 to t=1 in ``steps`` Euler steps; clip to the box."""
    x = x0
    for i in range(steps):
        t = jnp.zeros_like(x[..., :1]) + i / steps  # (no jnp.full: the batch may be symbolic in export)
        x = x + velocity(obs, x, t) / steps
    return clip_action(x)


class FQL(Generative):
    """Inference: the one-step policy mu(s, z), one pass. Training: flow BC + alpha * distillation - Q."""

    name = "fql"
    choices = (
        "flow BC (10 Euler steps) + alpha * distillation - mean Q of the one-step policy; "
        "targets from the online one-step policy with fresh noise, as FQL; one joint update (the actor sees "
        "the critic before its update), Glorot-uniform kernels, dataset actions clipped to +-(1 - 1e-5), as the "
        "FQL repository"
    )
    glorot = True

    def make_traits(self) -> Traits:
        return Traits(actor_sees="critic before update", data_action_clip=FQL_ACTION_CLIP)

    def init(self, key, obs):
        kf, ko = jax.random.split(key)
        z = jnp.zeros((obs.shape[0], self.act_dim))
        return {"flow": super().init(kf, obs), "onestep": self.net.init(ko, obs, z)["params"]}

    def velocity(self, params):
        return self.field(params["flow"])

    def flow_actions(self, params, obs, noise):
        return euler_flow(self.velocity(params), obs, noise, self.cfg.flow_steps)

    def act(self, params, obs, noise, q=None):
        return clip_action(self.net.apply({"params": params["onestep"]}, obs, noise))

    def loss(self, params, batch, inputs: LossInputs):
        """FQL's actor loss: flow BC + alpha * ||mu(s, z) - flow(s, z)||^2 - Q(s, mu(s, z))."""
        q, key = inputs.q, inputs.key
        obs, actions = batch["observations"], batch["actions"]
        k_bc, k_z = jax.random.split(key)
        bc = flow_matching_loss(self.velocity(params), obs, actions, k_bc)
        z = jax.random.normal(k_z, actions.shape)
        target = jax.lax.stop_gradient(self.flow_actions(params, obs, z))
        mu = self.net.apply({"params": params["onestep"]}, obs, z)
        distill = jnp.mean((mu - target) ** 2)
        q_loss = -jnp.mean(q(obs, clip_action(mu)))
        loss = bc + self.cfg.alpha * distill + q_loss
        return loss, {
            "actor_q_loss": q_loss,
            "actor_bc_loss": bc,
            "distill_loss": distill,
            "bc_mse": jnp.mean((clip_action(mu) - actions) ** 2),
        }
