"""The agent: train state and the one jitted update step (Algorithm 1, lines 3-9), for every actor family.

The critic (lac/algo/critics.py) and the actor family (lac/algo/actors/) meet only here: the target, the
critic's TD step, IQL's value step for the in-sample families, the actor's step, and the targets.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from lac.algo import losses
from lac.algo.actors import make_family
from lac.algo.actors.base import LossInputs, clipped
from lac.algo.critics import Critic
from lac.algo.networks import count_params


@flax.struct.dataclass
class TrainState:
    step: jnp.ndarray
    critic_params: Any
    critic_target: Any
    actor_params: Any
    actor_target: Any
    critic_opt: Any
    actor_opt: Any
    # First step whose losses were not finite (-1: none). Kept inside the jitted step so the guard
    # names the exact step without a host sync per step.
    first_bad_step: jnp.ndarray
    # The families' noise (flow, diffusion, consistency) and IQL's value; empty for the deterministic one.
    rng: Any = None
    value_params: Any = None
    value_opt: Any = None


def scaled_loss(loss_fn, scale: float):
    """``loss_fn`` (returning ``(loss, info)``) with its loss, and the logged ``critic_loss``, times ``scale``."""

    def scaled(*args):
        loss, info = loss_fn(*args)
        return scale * loss, {**info, "critic_loss": scale * info["critic_loss"]}

    return scaled


@dataclass(frozen=True)
class LAC:
    """Networks, optimisers and support of one configuration; methods read like Algorithm 1."""

    cfg: Any
    obs_dim: int
    act_dim: int
    v_min: float
    v_max: float

    # ---- construction (each part built once, on first use) -------------------------------------
    @functools.cached_property
    def critic_side(self) -> Critic:
        return Critic(self.cfg, self.v_min, self.v_max)

    @functools.cached_property
    def family(self):
        return make_family(self.cfg, self.act_dim)

    @property
    def critic(self):
        return self.critic_side.module

    @property
    def actor(self):
        """The deterministic family's network (the others' networks live in their family)."""
        return self.family.actor

    @property
    def support(self) -> jnp.ndarray:
        return self.critic_side.support

    def optimizer(self):
        """The critic's (and IQL value's) optimiser: Adam, behind the config's gradient clip if any."""
        return clipped(self.cfg, optax.adam(self.cfg.lr))

    def init(self, seed: int) -> TrainState:
        k_critic, k_actor = jax.random.split(jax.random.PRNGKey(seed))  # as before the families: same init
        k_value, k_rng = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 1))
        obs = jnp.zeros((1, self.obs_dim), jnp.float32)
        act = jnp.zeros((1, self.act_dim), jnp.float32)
        critic_params = self.critic.init(k_critic, obs, act)["params"]
        actor_params = self.family.init(k_actor, obs)
        opt, actor_opt = self.optimizer(), self.family.actor_optimizer()
        in_sample = self.family.traits.in_sample
        value_params = self.critic_side.value_module.init(k_value, obs)["params"] if in_sample else {}
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            critic_params=critic_params,
            critic_target=jax.tree_util.tree_map(jnp.copy, critic_params),  # own buffers (donation)
            actor_params=actor_params,
            actor_target=jax.tree_util.tree_map(jnp.copy, actor_params),
            critic_opt=opt.init(critic_params),
            actor_opt=actor_opt.init(actor_params),
            first_bad_step=jnp.array(-1, jnp.int32),
            rng=k_rng,
            value_params=value_params,
            value_opt=opt.init(value_params),
        )

    def param_counts(self, state: TrainState) -> dict[str, int]:
        counts = {"critic": count_params(state.critic_params), "actor": count_params(state.actor_params)}
        if self.family.traits.in_sample:
            counts["value"] = count_params(state.value_params)
        return counts

    # ---- the pieces of Algorithm 1 ------------------------------------------------------------
    def q_value(self, critic_params, obs, actions, agg: str = "mean") -> jnp.ndarray:
        """Scalar Q: the expectation over the support (eq. 7), or the MSE head's output."""
        return self.critic_side.q(critic_params, obs, actions, agg)

    def sample_actions(self, actor_params, obs, noise=None, critic_params=None) -> jnp.ndarray:
        """The deployed inference (exported as is): deterministic, or with the family's noise as input."""
        return self.family.act(actor_params, obs, noise, self._inference_q(critic_params))

    def _inference_q(self, critic_params):
        if not self.family.traits.ranks_at_inference:
            return None
        return lambda o, a: self.critic_side.q_unstacked(critic_params, o, a, self.cfg.q_agg)

    def deployed(self, state: TrainState):
        """``(actor_params, critic_params or None)``: what every policy of a state acts with (evaluation, online
        collection, export, the zoo): the actor's parameters or their EMA copy (IDQL), and the target critic for a
        family that ranks candidates at inference (as IDQL's and CAC's codes do), else None."""
        actor = state.actor_target if self.family.traits.deployed == "actor target" else state.actor_params
        return actor, state.critic_target if self.family.traits.ranks_at_inference else None

    def scored_policy(self, state: TrainState):
        """``(obs, noise) -> (candidates, scores)``: what ``policy`` ranks, for a family that ranks candidates."""
        actor_params, critic_params = self.deployed(state)
        return lambda obs, noise: self.family.scored(actor_params, obs, noise, self._inference_q(critic_params))

    def policy(self, state: TrainState):
        """``(obs, noise) -> actions`` with the deployed parameters bound (noise None for deterministic)."""
        actor_params, critic_params = self.deployed(state)
        return lambda obs, noise=None: self.sample_actions(actor_params, obs, noise, critic_params)

    def jit_act(self):
        """``(actor_params, critic_params or None, obs, noise [1, ...] or None) -> action``, one observation, jitted."""
        return jax.jit(lambda ap, cp, o, z: self.sample_actions(ap, o[None], z, cp)[0])

    def host_policy(self, batched: bool = False):
        """``(state, seed) -> (obs -> action)`` for evaluation, jitted once; a family's noise comes from
        ``numpy.random.default_rng(seed)``, drawn as the runtime draws it. ``batched``: ``obs`` is ``[B, obs_dim]``."""
        fn = jax.jit(lambda ap, cp, o, z: self.sample_actions(ap, o, z, cp)) if batched else self.jit_act()
        shape = self.family.noise_shape()

        def bind(state: TrainState, seed: int):
            ap, cp = self.deployed(state)
            if not shape:
                return lambda o: np.asarray(fn(ap, cp, o, None))
            rng = np.random.default_rng(seed)
            rows = lambda o: len(o) if batched else 1  # noqa: E731
            return lambda o: np.asarray(fn(ap, cp, o, rng.standard_normal((rows(o), *shape), dtype=np.float32)))

        return bind

    def target(self, state: TrainState, batch, value_params, key) -> jnp.ndarray:
        """Lines 4-5: y = G + gamma^m * mask * q_next, q_next = Q_target(s', a') or, in-sample, V(s')."""
        if self.family.traits.in_sample:
            q_next = self.critic_side.value(value_params, batch["next_observations"])
        else:
            q_target = lambda o, a, agg=self.cfg.q_agg: self.q_value(state.critic_target, o, a, agg)  # noqa: E731
            q_next = self.family.bootstrap(q_target, state.actor_params, state.actor_target, batch, key)
        return losses.nstep_target(batch["returns"], batch["discounts"], q_next)

    def update(self, state: TrainState, batch) -> tuple[TrainState, dict]:
        """Algorithm 1, lines 3-9: one gradient step for the (value,) critic, the actor and the targets."""
        rng, k_target, k_actor = jax.random.split(state.rng, 3)
        value_params, value_opt, v_info = self.value_step(state, batch)
        y = jax.lax.stop_gradient(self.target(state, batch, value_params, k_target))  # lines 4-5
        critic_params, critic_opt, c_info = self.critic_step(state, batch, y)  # lines 6-7
        actor_params, actor_opt, a_info = self.actor_step(state, batch, critic_params, k_actor)  # line 8
        critic_target, actor_target = self.target_step(state, critic_params, actor_params)  # line 9
        info = {**v_info, **c_info, **a_info}
        return state.replace(
            step=state.step + 1,
            critic_params=critic_params,
            critic_target=critic_target,
            actor_params=actor_params,
            actor_target=actor_target,
            critic_opt=critic_opt,
            actor_opt=actor_opt,
            first_bad_step=self.first_bad(state, info),
            rng=rng,
            value_params=value_params,
            value_opt=value_opt,
        ), info

    def value_step(self, state: TrainState, batch):
        """IQL's V(s) toward the expectile of Q_target(s, a) over dataset actions (the in-sample families only)."""
        if not self.family.traits.in_sample:
            return state.value_params, state.value_opt, {}
        obs = batch["observations"]
        q_data = self.q_value(state.critic_target, obs, batch["actions"], self.cfg.q_agg)
        (_, info), grads = jax.value_and_grad(self.critic_side.value_loss, has_aux=True)(
            state.value_params, q_data, obs
        )
        updates, value_opt = self.optimizer().update(grads, state.value_opt, state.value_params)
        return optax.apply_updates(state.value_params, updates), value_opt, info

    def critic_step(self, state: TrainState, batch, y):
        """Lines 6-7: the TD loss against the fixed target y (categorical eq. 10, or MSE), one optimiser step."""
        loss = self.critic_side.loss
        if self.family.traits.critic_members == "summed":  # CAC's code: its critics' MSEs summed (matters under a clip)
            loss = scaled_loss(loss, self.cfg.critic_ensemble)
        (_, info), grads = jax.value_and_grad(loss, has_aux=True)(
            state.critic_params, batch["observations"], batch["actions"], y
        )
        updates, critic_opt = self.optimizer().update(grads, state.critic_opt, state.critic_params)
        return optax.apply_updates(state.critic_params, updates), critic_opt, info

    def actor_step(self, state: TrainState, batch, critic_params, key):
        """Line 8: the family's objective through the just-updated critic (a family run as one joint loss, FQL's
        code, sees the critic before it), one optimiser step; a delayed actor's gradients are zero off its turn."""
        fam = self.family
        q_params = state.critic_params if fam.traits.actor_sees == "critic before update" else critic_params
        inputs = LossInputs(
            q=lambda o, a: self.q_value(q_params, o, a, fam.traits.actor_q_agg),
            key=key,
            target_params=state.actor_target,
            step=state.step,
        )
        (loss, info), grads = jax.value_and_grad(lambda p: fam.loss(p, batch, inputs), has_aux=True)(state.actor_params)
        turn = self.actor_turn(state)
        if turn is not None:  # (Adam still moves it between its steps)
            grads = jax.tree_util.tree_map(lambda g: jnp.where(turn, g, jnp.zeros_like(g)), grads)
        updates, actor_opt = fam.actor_optimizer().update(grads, state.actor_opt, state.actor_params)
        return optax.apply_updates(state.actor_params, updates), actor_opt, {"actor_loss": loss, **info}

    def target_step(self, state: TrainState, critic_params, actor_params):
        """Line 9: Polyak averaging of both targets (a family may move its actor's on its own schedule); with a
        delayed actor, only on the actor's steps."""
        fam = self.family
        critic_target = losses.polyak(state.critic_target, critic_params, self.cfg.tau)
        actor_target = fam.update_actor_target(
            state.step, state.actor_target, actor_params, fam.traits.actor_tau or self.cfg.tau
        )
        turn = self.actor_turn(state)
        if turn is None:
            return critic_target, actor_target
        keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(turn, n, o), new, old)  # noqa: E731
        return keep(critic_target, state.critic_target), keep(actor_target, state.actor_target)

    def actor_turn(self, state: TrainState):
        """Whether this step is the actor's (ReBRAC's delayed actor), or None when every step is."""
        fam = self.family
        return (state.step + 1) % fam.traits.actor_every == 0 if fam.traits.actor_every > 1 else None

    @staticmethod
    def first_bad(state: TrainState, info: dict) -> jnp.ndarray:
        """The divergence guard: the first step whose critic or actor loss was not finite (-1: none yet)."""
        finite = jnp.isfinite(info["critic_loss"]) & jnp.isfinite(info["actor_loss"])
        return jnp.where((state.first_bad_step < 0) & ~finite, state.step + 1, state.first_bad_step).astype(jnp.int32)

    def jit_update(self):
        return jax.jit(self.update, donate_argnums=(0,))

    def fused_update(self, state: TrainState, batches) -> tuple[TrainState, dict]:
        """``update`` for each of the stacked ``batches`` in turn, in one call (``lax.scan``); every step's
        diagnostics, stacked. The same steps, but XLA compiles them as one program and may order a sum another way:
        on CPU the run equals the K = 1 run bit for bit at small sizes and within float rounding otherwise."""
        return jax.lax.scan(self.update, state, batches)

    def jit_fused_update(self):
        return jax.jit(self.fused_update, donate_argnums=(0,))
