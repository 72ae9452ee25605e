"""Update-step throughput against this machine's matmul rate, measured in one process.

Prints, for lac-s, lac-l and td3bc (or any presets, e.g. the families' fql, fql+lac, ...): steps/s of the
jitted update (Algorithm 1, batch 256, puzzle-3x3
shapes), the FLOPs per step (XLA's cost analysis of the compiled step, and a count of the dense
layers' multiply-adds), the GFLOP/s a 256x256x256 float32 matmul reaches here, and the ratio.

    python benchmarks/update_step.py [--steps 30] [--presets lac-s,lac-l,td3bc]
    python benchmarks/update_step.py --fused 8 --presets td3bc,lac-s     # K = 1 against K fused updates per call
    python benchmarks/update_step.py --seeds 2 --presets td3bc,lac-s     # one seed against 2 vmapped seeds

With ``--fused K`` it prints instead, per preset, the steps/s of one update per call (``updates_per_call = 1``)
and of K updates per call (``lax.scan`` over K stacked batches, ``updates_per_call = K``), and their ratio, timed
in turn in this process.
"""

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from lac.algo.agent import LAC
from lac.config import make_config
from lac.data.dataset import random_batch

OBS, ACT, B = 55, 5, 256


def dense_flops(cfg) -> float:
    """2 * multiply-adds of the dense layers in one update (forward = 1, backward = 2 units); the
    deterministic family only (the generative ones: XLA's count)."""
    if cfg.family != "deterministic":
        return float("nan")
    w = cfg.critic_width
    if cfg.critic == "resmlp":
        critic = (OBS + ACT) * w + cfg.critic_blocks * cfg.critic_sublayers * w * w + w * cfg.num_atoms
    else:
        critic = (
            (OBS + ACT) * w
            + (cfg.critic_depth - 1) * w * w
            + w * (cfg.num_atoms if cfg.critic_loss == "categorical" else 1)
        )
    dims = [OBS, *cfg.actor_hidden, ACT]
    actor = sum(a * b for a, b in itertools.pairwise(dims))
    # target: actor + critic forward; critic loss: forward + backward (input and weight grads);
    # actor loss: actor forward, critic forward, critic backward to the input only, actor backward.
    macs = B * ((actor + critic) + 3 * critic + (actor + critic + critic + 2 * actor))
    return 2.0 * macs


def batch(rng, next_actions: bool = False):
    """A batch of the sampler's shapes; ``next_actions`` adds the dataset action at s_{t+n} (ReBRAC's penalty)."""
    return random_batch(rng, B, OBS, ACT, max_return=30.0, discount=0.98, next_actions=next_actions)


def time_update(preset: str, steps: int) -> tuple[float, float, float]:
    cfg = make_config(preset, env="puzzle-3x3-play-singletask-task1-v0")
    agent = LAC(cfg, OBS, ACT, -1800.0, 0.0)
    state = agent.init(0)
    b = batch(np.random.default_rng(0), agent.family.traits.needs_next_actions)
    compiled = jax.jit(agent.update).lower(state, b).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    xla_flops = float(cost.get("flops", float("nan")))
    update = agent.jit_update()
    for _ in range(3):
        state, _ = update(state, b)
    jax.block_until_ready(state)
    t = time.perf_counter()
    for _ in range(steps):
        state, _ = update(state, b)
    jax.block_until_ready(state)
    return steps / (time.perf_counter() - t), xla_flops, dense_flops(cfg)


def time_fused(preset: str, steps: int, k: int, rounds: int = 3) -> tuple[float, float]:
    """Steps/s of one update per call and of ``k`` updates per call (the same batch each step), best of
    ``rounds`` rounds taken in turn."""
    cfg = make_config(preset, env="puzzle-3x3-play-singletask-task1-v0")
    agent = LAC(cfg, OBS, ACT, -1800.0, 0.0)
    b = batch(np.random.default_rng(0), agent.family.traits.needs_next_actions)
    stacked = {key: np.stack([v] * k) for key, v in b.items()}
    one, fused = agent.jit_update(), agent.jit_fused_update()
    s1, sk = agent.init(0), agent.init(0)
    s1, _ = one(s1, b)
    sk, _ = fused(sk, stacked)
    jax.block_until_ready((s1, sk))
    calls = max(1, steps // k)
    best1 = bestk = 0.0
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(calls * k):
            s1, _ = one(s1, b)
        jax.block_until_ready(s1)
        best1 = max(best1, calls * k / (time.perf_counter() - t))
        t = time.perf_counter()
        for _ in range(calls):
            sk, _ = fused(sk, stacked)
        jax.block_until_ready(sk)
        bestk = max(bestk, calls * k / (time.perf_counter() - t))
    return best1, bestk


def time_seeds(preset: str, steps: int, n: int, rounds: int = 3) -> tuple[float, float]:
    """Steps/s of one seed's update and seed-steps/s of ``n`` seeds as one vmapped state (``lac train --seeds``),
    best of ``rounds`` rounds taken in turn."""
    cfg = make_config(preset, env="puzzle-3x3-play-singletask-task1-v0")
    agent = LAC(cfg, OBS, ACT, -1800.0, 0.0)
    rng = np.random.default_rng(0)
    b = batch(rng, agent.family.traits.needs_next_actions)
    stacked_b = {key: np.stack([v] * n) for key, v in b.items()}
    one = agent.jit_update()
    many = jax.jit(jax.vmap(agent.update), donate_argnums=(0,))
    s1 = agent.init(0)
    sn = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[agent.init(i) for i in range(n)])
    s1, _ = one(s1, b)
    sn, _ = many(sn, stacked_b)
    jax.block_until_ready((s1, sn))
    best1 = bestn = 0.0
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(steps):
            s1, _ = one(s1, b)
        jax.block_until_ready(s1)
        best1 = max(best1, steps / (time.perf_counter() - t))
        t = time.perf_counter()
        for _ in range(steps):
            sn, _ = many(sn, stacked_b)
        jax.block_until_ready(sn)
        bestn = max(bestn, n * steps / (time.perf_counter() - t))
    return best1, bestn


def matmul_gflops(reps: int = 200) -> float:
    """GFLOP/s of 256x256x256 float32 matmuls, chained inside one jit call (no dispatch cost)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (256, 256), jnp.float32) / 16
    w = jax.random.normal(jax.random.PRNGKey(1), (256, 256), jnp.float32) / 16

    @jax.jit
    def chain(x):
        return jax.lax.fori_loop(0, reps, lambda i, x: x @ w, x)

    jax.block_until_ready(chain(a))
    best = 0.0
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(chain(a))
        best = max(best, reps * 2 * 256**3 / (time.perf_counter() - t) / 1e9)
    return best


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--presets", default="lac-s,lac-l,td3bc")
    p.add_argument("--fused", type=int, default=0, metavar="K", help="time K = 1 against K updates per call")
    p.add_argument("--seeds", type=int, default=0, metavar="N", help="time one seed against N vmapped seeds")
    args = p.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0]}; batch {B}, obs {OBS}, act {ACT}")
    if args.seeds:
        print(f"{'preset':9s} {'1 seed steps/s':>15s} {f'{args.seeds} seeds seed-steps/s':>22s} {'ratio':>6s}")
        for preset in args.presets.split(","):
            s1, sn = time_seeds(preset, args.steps, args.seeds)
            print(f"{preset:9s} {s1:15.2f} {sn:22.2f} {sn / s1:6.2f}")
        return
    if args.fused:
        print(f"{'preset':9s} {'K=1 steps/s':>12s} {f'K={args.fused} steps/s':>12s} {'ratio':>6s}")
        for preset in args.presets.split(","):
            s1, sk = time_fused(preset, args.steps, args.fused)
            print(f"{preset:9s} {s1:12.2f} {sk:12.2f} {sk / s1:6.2f}")
        return
    mm = matmul_gflops()
    print(f"matmul 256x256x256 f32: {mm:.1f} GFLOP/s")
    print(
        f"{'preset':9s} {'steps/s':>8s} {'ms/step':>8s} {'XLA GFLOP':>10s} {'dense GFLOP':>12s} "
        f"{'GFLOP/s':>8s} {'ratio':>6s}"
    )
    for preset in args.presets.split(","):
        sps, xla, dense = time_update(preset, args.steps)
        rate = (dense if dense == dense else xla) * sps / 1e9  # the dense count where there is one
        print(
            f"{preset:9s} {sps:8.2f} {1000 / sps:8.1f} {xla / 1e9:10.3f} {dense / 1e9:12.3f} "
            f"{rate:8.1f} {rate / mm:6.2f}"
        )
    mm2 = matmul_gflops()
    print(f"matmul again: {mm2:.1f} GFLOP/s (a large change means the machine was busy)")


if __name__ == "__main__":
    main()
