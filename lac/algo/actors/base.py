"""What every actor family is: the interface (`Family`, `Generative` for the noise-driven ones), the frozen record of
how Algorithm 1 treats a family (`Traits`), the fixed inputs of its loss (`LossInputs`), and the helpers the
families share."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax

from lac.algo.losses import polyak
from lac.algo.networks import MLP


@dataclasses.dataclass(frozen=True)
class Traits:
    """How Algorithm 1 treats a family: every answer a family gives, in one record (the defaults are the
    deterministic actor's; docs/families.md's table of them is `traits_table`)."""

    bootstraps_from: Literal["actor", "value"] = "actor"
    """What the n-step target bootstraps from: Q_target(s', a') with a' from the actor, or IQL's V(s') (in-sample)."""
    actor_sees: Literal["updated critic", "critic before update"] = "updated critic"
    """The critic the actor's loss reads: the just-updated one (Algorithm 1, line 8), or the one before this step's
    critic update (the FQL repository's single loss over both networks)."""
    actor_every: int = 1
    """The actor and both targets move every this many steps (ReBRAC's actor_freq 2)."""
    actor_tau: float | None = None
    """The actor target's Polyak rate (None: the config's tau)."""
    deployed: Literal["actor", "actor target"] = "actor"
    """What a policy acts with: the actor's parameters, or their EMA copy (IDQL)."""
    ranks_at_inference: bool = False
    """The deployed graph holds the target critic and ranks candidates with it (IDQL's, CAC's inference)."""
    steps_at_inference: int = 1
    """Network passes per action (the latency table's "steps")."""
    rounding_gain: float = 1.0
    """How much the inference can amplify a network's rounding error (scales the export's parity tolerance)."""
    data_action_clip: float | None = None
    """Dataset actions clipped to +-this (the FQL repository's 1 - 1e-5)."""
    needs_next_actions: bool = False
    """Batches carry the dataset action at s_{t+n} (ReBRAC's critic penalty)."""
    actor_q_agg: str = "mean"
    """How the actor's loss aggregates an ensemble's Q (mean, min, or one member at random: CAC's)."""
    critic_members: Literal["averaged", "summed"] = "averaged"
    """How the TD loss combines the ensemble members' losses (CAC's code sums them)."""

    @property
    def in_sample(self) -> bool:
        """The target bootstraps from V(s') (an IQL value trained in-sample)."""
        return self.bootstraps_from == "value"


class LossInputs(NamedTuple):
    """What a family's loss receives besides its parameters and the batch (each family reads what it needs)."""

    q: Callable[[Any, Any], jnp.ndarray]
    """``q(obs, actions)``: the critic's scalar Q, as the family's traits choose it."""
    key: jax.Array
    """A PRNG key for this step."""
    target_params: Any
    """The actor's target copy."""
    step: jnp.ndarray
    """The update's index."""


class Family:
    """The interface every family implements (see the family modules for the equations)."""

    name = "?"

    def __init__(self, cfg, act_dim: int):
        self.cfg, self.act_dim = cfg, act_dim
        self.traits = self.make_traits()

    def make_traits(self) -> Traits:
        """This family's answers (a family whose answers depend on the config reads ``self.cfg``)."""
        return Traits()

    @staticmethod
    def first_plan(cfg):
        """The config as a new run fixes it at its start: what must not move when the run is later extended or
        cut (CAC's noise schedule is its first plan's length)."""
        return cfg

    def describe(self) -> dict:
        """What the run's metadata records of the family (docs/families.md has the reasons)."""
        t = self.traits
        return {
            "name": self.name,
            "steps_at_inference": int(t.steps_at_inference),
            "noise_shape": list(self.noise_shape()),
            "in_sample_value": t.in_sample,
            "critic_at_inference": t.ranks_at_inference,
            "actor_sees": "the critic before this step's update"
            if t.actor_sees == "critic before update"
            else "the just-updated critic",
            "actor_every": t.actor_every,
            "deployed_actor": "the actor's EMA copy" if t.deployed == "actor target" else "the actor",
            "data_action_clip": t.data_action_clip,
            "critic_members": t.critic_members,
            "choices": self.choices,
        }

    choices = "DPG + BC through the critic; targets from the target actor"

    def actor_optimizer(self):
        """The actor's optimiser: Adam at the config's rate, unless the family's source uses another."""
        return clipped(self.cfg, optax.adam(self.cfg.lr))

    def update_actor_target(self, step, target, online, tau: float):
        """theta^- after this step (Polyak by default; CAC's EMA schedule in its module)."""
        return polyak(target, online, tau)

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

    def bootstrap(self, q_target, params, target_params, batch, key):
        """q_next = Q_target(s_{t+n}, a') for the n-step target (eq. 6)."""
        obs = batch["next_observations"]
        return q_target(obs, self.next_actions(params, target_params, obs, key))

    def loss(self, params, batch, inputs: LossInputs):
        """The policy-extraction objective: ``(loss, info)``; differentiated with respect to ``params``."""
        raise NotImplementedError


class Generative(Family):
    """A family whose network maps (s, x, t) to an action-sized output, from noise of the action's shape."""

    glorot = False  # Glorot-uniform kernels (the FQL repository's default_init) instead of flax's lecun-normal

    @property
    def net(self):
        return MLP(tuple(self.cfg.actor_hidden), self.act_dim, kernels="glorot" if self.glorot else "lecun")

    def noise_shape(self):
        return (self.act_dim,)

    def init(self, key, obs):
        z = jnp.zeros((obs.shape[0], self.act_dim))
        return self.net.init(key, obs, z, z[:, :1])["params"]

    def field(self, params):
        """The network as a function ``(obs, x, t) -> (B, act_dim)`` (velocity, noise or consistency output)."""
        return lambda obs, x, t: self.net.apply({"params": params}, obs, x, t)


def clipped(cfg, optimizer):
    """``optimizer`` behind a global-norm gradient clip when the config sets ``grad_clip`` (CAC's code: 5)."""
    return optimizer if cfg.grad_clip is None else optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optimizer)


def clip_action(a):
    return jnp.clip(a, -1.0, 1.0)


FQL_ACTION_CLIP = 1.0 - 1e-5  # the FQL repository clips dataset actions to this (envs/env_utils.py)
