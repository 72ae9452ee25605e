"""Where an evaluation's time goes, and what stepping environments side by side saves, measured in one process.

For each zoo policy (default: the scene LAC-S entry and the puzzle FQL entry) it prints the time of one
environment step and of one batch-1 policy call (the runtime's ONNX policy), then the wall time of the same
seeded episodes evaluated serially (one policy call per step of each episode) and batched
(``evaluate(..., envs=N)``: N environments, one policy call per step for all of them), their ratio, and whether
the episodes' outcomes are the serial ones (a deterministic policy's must be; a generative one draws its noise
per call, so its episodes differ).

    python benchmarks/eval_time.py [--episodes 10] [--policies zoo:scene-task1/lac-s,zoo:puzzle-3x3-task1/fql]
"""

import argparse
import resource
import time

import numpy as np

import lac
from lac.core.evaluate import evaluate, make_env


def per_call(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--policies", default="zoo:scene-task1/lac-s,zoo:puzzle-3x3-task1/fql")
    args = ap.parse_args()
    for name in args.policies.split(","):
        policy = lac.load(name, seed=0)
        env_id = policy.metadata["env_id"]
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        env = make_env(env_id)
        build = time.perf_counter() - t
        obs, _ = env.reset(seed=0)
        obs = np.asarray(obs, np.float32)
        action = policy.act(obs)
        step_s = per_call(lambda e=env, a=action: e.step(a), 200)
        act_s = per_call(lambda p=policy, o=obs: p.act(o), 2000)
        print(f"{name} ({env_id}): env build {build:.2f} s, env step {1e3 * step_s:.2f} ms, policy call at "
              f"batch 1 {1e6 * act_s:.0f} us ({100 * act_s / (act_s + step_s):.1f}% of a step)")  # fmt: skip
        t = time.perf_counter()
        serial = evaluate(lac.load(name, seed=0).act, env_id, args.episodes, seed=0, per_episode=True)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        batched = evaluate(lac.load(name, seed=0).act, env_id, args.episodes, seed=0, per_episode=True,
                           envs=args.episodes)  # fmt: skip
        t_batched = time.perf_counter() - t
        rss = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
        same = (
            serial["episode_success"] == batched["episode_success"]
            and serial["episode_return"] == batched["episode_return"]
        )
        print(f"  {args.episodes} episodes: serial {t_serial:.1f} s, batched over {args.episodes} envs "
              f"{t_batched:.1f} s (environments built inside), serial / batched {t_serial / t_batched:.2f}x; "
              f"success {100 * serial['success']:.0f}% / {100 * batched['success']:.0f}%, episodes "
              f"{'identical' if same else 'differ'}; peak memory grew {rss:.0f} MiB")  # fmt: skip


if __name__ == "__main__":
    main()
