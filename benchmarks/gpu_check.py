"""The GPU check: what one GPU does with this project's training, measured in one process, written as one JSON.

Run it on a GPU machine with ``bash benchmarks/gpu_check.sh`` (docs/benchmarks.md, "The GPU check": which wheels a
bare machine needs and how to fetch them). No dataset travels: the update benchmarks use random batches of
puzzle-3x3's shapes, and the real run trains on a synthetic trajectory file shaped for Gymnasium's
``InvertedPendulum-v5`` (users' own data: ``--dataset FILE --eval-env ID``), which needs only gymnasium and mujoco.
Sections, each timed, each written to the JSON as soon as it is done (a section that fails records its error and
the next one runs):

1. **updates**: steps/s of the jitted update for each preset (default lac-s, lac-l, fql, td3bc) with one update
   per call and with K per call (``updates_per_call``, a ``lax.scan``), and their ratio;
2. **seeds**: S seeds of ``lac-s`` as one vmapped state (one call updates all of them), against one seed: seed-steps
   per second and the ratio;
3. **run**: a real ``lac train`` of ``lac-s`` (2,000 steps, an evaluation every 1,000, 5 episodes), then
   ``lac export`` to ONNX behind its parity gate, and the exported policy's batch-1 latency through ``lac.load``.

``--tiny`` shrinks everything (small networks, a few steps) for a dry run on a CPU; a test runs it so.

    python benchmarks/gpu_check.py --out DIR [--tiny] [--k 8] [--seeds 8] [--presets lac-s,lac-l,fql,td3bc]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # (a GPU: take memory as needed)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import jax.numpy as jnp
import numpy as np

OBS, ACT = 55, 5
TINY = dict(critic_width=32, critic_blocks=1, critic_sublayers=1, actor_hidden=(32, 32), flow_steps=2)
ENV = "InvertedPendulum-v5"


def random_batch(rng, b: int, lead: tuple[int, ...] = (), next_actions: bool = False) -> dict:
    """A batch of the sampler's keys and puzzle-3x3's shapes (``lead``: leading axes, e.g. K steps or S seeds)."""
    out = {
        "observations": rng.normal(size=(*lead, b, OBS)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (*lead, b, ACT)).astype(np.float32),
        "returns": -rng.uniform(0, 30, (*lead, b)).astype(np.float32),
        "next_observations": rng.normal(size=(*lead, b, OBS)).astype(np.float32),
        "discounts": np.full((*lead, b), 0.98, np.float32),
    }
    if next_actions:
        out["next_actions"] = rng.uniform(-1, 1, (*lead, b, ACT)).astype(np.float32)
    return out


def agent_for(preset: str, tiny: bool):
    from lac.algo.agent import LAC
    from lac.config import make_config

    cfg = make_config(preset, env="puzzle-3x3-play-singletask-task1-v0", **(TINY if tiny else {}))
    return LAC(cfg, OBS, ACT, -1800.0, 0.0)


def rate(call, state, batch, calls: int, per_call: int) -> tuple[float, object]:
    """Steps/s of ``calls`` calls of ``call(state, batch)`` (after one warm-up call), each ``per_call`` steps."""
    state, _ = call(state, batch)
    jax.block_until_ready(state)
    t = time.perf_counter()
    for _ in range(calls):
        state, _ = call(state, batch)
    jax.block_until_ready(state)
    return calls * per_call / (time.perf_counter() - t), state


def updates(presets: list[str], k: int, steps: int, tiny: bool) -> dict:
    out = {}
    for preset in presets:
        agent = agent_for(preset, tiny)
        rng = np.random.default_rng(0)
        one, _ = rate(
            agent.jit_update(),
            agent.init(0),
            random_batch(rng, 256, (), agent.family.traits.needs_next_actions),
            steps,
            1,
        )
        fused, _ = rate(
            agent.jit_fused_update(),
            agent.init(0),
            random_batch(rng, 256, (k,), agent.family.traits.needs_next_actions),
            max(1, steps // k),
            k,
        )
        out[preset] = {"steps_per_s_k1": one, f"steps_per_s_k{k}": fused, "ratio": fused / one}
        print(f"  {preset}: K=1 {one:.1f} steps/s, K={k} {fused:.1f} steps/s ({fused / one:.2f}x)", flush=True)
    return out


def seeds(n: int, steps: int, tiny: bool) -> dict:
    agent = agent_for("lac-s", tiny)
    rng = np.random.default_rng(0)
    single, _ = rate(agent.jit_update(), agent.init(0), random_batch(rng, 256), steps, 1)
    states = [agent.init(s) for s in range(n)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    vupdate = jax.jit(jax.vmap(agent.update), donate_argnums=0)
    together, _ = rate(vupdate, stacked, random_batch(rng, 256, (n,)), steps, n)  # seed-steps per second
    print(
        f"  lac-s: 1 seed {single:.1f} steps/s, {n} vmapped seeds {together:.1f} seed-steps/s "
        f"({together / single:.2f}x)",
        flush=True,
    )
    return {"seeds": n, "single_steps_per_s": single, "vmapped_seed_steps_per_s": together, "ratio": together / single}


def synthetic_trajectories(path: Path, rows: int) -> None:
    """Random episodes with InvertedPendulum-v5's shapes (obs 4, act 1), 100 steps each, as a trajectory .npz."""
    rng = np.random.default_rng(0)
    timeouts = np.zeros(rows, bool)
    timeouts[99::100] = True
    np.savez(
        path,
        observations=rng.normal(size=(rows, 4)).astype(np.float32),
        actions=rng.uniform(-1, 1, (rows, 1)).astype(np.float32),
        rewards=np.ones(rows, np.float32),
        terminals=np.zeros(rows, bool),
        timeouts=timeouts,
    )


def real_run(out: Path, tiny: bool) -> dict:
    import lac
    from lac.config import make_config
    from lac.export.artifact import export_policy
    from lac.run.train import train
    from lac.runtime.latency import Protocol, summarize, time_calls

    data = out / "synthetic_pendulum.npz"
    synthetic_trajectories(data, 2_000 if tiny else 100_000)
    steps = 40 if tiny else 2_000
    cfg = make_config(
        "lac-s",
        env="gpu-check",
        dataset=str(data),
        eval_env=ENV,
        steps=steps,
        eval_every=steps // 2,
        eval_episodes=1 if tiny else 5,
        log_every=steps // 4,
        checkpoint_every=steps // 2,
        progress=False,
        **(TINY if tiny else {}),
    )
    run_dir = out / "run"
    t = time.perf_counter()
    summary = train(cfg, run_dir=run_dir, log=lambda *a: print("   ", *a, flush=True))
    train_s = time.perf_counter() - t
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    t = time.perf_counter()
    path, _ = export_policy(run_dir, "onnx")
    export_s = time.perf_counter() - t
    policy = lac.load(path)
    obs = np.zeros(policy.observation_space.shape, np.float32)
    timed = summarize(time_calls(lambda: policy.act(obs), Protocol(warmup=50, iters=200 if tiny else 2000)))
    res = {
        "steps": steps,
        "train_seconds": train_s,
        "steps_per_s_last_log": metrics[-1]["steps_per_sec"],
        "evals": [{"step": e["step"], "return_mean": e["return_mean"]} for e in summary["evals"]],
        "export_seconds": export_s,
        "parity": policy.metadata.get("parity"),
        "onnx_latency_p50_us": 1e3 * timed["p50_ms"],
    }
    print(
        f"  lac-s run: {steps} steps in {train_s:.1f} s (last log {res['steps_per_s_last_log']:.1f} steps/s), "
        f"export {export_s:.1f} s, ONNX p50 {res['onnx_latency_p50_us']:.0f} us",
        flush=True,
    )
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="a directory for gpu_check.json, the run and its artifact")
    ap.add_argument("--tiny", action="store_true", help="small networks and a few steps (a dry run on a CPU)")
    ap.add_argument("--k", type=int, default=8, help="updates per call for the fused figure (default 8)")
    ap.add_argument("--seeds", type=int, default=8, help="vmapped seeds (default 8)")
    ap.add_argument("--presets", default="lac-s,lac-l,fql,td3bc")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per figure (default 200; --tiny 8)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    steps = args.steps or (8 if args.tiny else 200)
    dev = jax.devices()[0]
    report: dict = {
        "device": str(dev),
        "platform": dev.platform,
        "device_kind": getattr(dev, "device_kind", None),
        "jax": jax.__version__,
        "tiny": args.tiny,
        "errors": {},
        "seconds": {},
    }
    print(f"gpu check on {dev} ({report['device_kind']}), jax {jax.__version__}", flush=True)
    sections = {
        "updates": lambda: updates(args.presets.split(","), args.k, steps, args.tiny),
        "seeds": lambda: seeds(args.seeds, steps, args.tiny),
        "run": lambda: real_run(out, args.tiny),
    }
    from lac.core.atomic import atomic_write_text

    for name, section in sections.items():
        print(f"{name}:", flush=True)
        t = time.perf_counter()
        try:
            report[name] = section()
        except Exception:
            report["errors"][name] = traceback.format_exc()
            print(report["errors"][name], file=sys.stderr, flush=True)
        report["seconds"][name] = time.perf_counter() - t
        atomic_write_text(out / "gpu_check.json", json.dumps(report, indent=2) + "\n")
    print(f"wrote {out / 'gpu_check.json'} ({', '.join(f'{k} {v:.0f} s' for k, v in report['seconds'].items())})")
    sys.exit(1 if report["errors"] else 0)


if __name__ == "__main__":
    main()
