"""Actor families (Table 5): each a policy-extraction objective and an inference, on any critic.

A family sees the critic only through a function, ``q(obs, actions)``, the critic's scalar Q (an in-sample
family, IDQL, reads none: its critic ranks candidates at inference). Noise is an explicit input of ``act`` so
that training, export and the runtime agree.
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
    # True: the actor's loss sees the critic as it was before this step's critic update, as in the FQL
    # repository's single loss over both networks; False: the just-updated critic (Algorithm 1, line 8)
    joint_update = False
    actor_every = 1  # the actor and both targets are updated every this many steps (ReBRAC's actor_freq 2)
    data_action_clip: float | None = None  # dataset actions clipped to +-this (the FQL repository's 1 - 1e-5)
    needs_next_actions = False  # batches carry the dataset action at s_{t+n} (ReBRAC's critic penalty)
    actor_q_agg = "mean"  # how the actor's loss aggregates an ensemble's Q (FQL: the mean; ReBRAC: q_agg)
    critic_members_summed = False  # True: the TD loss sums the ensemble members' losses (CAC's code), not their mean
    actor_tau: float | None = None  # the actor target's Polyak rate (None: the config's tau)
    # how much the inference can amplify a network's rounding error (the export's parity tolerance is scaled by it)
    rounding_gain = 1.0
    infer_with_target = False  # True: the deployed policy is the actor's target copy (IDQL's EMA)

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
            "actor_sees": "the critic before this step's update" if self.joint_update else "the just-updated critic",
            "actor_every": self.actor_every,
            "deployed_actor": "the actor's EMA copy" if self.infer_with_target else "the actor",
            "data_action_clip": self.data_action_clip,
            "critic_members": "summed" if self.critic_members_summed else "averaged",
            "choices": self.choices,
        }

    choices = "DPG + BC through the critic; targets from the target actor"

    def actor_optimizer(self):
        """The actor's optimiser: Adam at the config's rate, unless the family's source uses another."""
        import optax

        return clipped(self.cfg, optax.adam(self.cfg.lr))

    def update_actor_target(self, step, target, online, tau: float):
        """theta^- after this step (Polyak by default; CAC's EMA schedule in its module)."""
        from lac.algo.losses import polyak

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

    # What a family's ``loss`` may take after ``params`` and ``batch``, by name; each family's signature names only
    # the ones it reads (the agent passes exactly those): ``q(obs, actions)`` the critic's scalar Q, ``key`` a PRNG
    # key, ``target_params`` the actor's target copy, ``step`` the update's index.
    LOSS_INPUTS = ("q", "key", "target_params", "step")

    def loss(self, params, batch, **inputs):
        """The policy-extraction objective: ``(loss, info)``; differentiated with respect to ``params``."""
        raise NotImplementedError

    def loss_inputs(self) -> tuple[str, ...]:
        """The ``LOSS_INPUTS`` this family's ``loss`` names."""
        import inspect

        names = tuple(inspect.signature(self.loss).parameters)[2:]
        unknown = set(names) - set(self.LOSS_INPUTS)
        assert not unknown, f"{type(self).__name__}.loss takes {sorted(unknown)}, not one of {self.LOSS_INPUTS}"
        return names


class Generative(Family):
    """A family whose network maps (s, x, t) to an action-sized output, from noise of the action's shape."""

    glorot = False  # Glorot-uniform kernels (the FQL repository's default_init) instead of flax's lecun-normal

    @property
    def net(self):
        from lac.algo.networks import MLP

        return MLP(tuple(self.cfg.actor_hidden), self.act_dim, kernels="glorot" if self.glorot else "lecun")

    def noise_shape(self):
        return (self.act_dim,)

    def init(self, key, obs):
        z = jnp.zeros((obs.shape[0], self.act_dim))
        return self.net.init(key, obs, z, z[:, :1])["params"]

    def field(self, params):
        """The network as a function ``(obs, x, t) -> (B, act_dim)`` (velocity, noise or consistency output)."""
        return lambda obs, x, t: self.net.apply({"params": params}, obs, x, t)


def make_family(cfg, act_dim: int) -> Family:
    from lac.algo.actors import cac, deterministic, fawac, fql, idql, rebrac

    classes = {
        "deterministic": deterministic.DPG,
        "fql": fql.FQL,
        "fawac": fawac.FAWAC,
        "idql": idql.IDQL,
        "cac": cac.CAC,
        "rebrac": rebrac.ReBRAC,
    }
    return classes[cfg.family](cfg, act_dim)


def clipped(cfg, optimizer):
    """``optimizer`` behind a global-norm gradient clip when the config sets ``grad_clip`` (CAC's code: 5)."""
    import optax

    return optimizer if cfg.grad_clip is None else optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optimizer)


def clip_action(a):
    return jnp.clip(a, -1.0, 1.0)


FQL_ACTION_CLIP = 1.0 - 1e-5  # the FQL repository clips dataset actions to this (envs/env_utils.py)
