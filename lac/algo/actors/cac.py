"""CAC (Ding and Jin, 2024): a consistency-model actor trained with consistency BC plus a Q term; one-step."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from lac.algo.actors.base import Generative, LossInputs, Traits, clip_action
from lac.algo.actors.idql import per_candidate, select_best, step_noise
from lac.algo.networks import CACNet

SIGMA_MIN, SIGMA_MAX, SIGMA_DATA, RHO = 0.002, 80.0, 0.5, 7.0


BACKUP_SAMPLES = 10  # CAC's maximum-Q backup: the max over this many next actions
# CAC's EMA (Diffusion-QL's): the target actor, which is the consistency teacher and draws the bootstrap actions,
# stays at its initial copy for 1000 steps, then moves as theta^- <- 0.995 theta^- + 0.005 theta every 5th step.
EMA_DECAY, EMA_EVERY, EMA_START = 0.995, 5, 1000


def karras_sigma(i, n):
    """sigma_i = (s_min^(1/rho) + i/(N - 1) (s_max^(1/rho) - s_min^(1/rho)))^rho, i = 0..N-1 (N may be traced)."""
    lo, hi = SIGMA_MIN ** (1 / RHO), SIGMA_MAX ** (1 / RHO)
    return (lo + i / (n - 1) * (hi - lo)) ** RHO


def num_levels(step, total_steps: int, final: int):
    """Consistency training's schedule N(k) = ceil(sqrt(k/K (N_final^2 - 4) + 4) - 1) + 1, from 2 to N_final,
    with k counted from the last multiple of K (CAC's code restarts the ramp with every train() call of K steps)."""
    k = jnp.asarray(step) % max(total_steps, 1)
    frac = jnp.minimum(k / max(total_steps, 1), 1.0)
    return (jnp.ceil(jnp.sqrt(frac * (final**2 - 4) + 4) - 1) + 1).astype(jnp.int32)


def consistency_fn(net, obs, x, sigma):
    """f(s, x, sigma) = c_skip x + c_out F(s, x, sigma), as CAC's code (no c_in, the raw sigma into the network):
    the boundary condition f(x, sigma_min) = x."""
    c_skip = SIGMA_DATA**2 / ((sigma - SIGMA_MIN) ** 2 + SIGMA_DATA**2)
    c_out = (sigma - SIGMA_MIN) * SIGMA_DATA / jnp.sqrt(sigma**2 + SIGMA_DATA**2)
    return c_skip * x + c_out * net(obs, x, sigma)


def consistency_loss(net, target_net, obs, actions, key, n):
    """Consistency training, scaled as CAC:
    100/(s_{i+1} - s_i) ||f(s, a + s_{i+1} z, s_{i+1}) - f^-(s, a + s_i z, s_i)||^2."""
    ki, kz = jax.random.split(key)
    i = jax.random.randint(ki, (*actions.shape[:-1], 1), 0, n - 1)
    z = jax.random.normal(kz, actions.shape)
    s_lo, s_hi = karras_sigma(i, n), karras_sigma(i + 1, n)
    pred = consistency_fn(net, obs, actions + s_hi * z, s_hi)
    target = jax.lax.stop_gradient(consistency_fn(target_net, obs, actions + s_lo * z, s_lo))
    per_sample = jnp.mean((pred - target) ** 2, axis=-1, keepdims=True)
    return jnp.mean(100.0 / (s_hi - s_lo) * per_sample)


def race_scores(q, noise_pairs):
    """Softmax selection as an argmax: Q_i - log E_i with E_i = (z_1^2 + z_2^2) / 2 ~ Exp(1) from two standard
    normals, so that argmax_i picks candidate i with probability softmax(Q)_i (-log E is Gumbel), as CAC's code
    draws with torch.multinomial(softmax(Q)). ``noise_pairs`` (..., N, 2)."""
    e = 0.5 * jnp.sum(noise_pairs**2, axis=-1)
    return q - jnp.log(jnp.maximum(e, 1e-30))


def sampling_sigmas(steps: int) -> list[float]:
    """CAC's multistep sampler visits sigma = linspace(2, 80, T) from the top (T = 1: sigma_max only)."""
    return [SIGMA_MAX] if steps == 1 else [float(x) for x in np.linspace(2.0, SIGMA_MAX, steps)[::-1]]


def normalised_q(qs, key):
    """CAC's Q term: mean Q_i / stopgrad(mean |Q_j|), critic i drawn at random each step and j the other one
    (one critic: i = j); ``qs`` is (E, B)."""
    i = jax.random.randint(key, (), 0, qs.shape[0])
    qi, qj = qs[i], qs[(i + 1) % qs.shape[0]]
    return jnp.mean(qi) / jax.lax.stop_gradient(jnp.mean(jnp.abs(qj)) + 1e-6)


class CAC(Generative):
    """Inference: ``num_samples`` chains of ``consistency_sample_steps`` steps, one of them drawn with
    probability softmax(Q) of the target critic (one chain and one step: a single pass). Targets from the EMA
    actor."""

    name = "cac"
    choices = (
        "consistency training (scaled, 2 -> N levels, the ramp restarting every consistency_horizon steps) - "
        "alpha * Q_i / stopgrad(mean |Q_j|), i a random critic and j the other; the critic loss the sum of the "
        "critics' MSEs; maximum-Q backup over 10 EMA-actor actions (the max per critic, then "
        "the min); the EMA actor (0.995 every 5 steps from step 1000) is the consistency teacher; inference: "
        "one of num_samples multistep samples drawn by softmax of the target critic's Q"
    )

    @staticmethod
    def first_plan(cfg):
        """The consistency schedule's horizon: the first plan's steps, unless given."""
        if cfg.consistency_horizon is not None:
            return cfg
        return dataclasses.replace(cfg, consistency_horizon=cfg.steps)

    def make_traits(self) -> Traits:
        return Traits(
            actor_q_agg="members",  # the actor's Q term takes one critic at random (normalised_q)
            critic_members="summed",  # the critic loss is the sum of its two MSEs, then the clip at 5
            steps_at_inference=self.cfg.consistency_sample_steps,
            ranks_at_inference=self.cfg.num_samples > 1,
        )

    @property
    def race_rows(self) -> int:
        """Noise rows per candidate beyond its chain's: the two normals of its softmax draw."""
        return 1 if self.act_dim >= 2 else 2

    def noise_shape(self):
        steps = self.cfg.consistency_sample_steps
        if self.cfg.num_samples == 1:
            return (steps, self.act_dim)
        return (self.cfg.num_samples, steps + self.race_rows, self.act_dim)

    def _f(self, params):
        net = self.field(params)
        return lambda obs, x, c: net(obs, x, c + jnp.zeros_like(x[..., :1]))

    @property
    def net(self):
        return CACNet(tuple(self.cfg.actor_hidden), self.act_dim)

    def chain(self, params, obs, noise):
        """Multistep consistency sampling as CAC's code: a = f(s, s_0 z_0, s_0), then
        a = f(s, a + sqrt(s_k^2 - s_min^2) z_k, s_k), clipped to the box at the end."""
        f = self._f(params)
        a = None
        for k, sigma in enumerate(sampling_sigmas(noise.shape[-2])):
            z = step_noise(noise, k)
            x = sigma * z if a is None else a + (sigma**2 - SIGMA_MIN**2) ** 0.5 * z
            a = consistency_fn(f, obs, x, jnp.float32(sigma))
        return clip_action(a)

    def sample(self, params, obs, key, q=None):
        """One chain per observation (training's pi(s) and the bootstrap action)."""
        z = jax.random.normal(key, (obs.shape[0], self.cfg.consistency_sample_steps, self.act_dim))
        return self.chain(params, obs, z)

    def scored(self, params, obs, noise, q):
        """The candidates and their race scores Q - log E (the argmax is the softmax draw)."""
        steps = self.cfg.consistency_sample_steps
        obs_n = per_candidate(obs, noise.shape[1])
        chain_noise = jax.lax.slice_in_dim(noise, 0, steps, axis=noise.ndim - 2)
        race = jax.lax.slice_in_dim(noise, steps, steps + self.race_rows, axis=noise.ndim - 2)
        pairs = jax.lax.slice_in_dim(race.reshape((*race.shape[:-2], -1)), 0, 2, axis=race.ndim - 2)
        cand = self.chain(params, obs_n, chain_noise)
        return cand, race_scores(q(obs_n, cand), pairs)

    def act(self, params, obs, noise, q=None):
        if self.cfg.num_samples == 1:
            return self.chain(params, obs, noise)
        return select_best(*self.scored(params, obs, noise, q))

    def bootstrap(self, q_target, params, target_params, batch, key):
        """Maximum-Q backup as CAC's code: for each critic the max over 10 EMA-actor actions at s_{t+n}, then
        the min over the critics."""
        obs = batch["next_observations"]
        b = obs.shape[0]
        obs_k = jnp.repeat(obs, BACKUP_SAMPLES, axis=0)
        qs = q_target(obs_k, self.sample(target_params, obs_k, key), "members")  # (E, B * 10)
        return jnp.min(jnp.max(qs.reshape(qs.shape[0], b, BACKUP_SAMPLES), axis=-1), axis=0)

    def update_actor_target(self, step, target, online, tau: float):
        """CAC's EMA: the initial copy until step 1000, then 0.995 / 0.005 every 5th step (``tau`` unused)."""
        move = (step >= EMA_START) & (step % EMA_EVERY == 0)
        return jax.tree_util.tree_map(
            lambda t, o: jnp.where(move, EMA_DECAY * t + (1.0 - EMA_DECAY) * o, t), target, online
        )

    def loss(self, params, batch, inputs: LossInputs):
        """CAC's actor loss: consistency BC - eta * Q_i(s, pi(s, z)) / stopgrad(mean |Q_j|)."""
        q, key, target_params, step = inputs.q, inputs.key, inputs.target_params, inputs.step
        obs, actions = batch["observations"], batch["actions"]
        k_bc, k_z, k_i = jax.random.split(key, 3)
        n = num_levels(step, self.cfg.consistency_horizon or self.cfg.steps, self.cfg.consistency_steps)
        bc = consistency_loss(self._f(params), self._f(target_params), obs, actions, k_bc, n)
        pi = self.sample(params, obs, k_z)
        q_loss = -self.cfg.alpha * normalised_q(q(obs, pi), k_i)
        return bc + q_loss, {
            "actor_q_loss": q_loss,
            "actor_bc_loss": bc,
            "bc_mse": jnp.mean((pi - actions) ** 2),
            "noise_levels": n.astype(jnp.float32),
        }
