"""The own-data defaults (lac.hyperparams.ENV_DEFAULTS["own"]), measured: gamma x alpha on logged Pendulum data.

Data: ``lac.data.examples.pendulum_trajectories`` (a scripted swing-up controller logged with heavy
noise). Each cell trains the given preset on it and evaluates in Pendulum-v1; the table gives the
final mean return (the last evaluation, 10 episodes) per cell, mean over seeds, against the data's
own mean return and the noise-free controller's.

    python benchmarks/own_data_defaults.py --preset tiny --steps 3000 --seeds 0 1 \
        --json docs/results/own_data_defaults.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--gammas", type=float, nargs="+", default=[0.99, 0.995])
    p.add_argument("--alphas", type=float, nargs="+", default=[1.0, 10.0, 100.0, 1000.0])
    p.add_argument("--episodes", type=int, default=20, help="logged episodes (200 steps each)")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    from lac.config import make_config
    from lac.data.examples import controller_return, pendulum_trajectories
    from lac.run.train import train

    data = pendulum_trajectories(args.episodes, noise=1.0, random_prob=0.5, seed=0)
    data_return = float(data["returns"].mean())
    ctrl = controller_return()
    print(f"data: {args.episodes} episodes, mean return {data_return:.1f}; noise-free controller {ctrl:.1f}")
    root = Path(tempfile.mkdtemp(prefix="own-defaults-"))
    path = root / "pendulum.npz"
    np.savez(path, **{k: v for k, v in data.items() if k != "returns"})
    cells = []
    for gamma in args.gammas:
        for alpha in args.alphas:
            finals = []
            for seed in args.seeds:
                cfg = make_config(
                    args.preset,
                    dataset=str(path),
                    eval_env="Pendulum-v1",
                    steps=args.steps,
                    seed=seed,
                    gamma=gamma,
                    alpha=alpha,
                    eval_every=args.steps,
                    eval_episodes=10,
                    log_every=max(1, args.steps // 4),
                    checkpoint_every=args.steps,
                    progress=False,
                )
                t0 = time.time()
                s = train(cfg, run_dir=root / f"g{gamma}-a{alpha}-s{seed}", log=lambda *_: None)
                finals.append(s["evals"][-1]["return_mean"])
                print(
                    f"gamma {gamma} alpha {alpha:g} seed {seed}: return {finals[-1]:.1f} ({time.time() - t0:.0f} s)",
                    flush=True,
                )
            cells.append({"gamma": gamma, "alpha": alpha, "returns": finals, "mean": float(np.mean(finals))})
    print(
        f"\n{args.preset}, {args.steps} steps, seeds {args.seeds}: final mean return (data {data_return:.1f}, "
        f"controller {ctrl:.1f})"
    )
    print("| gamma | " + " | ".join(f"alpha {a:g}" for a in args.alphas) + " |")
    print("| --- |" + " --- |" * len(args.alphas))
    for gamma in args.gammas:
        row = [c for c in cells if c["gamma"] == gamma]
        print(f"| {gamma} | " + " | ".join(f"{c['mean']:.1f}" for c in row) + " |")
    best = max(cells, key=lambda c: c["mean"])
    print(f"best: gamma {best['gamma']}, alpha {best['alpha']:g} ({best['mean']:.1f})")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "preset": args.preset,
                    "steps": args.steps,
                    "seeds": args.seeds,
                    "data_return": data_return,
                    "controller_return": ctrl,
                    "cells": cells,
                    "best": best,
                },
                indent=2,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
