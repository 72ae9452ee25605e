"""Networks (flax.linen): the ResMLP categorical critic (eq. 8-9) and the one plain MLP (the actors, other critics)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class ResidualBlock(nn.Module):
    """g_b(x) = x + f_b(x), f_b = (ReLU . LN . Dense)^L (eq. 8)."""

    width: int
    sublayers: int

    @nn.compact
    def __call__(self, x):
        h = x
        for _ in range(self.sublayers):
            h = nn.relu(nn.LayerNorm()(nn.Dense(self.width)(h)))
        return x + h


class ResMLPCritic(nn.Module):
    """concat(s, a) -> Dense(d) -> B residual blocks (eq. 9) -> LayerNorm -> Dense(outputs)."""

    width: int = 256
    blocks: int = 8
    sublayers: int = 4
    outputs: int = 51  # atoms (categorical) or 1 (MSE)

    @nn.compact
    def __call__(self, obs, action=None):
        x = nn.Dense(self.width)(obs if action is None else jnp.concatenate([obs, action], axis=-1))
        for _ in range(self.blocks):
            x = ResidualBlock(self.width, self.sublayers)(x)
        return nn.Dense(self.outputs)(nn.LayerNorm()(x))


def glorot(scale: float = 1.0):
    """The FQL repository's ``default_init``: variance scaling on fan_avg, uniform (Glorot-uniform at scale 1)."""
    return nn.initializers.variance_scaling(scale, "fan_avg", "uniform")


LECUN = nn.initializers.lecun_normal()  # flax's default kernel initialiser


def mish(x):
    """x tanh(softplus(x)) (IDQL's and CAC's activation)."""
    return x * jnp.tanh(nn.softplus(x))


KERNELS = ("lecun", "glorot", "torch")  # flax's default; the FQL and IDQL codes'; PyTorch's Linear (CAC's code)


class MLP(nn.Module):
    """The one plain network: ``[Dense -> activation (-> LayerNorm)]`` per hidden width, then ``Dense(outputs)``
    (``-> tanh`` with ``squash``), over the concatenated inputs.

    As configured here it is LAC's light actor (GELU, lecun-normal kernels, ``squash``), ReBRAC's (the FQL
    repository's Gaussian actor's mean: Glorot-uniform kernels, the last at ``final_scale`` 0.01, ``squash``),
    the generative actors' networks (GELU, no squashing), TD3+BC's critic (ReLU), the FQL repository's value
    MLP (GELU then LayerNorm) and CAC's critic (Mish, PyTorch's kernels): ``make_critic``, ``make_actor`` and the
    families build it."""

    hidden: Sequence[int]
    outputs: int
    activation: str = "gelu"  # gelu, relu or mish
    layer_norm: bool = False  # LayerNorm after each hidden activation
    kernels: str = "lecun"  # lecun, glorot or torch (KERNELS)
    final_scale: float = 0.0  # > 0: the last kernel's Glorot scale (the hidden ones Glorot at 1), whatever kernels
    squash: bool = False  # tanh on the output (a deterministic actor's action in [-1, 1])

    @nn.compact
    def __call__(self, *inputs):
        x = inputs[0] if len(inputs) == 1 else jnp.concatenate(inputs, axis=-1)
        init = {"glorot": glorot(), "torch": TORCH_INIT}.get(self.kernels, LECUN)
        last = init
        if self.final_scale > 0:
            init, last = glorot(), glorot(self.final_scale)
        # looked up at each call, not kept at import: the ONNX converter replaces nn.gelu while it traces (one Gelu
        # node, not its arithmetic)
        act = {"gelu": nn.gelu, "relu": nn.relu, "mish": mish}[self.activation]
        for h in self.hidden:
            x = act(nn.Dense(h, kernel_init=init)(x))
            if self.layer_norm:
                x = nn.LayerNorm()(x)
        x = nn.Dense(self.outputs, kernel_init=last)(x)
        return jnp.tanh(x) if self.squash else x


class Actor(MLP):
    """The deterministic families' actor, ``tanh(MLP(s))`` (``make_actor``): an MLP under the name its role gives
    it in traced graphs (a TFLite artifact's tensor names carry it)."""


class MLPCritic(MLP):
    """A plain critic (``make_critic``: TD3+BC's, the FQL repository's value MLP, CAC's): an MLP under its role's
    name, as `Actor`."""


class FourierTime(nn.Module):
    """IDQL's learnable Fourier features of the time index: [cos(2 pi t W^T), sin(2 pi t W^T)], W ~ N(0, 0.2^2)."""

    size: int = 64

    @nn.compact
    def __call__(self, t):
        w = self.param("kernel", nn.initializers.normal(0.2), (self.size // 2, t.shape[-1]), jnp.float32)
        f = 2 * jnp.pi * t @ w.T
        return jnp.concatenate([jnp.cos(f), jnp.sin(f)], axis=-1)


class IDQLNoiseNet(nn.Module):
    """IDQL's noise model (its code's DDPM with the LN-ResNet): the time index through Fourier features and a
    [128, 128] Mish MLP, concatenated with (x, s); Dense(width) -> ``blocks`` x [Dropout -> LayerNorm ->
    Dense(4 width) -> Mish -> Dense(width)] + residual -> Mish -> Dense(outputs). Glorot-uniform kernels where
    the source sets them (the input, output and time MLP), flax's default in the blocks, as there."""

    width: int
    blocks: int
    outputs: int
    dropout: float = 0.1

    @nn.compact
    def __call__(self, obs, x, t, train: bool = False):
        xavier = nn.initializers.xavier_uniform()
        c = FourierTime()(t)
        c = nn.Dense(128, kernel_init=xavier)(c)
        c = nn.Dense(128, kernel_init=xavier)(mish(c))
        h = nn.Dense(self.width, kernel_init=xavier)(jnp.concatenate([x, obs, c], axis=-1))
        for _ in range(self.blocks):
            r = nn.Dropout(self.dropout, deterministic=not train)(h)
            r = nn.Dense(self.width)(mish(nn.Dense(4 * self.width)(nn.LayerNorm()(r))))
            h = h + r
        return nn.Dense(self.outputs, kernel_init=xavier)(mish(h))


TORCH_INIT = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")  # PyTorch Linear: U(+-1/sqrt(fan_in))


def sinusoidal(t, dim: int = 16):
    """Diffusion-QL's SinusoidalPosEmb: [sin(t f), cos(t f)], f_k = 10000^(-k / (dim/2 - 1)), k < dim/2."""
    half = dim // 2
    f = jnp.exp(jnp.arange(half) * -(jnp.log(10000.0) / (half - 1)))
    arg = t * f  # (..., 1) * (half,)
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


class CACNet(nn.Module):
    """CAC's consistency network (its agents/model.py MLP): sigma through a sinusoidal embedding (16) and
    Linear(32) -> Mish -> Linear(16); concat(x, t, s) -> [Linear -> Mish] x len(hidden) -> Linear(outputs).
    PyTorch's kernel initialisation (biases start at zero here, uniform there)."""

    hidden: Sequence[int]
    outputs: int

    @nn.compact
    def __call__(self, obs, x, sigma):
        t = nn.Dense(16, kernel_init=TORCH_INIT)(mish(nn.Dense(32, kernel_init=TORCH_INIT)(sinusoidal(sigma))))
        h = jnp.concatenate([x, t, obs], axis=-1)
        for width in self.hidden:
            h = mish(nn.Dense(width, kernel_init=TORCH_INIT)(h))
        return nn.Dense(self.outputs, kernel_init=TORCH_INIT)(h)


def make_critic(cfg, outputs: int | None = None, ensemble: int | None = None) -> nn.Module:
    """The configured critic backbone (``outputs``: atoms or 1 by default; 1 for a state-value head).

    With ``critic_ensemble`` > 1 the members are stacked on a leading axis (``nn.vmap``), each its
    own initialisation; the output gains that axis.
    """
    if outputs is None:
        outputs = cfg.num_atoms if cfg.critic_loss == "categorical" else 1
    module: type[nn.Module]
    if cfg.critic == "resmlp":
        module, kwargs = ResMLPCritic, dict(width=cfg.critic_width, blocks=cfg.critic_blocks)
        kwargs.update(sublayers=cfg.critic_sublayers, outputs=outputs)
    else:  # mlp: TD3+BC's (ReLU); mlp_ln: the FQL repository's value MLP; mlp_mish: CAC's
        activation = {"mlp": "relu", "mlp_ln": "gelu", "mlp_mish": "mish"}[cfg.critic]
        module, kwargs = MLPCritic, dict(hidden=(cfg.critic_width,) * cfg.critic_depth, outputs=outputs)
        kwargs.update(activation=activation, layer_norm=cfg.critic == "mlp_ln", kernels=cfg.critic_init)
    ensemble = cfg.critic_ensemble if ensemble is None else ensemble
    if ensemble == 1:
        return module(**kwargs)
    stacked = nn.vmap(
        module, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None, out_axes=0, axis_size=ensemble
    )
    return stacked(**kwargs)


def make_actor(cfg, action_dim: int, final_scale: float = 0.0) -> Actor:
    """The deterministic families' actor, ``tanh(MLP(s))``: LAC's (GELU, lecun-normal), or ReBRAC's as the FQL
    repository builds it (Glorot-uniform, the last kernel at ``final_scale`` 0.01)."""
    return Actor(tuple(cfg.actor_hidden), action_dim, final_scale=final_scale, squash=True)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
