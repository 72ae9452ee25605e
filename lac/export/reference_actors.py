"""Untrained reference actors with the inference structure of Table 4's baselines.

Latency depends on structure, not weights: each graph has the step count and compute of the
method's inference (MLP size, denoising / integration steps, candidate sampling and critic
selection). Noise is an input of the graph (``noise[N, K, act_dim]``), drawn outside the timed call,
so no backend can constant-fold it away. Every field is a field of `ReferenceSpec`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.core.scope import VariableDict

from lac.algo.networks import MLP
from lac.export.converters import onnx_from_jax, tflite_from_jax


@dataclass(frozen=True)
class ReferenceSpec:
    name: str
    actor: str  # the "Actor (inference)" column of Table 4
    kind: str  # deterministic | gaussian | diffusion | flow | onestep
    steps: int = 1  # denoising / Euler steps
    candidates: int = 1  # sampled actions scored by a critic (IDQL, IFQL)
    hidden: tuple[int, ...] = (512, 512, 512, 512)
    critic_hidden: tuple[int, ...] = (512, 512, 512, 512)

    @property
    def noise_shape(self) -> tuple[int, int] | None:
        """(candidates, draws) of noise vectors the graph consumes, or None for a noise-free actor."""
        if self.kind == "diffusion":
            return (self.candidates, self.steps + 1)  # initial sample + one per DDPM step
        if self.kind in ("flow", "onestep"):
            return (self.candidates, 1)
        return None


# Table 4's baselines. Candidate counts follow the original methods: IDQL samples 32 actions and
# picks one with its critic; IFQL (FQL paper) samples 32 as well.
BASELINES: dict[str, ReferenceSpec] = {
    s.name: s
    for s in [
        ReferenceSpec("IQL", "Gaussian, 1 step", "gaussian"),
        ReferenceSpec("ReBRAC", "Deterministic, 1 step", "deterministic"),
        ReferenceSpec("IDQL", "Diffusion, 10 steps", "diffusion", steps=10, candidates=32),
        ReferenceSpec("SRPO", "Diffusion, 1 step", "deterministic"),
        ReferenceSpec("CAC", "Distilled Diffusion, 1 step", "onestep"),
        ReferenceSpec("FBRAC", "Flow, 10 steps", "flow", steps=10),
        ReferenceSpec("FAWAC", "Flow, 10 steps", "flow", steps=10),
        ReferenceSpec("IFQL", "Flow, 10 steps", "flow", steps=10, candidates=32),
        ReferenceSpec("FQL", "Distilled Flow, 1 step", "onestep"),
    ]
}
LAC_REFERENCES: dict[str, ReferenceSpec] = {
    "LAC-S": ReferenceSpec("LAC-S", "Det. [256]x2", "deterministic", hidden=(256, 256)),
    "LAC-L": ReferenceSpec("LAC-L", "Det. [512]x4", "deterministic", hidden=(512, 512, 512, 512)),
}


def _apply(net: nn.Module, params: VariableDict, x: jax.Array) -> jax.Array:
    """``net.apply`` without mutable collections, which returns the output alone (flax types it as the output or
    an ``(output, variables)`` pair)."""
    return cast(jax.Array, net.apply(params, x))


def build(
    spec: ReferenceSpec, obs_dim: int, act_dim: int, batch: int = 1, seed: int = 0
) -> tuple[Callable[..., jax.Array], tuple[np.ndarray, ...]]:
    """``(fn, example_inputs)``: ``fn(obs[B, obs_dim], noise?) -> action[B, act_dim]``, random weights.

    ``noise`` has shape ``[B * candidates, draws, act_dim]``.
    """
    k_actor, k_critic = jax.random.split(jax.random.PRNGKey(seed))
    obs = np.zeros((batch, obs_dim), np.float32)
    if spec.kind in ("deterministic", "gaussian"):
        net = MLP(spec.hidden, act_dim * (2 if spec.kind == "gaussian" else 1))
        params = net.init(k_actor, obs)

        def det_fn(o: jax.Array) -> jax.Array:
            out = _apply(net, params, o)
            return jnp.tanh(out[:, :act_dim])  # Gaussian: the mean action (deterministic evaluation)

        return det_fn, (obs,)

    assert spec.noise_shape is not None, f"a {spec.kind} actor consumes noise"
    n, k = spec.noise_shape
    net = MLP(spec.hidden, act_dim)
    params = net.init(k_actor, jnp.zeros((1, obs_dim + act_dim + 1)))
    critic = MLP(spec.critic_hidden, 1)
    cparams = critic.init(k_critic, jnp.zeros((1, obs_dim + act_dim))) if n > 1 else None
    betas = np.linspace(1e-4, 0.1, max(spec.steps, 1)).astype(np.float32)
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)

    def network(o_rep: jax.Array, a: jax.Array, t: float) -> jax.Array:
        t_col = jnp.full((a.shape[0], 1), t, jnp.float32)
        return _apply(net, params, jnp.concatenate([o_rep, a, t_col], axis=-1))

    def fn(o: jax.Array, noise: jax.Array) -> jax.Array:
        b = o.shape[0]
        o_rep = jnp.repeat(o, n, axis=0)  # [B * N, obs_dim]
        a = noise[:, 0, :]
        if spec.kind == "onestep":  # distilled: one forward from noise to action
            a = network(o_rep, a, 0.0)
        elif spec.kind == "flow":  # Euler integration of the learned velocity field
            dt = 1.0 / spec.steps
            for i in range(spec.steps):
                a = a + dt * network(o_rep, a, i * dt)
        else:  # DDPM ancestral sampling
            for i in reversed(range(spec.steps)):
                eps = network(o_rep, a, i / spec.steps)
                a = (a - betas[i] / np.sqrt(1 - alpha_bars[i]) * eps) / np.sqrt(alphas[i])
                if i > 0:
                    a = a + np.sqrt(betas[i]) * noise[:, spec.steps - i, :]
        a = jnp.clip(a, -1.0, 1.0)
        if n > 1:  # score the candidates with the critic, keep the best per observation
            assert cparams is not None, "the critic is built when there are candidates"
            q = _apply(critic, cparams, jnp.concatenate([o_rep, a], axis=-1)).reshape(b, n)
            best = jnp.argmax(q, axis=1)
            a = jnp.take_along_axis(a.reshape(b, n, act_dim), best[:, None, None], axis=1)[:, 0, :]
        return a

    return fn, (obs, np.zeros((batch * n, k, act_dim), np.float32))


def with_fields(spec: ReferenceSpec, **changes) -> ReferenceSpec:
    return dataclasses.replace(spec, **{k: v for k, v in changes.items() if v is not None})


def input_names(example_inputs: tuple) -> list[str]:
    return ["observation", "noise"][: len(example_inputs)]


def to_onnx_bytes(fn: Callable, example_inputs: tuple, opset: int = 20) -> bytes:
    """Export a reference graph with the same exporter and opset as LAC actors (one Gelu node per layer)."""
    return onnx_from_jax(
        fn, [x.shape for x in example_inputs], input_names(example_inputs), opset=opset, model_name="reference_actor"
    )


def to_tflite_bytes(fn: Callable, example_inputs: tuple) -> bytes:
    """Static shapes (batch 1 under the protocol), as LAC's own TFLite artifacts."""
    return tflite_from_jax(fn, [x.shape for x in example_inputs], input_names(example_inputs))
