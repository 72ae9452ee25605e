"""Where a ``lac-s`` update's time goes: the step's parts, and the per-op cost of its pieces, in one process.

    python benchmarks/update_profile.py [--preset lac-s] [--reps 20]

Two views, both jitted on this machine's CPU at the update's shapes (batch 256, puzzle-3x3):

1. **The step's parts** (each its own jitted function, the median of ``--reps`` calls): the n-step
   target (target actor and target critic forward on s_{t+n}), the critic's loss with its gradient,
   the actor's loss with its gradient (actor forward, critic forward, critic backward to the action,
   actor backward), the two Adam updates with the Polyak averages, and the whole update as it trains.
2. **Per-op costs** of the pieces the critic is made of, each timed alone at its shape (applied 50 times
   in one jitted loop, so no dispatch is counted) and multiplied by how often one update runs it: the
   256x256 dense layers (forward; backward as two matmuls of the same size), LayerNorm and ReLU forward
   and backward, the two-hot projection and the log-softmax cross-entropy over 51 atoms.
   Their sum against the measured step says what the rest (fusion,
   memory traffic, the optimiser) costs.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from lac.algo import losses
from lac.algo.actors.base import LossInputs
from lac.algo.agent import LAC
from lac.config import make_config

OBS, ACT, B = 55, 5, 256


def median_ms(fn, *args, reps: int = 20) -> float:
    out = fn(*args)
    jax.block_until_ready(out)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def batch(rng):
    return {
        "observations": jnp.asarray(rng.normal(size=(B, OBS)), jnp.float32),
        "actions": jnp.asarray(rng.uniform(-1, 1, (B, ACT)), jnp.float32),
        "returns": -jnp.asarray(rng.uniform(0, 30, B), jnp.float32),
        "next_observations": jnp.asarray(rng.normal(size=(B, OBS)), jnp.float32),
        "discounts": jnp.full(B, 0.98, jnp.float32),
    }


def parts(agent: LAC, state, b, key, reps: int) -> dict[str, float]:
    cs, fam = agent.critic_side, agent.family
    obs, actions = b["observations"], b["actions"]
    y = jax.jit(lambda s, bb: agent.target(s, bb, s.value_params, key))(state, b)

    target = jax.jit(lambda s, bb: agent.target(s, bb, s.value_params, key))
    critic = jax.jit(jax.value_and_grad(cs.loss, has_aux=True))

    def actor_step(s):
        q = lambda o, a: agent.q_value(s.critic_params, o, a)  # noqa: E731
        inputs = LossInputs(q=q, key=key, target_params=s.actor_target, step=s.step)
        return jax.value_and_grad(lambda p: fam.loss(p, b, inputs), has_aux=True)(s.actor_params)

    actor = jax.jit(actor_step)
    opt = agent.optimizer()
    (_, _), c_grads = critic(state.critic_params, obs, actions, y)
    (_, _), a_grads = actor(state)

    def optimise(s, cg, ag):
        cu, co = opt.update(cg, s.critic_opt, s.critic_params)
        cp = optax.apply_updates(s.critic_params, cu)
        au, ao = opt.update(ag, s.actor_opt, s.actor_params)
        ap = optax.apply_updates(s.actor_params, au)
        return (
            cp,
            co,
            ap,
            ao,
            losses.polyak(s.critic_target, cp, agent.cfg.tau),
            losses.polyak(s.actor_target, ap, agent.cfg.tau),
        )

    update = jax.jit(agent.update)
    return {
        "n-step target (target actor + target critic forward)": median_ms(target, state, b, reps=reps),
        "critic loss + gradient": median_ms(critic, state.critic_params, obs, actions, y, reps=reps),
        "actor loss + gradient (through the critic)": median_ms(actor, state, reps=reps),
        "Adam x2 + Polyak x2": median_ms(jax.jit(optimise), state, c_grads, a_grads, reps=reps),
        "whole update (as trained)": median_ms(update, state, b, reps=reps),
    }


def chained_ms(step, init, n: int = 50, reps: int = 5) -> float:
    """ms per application of ``step``, applied ``n`` times in one jitted loop (no per-call dispatch in it)."""
    loop = jax.jit(lambda c: jax.lax.fori_loop(0, n, lambda i, c: step(c), c))
    return median_ms(loop, init, reps=reps) / n


def per_op(cfg, reps: int) -> list[tuple[str, int, float]]:
    """(piece, times per update, ms each); each piece chained in a loop so its cost is the op's alone."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    w = cfg.critic_width
    x = jax.random.normal(k1, (B, w), jnp.float32)
    wm = jax.random.normal(k2, (w, w), jnp.float32) / np.sqrt(w)  # keeps the activations' scale along the chain
    g = jax.random.normal(k3, (B, w), jnp.float32)
    ln_scale, ln_bias = jnp.ones(w), jnp.zeros(w)

    def block(h):  # a residual sub-layer's LayerNorm and ReLU (the Dense is timed on its own)
        m = h.mean(-1, keepdims=True)
        v = ((h - m) ** 2).mean(-1, keepdims=True)
        return jax.nn.relu((h - m) * jax.lax.rsqrt(v + 1e-6) * ln_scale + ln_bias)

    _, block_vjp = jax.vjp(block, x)
    support = jnp.linspace(-1800.0, 0.0, cfg.num_atoms)
    yv = -jnp.abs(jax.random.normal(k1, (B,))) * 500
    logits = jax.random.normal(k2, (B, cfg.num_atoms))

    def ce_grad(lg):
        return jax.grad(lambda z: -(jax.nn.log_softmax(z) * losses.two_hot(yv, support)).sum(-1).mean())(lg)

    layers = cfg.critic_blocks * cfg.critic_sublayers  # the residual blocks' 256x256 sub-layers
    # critic passes per update: the target's forward; the loss's forward and backward (input and weight grads);
    # the actor loss's forward and backward to the action (input grads only)
    fwd, bwd_full, bwd_input = 3, 1, 1
    return [
        ("dense 256x256 forward", layers * fwd, chained_ms(lambda c: c @ wm, x, reps=reps)),
        (
            "dense 256x256 backward, input + weight grads",
            layers * bwd_full,
            chained_ms(lambda c: (c[0] @ wm.T, c[1] + x.T @ c[0]), (g, jnp.zeros((w, w))), reps=reps),
        ),
        ("dense 256x256 backward, input grad only", layers * bwd_input, chained_ms(lambda c: c @ wm.T, g, reps=reps)),
        ("LayerNorm + ReLU forward", (layers + 1) * fwd, chained_ms(block, x, reps=reps)),
        (
            "LayerNorm + ReLU backward",
            (layers + 1) * (bwd_full + bwd_input),
            chained_ms(lambda c: block_vjp(c)[0], g, reps=reps),
        ),
        ("two-hot projection + log-softmax cross-entropy gradient", 1, chained_ms(ce_grad, logits, reps=reps)),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="lac-s")
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    cfg = make_config(args.preset, env="puzzle-3x3-play-singletask-task1-v0")
    agent = LAC(cfg, OBS, ACT, -1800.0, 0.0)
    state = agent.init(0)
    b = batch(np.random.default_rng(0))
    print(f"jax {jax.__version__} on {jax.devices()[0]}; {args.preset}, batch {B}, obs {OBS}, act {ACT}")
    p = parts(agent, state, b, jax.random.PRNGKey(3), args.reps)
    whole = p["whole update (as trained)"]
    print("\n| part of the update | ms | share of the whole |\n| --- | --- | --- |")
    for name, ms in p.items():
        print(f"| {name} | {ms:.1f} | {ms / whole:.2f} |")
    rows = per_op(cfg, args.reps)
    total = sum(n * ms for _, n, ms in rows)
    print("\n| piece | per update | ms each | ms per update | share of the whole |\n| --- | --- | --- | --- | --- |")
    for name, n, ms in rows:
        print(f"| {name} | {n} | {ms:.3f} | {n * ms:.1f} | {n * ms / whole:.2f} |")
    print(f"| **sum of the pieces** | | | {total:.1f} | {total / whole:.2f} |")


if __name__ == "__main__":
    main()
