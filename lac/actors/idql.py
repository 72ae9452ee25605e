"""IDQL (Hansen-Estruch et al., 2023): a DDPM BC policy; act by drawing N candidates and keeping the best by Q."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lac.actors import Generative, clip_action


def vp_schedule(steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> np.ndarray:
    """Variance-preserving betas for a T-step DDPM (the discretised VP SDE of Diffusion-QL/IDQL)."""
    t = np.arange(1, steps + 1)
    alpha = np.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / steps**2)
    return (1.0 - alpha).astype(np.float32)


def ddpm_loss(eps_model, obs, actions, key, steps: int):
    """DDPM BC: E_t,eps || eps_theta(s, sqrt(abar_t) a + sqrt(1 - abar_t) eps, t) - eps ||^2."""
    abar = jnp.asarray(np.cumprod(1.0 - vp_schedule(steps)))
    kt, ke = jax.random.split(key)
    t = jax.random.randint(kt, (*actions.shape[:-1], 1), 0, steps)  # index of t = 1..T
    eps = jax.random.normal(ke, actions.shape)
    a_bar = abar[t]
    x_t = jnp.sqrt(a_bar) * actions + jnp.sqrt(1.0 - a_bar) * eps
    return jnp.mean((eps_model(obs, x_t, (t + 1) / steps) - eps) ** 2)


def ddpm_sample(eps_model, obs, noise, steps: int):
    """Ancestral DDPM sampling, x0 clipped to the box each step; ``noise[..., 0, :]`` is x_T, the rest the
    per-step noise z_T..z_2 (the last step adds none)."""
    betas = vp_schedule(steps)
    alphas, abar = 1.0 - betas, np.cumprod(1.0 - betas)
    x = step_noise(noise, 0)
    for i in reversed(range(steps)):  # i = t - 1
        abar_prev = abar[i - 1] if i > 0 else 1.0
        eps = eps_model(obs, x, jnp.zeros_like(x[..., :1]) + (i + 1) / steps)
        x0 = clip_action((x - np.sqrt(1.0 - abar[i]) * eps) / np.sqrt(abar[i]))
        c0 = betas[i] * np.sqrt(abar_prev) / (1.0 - abar[i])
        ct = (1.0 - abar_prev) * np.sqrt(alphas[i]) / (1.0 - abar[i])
        x = float(c0) * x0 + float(ct) * x
        if i > 0:
            var = betas[i] * (1.0 - abar_prev) / (1.0 - abar[i])
            x = x + float(np.sqrt(var)) * step_noise(noise, steps - i)
    return clip_action(x)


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


class IDQL(Generative):
    """In-sample critic (IQL's expectile value); the actor is pure BC; the critic chooses at inference."""

    name = "idql"
    choices = (
        "DDPM BC (VP schedule); Q toward G + gamma^n V(s'), V by expectile regression on Q_target "
        "(in-sample); inference: argmax of the target critic over num_samples candidates"
    )
    in_sample = True
    critic_at_inference = True

    @property
    def steps_at_inference(self):
        return self.cfg.diffusion_steps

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

    def loss(self, params, target_params, batch, key, q, adv, step=None):
        loss = ddpm_loss(self.field(params), batch["observations"], batch["actions"], key, self.cfg.diffusion_steps)
        return loss, {"actor_bc_loss": loss}
