"""Deterministic DPG + BC (eq. 5): LAC's light actor and TD3+BC's."""

from __future__ import annotations

from lac.algo import losses
from lac.algo.actors.base import Family, LossInputs
from lac.algo.networks import make_actor


class DPG(Family):
    """pi(s) = tanh(MLP(s)); loss -Q(s, pi(s)) + BC in one of three forms; targets from the target actor."""

    name = "deterministic"
    actor_final_scale = 0.0  # the last kernel's init scale (0: flax's default; ReBRAC's 0.01)

    @property
    def actor(self):
        return make_actor(self.cfg, self.act_dim, final_scale=self.actor_final_scale)

    def init(self, key, obs):
        return self.actor.init(key, obs)["params"]

    def act(self, params, obs, noise=None, q=None):
        return self.actor.apply({"params": params}, obs)

    def next_actions(self, params, target_params, obs, key):
        """Line 4: a' = pi_target(s_{t+n})."""
        return self.act(target_params, obs)

    def loss(self, params, batch, inputs: LossInputs):
        """Line 8: DPG with a BC term (eq. 5) through the (just updated) critic."""
        q = inputs.q
        pi = self.act(params, batch["observations"])
        return losses.actor_dpg_bc(
            q(batch["observations"], pi), pi, batch["actions"], self.cfg.alpha, self.cfg.actor_loss
        )
