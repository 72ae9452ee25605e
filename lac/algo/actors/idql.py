"""IDQL (Hansen-Estruch et al., 2023): a DDPM BC policy; act by drawing N candidates and keeping the best by Q."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lac.algo.actors.base import Generative, LossInputs, Traits, clip_action, clipped
from lac.algo.networks import IDQLNoiseNet


def vp_schedule(steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> np.ndarray:
    """Variance-preserving betas for a T-step DDPM (the discretised VP SDE of Diffusion-QL/IDQL)."""
    t = np.arange(1, steps + 1)
    alpha = np.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / steps**2)
    return (1.0 - alpha).astype(np.float32)


def ddpm_loss(eps_model, obs, actions, key, steps: int):
    """IDQL's DDPM BC: E_t,eps sum_d (eps_theta(s, sqrt(abar_t) a + sqrt(1 - abar_t) eps, t) - eps)_d^2, t drawn
    from the T indices 0..T-1 (the network sees the index)."""
    abar = jnp.asarray(np.cumprod(1.0 - vp_schedule(steps)))
    kt, ke = jax.random.split(key)
    t = jax.random.randint(kt, (*actions.shape[:-1], 1), 0, steps)
    eps = jax.random.normal(ke, actions.shape)
    a_bar = abar[t]
    x_t = jnp.sqrt(a_bar) * actions + jnp.sqrt(1.0 - a_bar) * eps
    return jnp.mean(jnp.sum((eps_model(obs, x_t, t.astype(jnp.float32)) - eps) ** 2, axis=-1))


def ddpm_sample(eps_model, obs, noise, steps: int):
    """IDQL's sampler: from x_T = ``noise[..., 0, :]``, for t = T-1..0:
    x <- (x - (1 - alpha_t) / sqrt(1 - abar_t) eps_theta(s, x, t)) / sqrt(alpha_t) + [t > 0] sqrt(beta_t) z_t,
    clipped to the box after every step; z_t is ``noise[..., T - t, :]`` (the last step adds none)."""
    betas = vp_schedule(steps)
    alphas, abar = 1.0 - betas, np.cumprod(1.0 - betas)
    x = step_noise(noise, 0)
    for t in reversed(range(steps)):
        eps = eps_model(obs, x, jnp.zeros_like(x[..., :1]) + float(t))
        x = (x - float((1.0 - alphas[t]) / np.sqrt(1.0 - abar[t])) * eps) / float(np.sqrt(alphas[t]))
        if t > 0:
            x = x + float(np.sqrt(betas[t])) * step_noise(noise, steps - t)
        x = clip_action(x)
    return x


def select_best(candidates, scores):
    """IDQL's greedy selection: the candidate with the highest Q per observation. (B, N, A), (B, N) -> (B, A)."""
    # Written with max and a comparison, not argmax: TFLite cannot convert a variadic (argmax) reduce at a
    # polymorphic batch. Exact for a unique best (one 1, the rest 0, finite candidates); ties average.
    pick = (scores >= jnp.max(scores, axis=-1, keepdims=True)).astype(candidates.dtype)
    return jnp.sum(pick[..., None] * candidates, axis=-2) / jnp.sum(pick, axis=-1, keepdims=True)


def per_candidate(obs, n: int):
    """(B, obs) -> (B, N, obs) by broadcasting arithmetic (the batch may be symbolic in export)."""
    return obs[:, None, :] + jnp.zeros((n, 1), obs.dtype)


def step_noise(noise, k: int):
    """``noise[..., k, :]`` as a static slice (a gather at a polymorphic batch does not convert to TFLite)."""
    return jax.lax.index_in_dim(noise, k, axis=noise.ndim - 2, keepdims=False)


IDQL_ACTOR_TAU = 0.001  # IDQL's EMA of the noise model (actor_tau), which is what it samples with
IDQL_DECAY_STEPS = 2_000_000  # IDQL's learner default: the actor's AdamW learning rate decays on a cosine over this


class IDQL(Generative):
    """IDQL as its official code: in-sample critic (IQL's expectile value), a DDPM BC policy (LN-ResNet noise
    model with dropout, AdamW with cosine decay, an EMA copy at rate 0.001 that is sampled from), N candidates
    ranked by the target critic's min."""

    name = "idql"
    choices = (
        "DDPM BC (VP schedule, T steps, IDQL's sampler with the box clip every step), LN-ResNet noise model "
        "with Fourier time features and dropout 0.1, AdamW with cosine decay, sampled from its EMA (0.001); "
        "Q toward G + gamma^n V(s'), V by expectile regression on Q_target (in-sample); inference: argmax of "
        "the target critic over num_samples candidates"
    )

    def make_traits(self) -> Traits:
        return Traits(
            bootstraps_from="value",
            actor_tau=IDQL_ACTOR_TAU,
            deployed="actor target",
            ranks_at_inference=True,
            steps_at_inference=self.cfg.diffusion_steps,
            # 1 / sqrt(abar_T): each step divides by sqrt(alpha_t), so an error in the first steps' x grows by
            # their product (12.5 at T = 5)
            rounding_gain=float(1.0 / np.sqrt(np.prod(1.0 - vp_schedule(self.cfg.diffusion_steps)))),
        )

    @property
    def net(self):
        hidden = self.cfg.actor_hidden
        return IDQLNoiseNet(width=hidden[0], blocks=len(hidden), outputs=self.act_dim)

    def actor_optimizer(self):
        import optax  # (the train extra)

        return clipped(self.cfg, optax.adamw(optax.cosine_decay_schedule(self.cfg.lr, IDQL_DECAY_STEPS)))

    def noise_shape(self):
        return (self.cfg.num_samples, self.cfg.diffusion_steps, self.act_dim)

    def candidates(self, params, obs, noise):
        """(B, obs), (B, N, T, A) -> (B, N, A): N samples of the BC diffusion policy per observation."""
        return ddpm_sample(self.field(params), per_candidate(obs, noise.shape[1]), noise, self.cfg.diffusion_steps)

    def scored(self, params, obs, noise, q):
        cand = self.candidates(params, obs, noise)
        return cand, q(per_candidate(obs, cand.shape[1]), cand)

    def act(self, params, obs, noise, q=None):
        return select_best(*self.scored(params, obs, noise, q))

    def loss(self, params, batch, inputs: LossInputs):
        key = inputs.key
        k_drop, k_ddpm = jax.random.split(key)
        net = self.net

        def train_field(obs, x, t):
            return net.apply({"params": params}, obs, x, t, train=True, rngs={"dropout": k_drop})

        loss = ddpm_loss(train_field, batch["observations"], batch["actions"], k_ddpm, self.cfg.diffusion_steps)
        return loss, {"actor_bc_loss": loss}
