"""Actor families (Table 5): each a policy-extraction objective and an inference, on any critic.

A family sees the critic only through functions: ``q(obs, actions)`` (the just-updated critic's
scalar Q) and, for the in-sample families, the advantage ``Q_target(s, a) - V(s)`` of dataset
actions. Noise is an explicit input of ``act`` so that training, export and the runtime agree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


class Family:
    """The interface every family implements (see the family modules for the equations)."""

    name = "?"
    steps_at_inference = 1  # network passes per action (the latency table's "steps")
    in_sample = False  # True: IQL-style value V; the Q target bootstraps from V(s'), not from the actor
    critic_at_inference = False  # True: the exported graph contains the critic (IDQL's candidate ranking)

    def __init__(self, cfg, act_dim: int):
        self.cfg, self.act_dim = cfg, act_dim

    def describe(self) -> dict:
        """What the run's metadata records of the family (docs/families.md has the reasons)."""
        return {
            "name": self.name,
            "steps_at_inference": int(self.steps_at_inference),
            "noise_shape": list(self.noise_shape()),
            "in_sample_value": self.in_sample,
            "critic_at_inference": self.critic_at_inference,
            "choices": self.choices,
        }

    choices = "DPG + BC through the critic; targets from the target actor"

    def noise_shape(self) -> tuple[int, ...]:
        """Standard-normal noise per observation that ``act`` consumes; () means none."""
        return ()

    def init(self, key, obs):
        raise NotImplementedError

    def act(self, params, obs, noise, q=None):
        """The exported inference: ``(B, obs_dim), (B, *noise_shape) -> (B, act_dim)`` in [-1, 1]."""
        raise NotImplementedError

    def scored(self, params, obs, noise, q):
        """A family that ranks candidates at inference (``critic_at_inference``): its candidates (B, N, A) and
        their Q scores (B, N), of which ``act`` returns the best; the export gate explains flips with them."""
        raise NotImplementedError(f"{self.name} does not rank candidates")

    def sample(self, params, obs, key, q=None):
        return self.act(params, obs, self.draw(key, obs.shape[0]), q)

    def draw(self, key, batch: int):
        shape = self.noise_shape()
        return jax.random.normal(key, (batch, *shape)) if shape else None

    def next_actions(self, params, target_params, obs, key):
        """The bootstrap action a' at s_{t+n} for the target (families that bootstrap from the actor)."""
        return self.sample(params, obs, key)

    def bootstrap(self, q_target, params, target_params, obs, key):
        """q_next = Q_target(s_{t+n}, a') for the n-step target (eq. 6)."""
        return q_target(obs, self.next_actions(params, target_params, obs, key))

    def loss(self, params, target_params, batch, key, q, adv, step=None):
        raise NotImplementedError


class Generative(Family):
    """A family whose network maps (s, x, t) to an action-sized output, from noise of the action's shape."""

    @property
    def net(self):
        from lac.networks import MLP

        return MLP(tuple(self.cfg.actor_hidden), self.act_dim)

    def noise_shape(self):
        return (self.act_dim,)

    def init(self, key, obs):
        z = jnp.zeros((obs.shape[0], self.act_dim))
        return self.net.init(key, obs, z, z[:, :1])["params"]

    def field(self, params):
        """The network as a function ``(obs, x, t) -> (B, act_dim)`` (velocity, noise or consistency output)."""
        return lambda obs, x, t: self.net.apply({"params": params}, obs, x, t)


def make_family(cfg, act_dim: int) -> Family:
    from lac.actors import cac, deterministic, fawac, fql, idql

    classes = {
        "deterministic": deterministic.DPG,
        "fql": fql.FQL,
        "fawac": fawac.FAWAC,
        "idql": idql.IDQL,
        "cac": cac.CAC,
    }
    return classes[cfg.family](cfg, act_dim)


def clip_action(a):
    return jnp.clip(a, -1.0, 1.0)
