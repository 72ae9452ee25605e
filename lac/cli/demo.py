"""``lac demo``: the whole product on a small embedded default, in minutes on 2 CPU cores.

generate a small puzzle-3x3 dataset -> train lac-s -> evaluate -> export ONNX -> lac.load -> act in
the env -> latency harness on the artifact and two reference actors -> every trained policy of the zoo on
seeded episodes (the same ones per task), timed at batch 1, as a table and Figure 1, with a video of its best
LAC-S -> where every file went.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lac.run.rundir import RunDir  # (standard library only: --help stays fast)

ENV = "puzzle-3x3-play-singletask-task1-v0"


def run_demo(
    out_dir: str | Path = "lac-demo",
    episodes: int = 40,
    steps: int = 2000,
    eval_episodes: int = 20,
    workers: int = 2,
    iters: int = 1000,
    seed: int = 0,
    zoo_episodes: int = 10,
) -> dict:
    """The demo's seven steps: data, training, export, acting, latency, the zoo's policies, where things went."""
    from lac.runtime.zoo import entries  # (the base install's loader: no MuJoCo)

    if any(c.get("env_id") for c in entries()):  # a video will be rendered: MuJoCo's GL backend before MuJoCo
        from lac.core.video import prepare_headless

        prepare_headless()
    from lac.data.generate import generate

    out = Path(out_dir).resolve()
    data_dir, run_dir = out / "data", out / "run"
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()

    def step(title: str) -> None:
        print(f"\n== {title}  [{time.time() - t_start:.0f} s]", flush=True)

    step(
        f"1/7 generate a small {ENV.split('-singletask')[0]} dataset with OGBench's oracles "
        f"({episodes} train episodes of 1001 steps, {workers} workers)"
    )
    train_file, val_file = generate(ENV, data_dir, episodes=episodes, workers=workers, seed=seed)
    step(f"2/7 train lac-s for {steps} steps (32-layer ResMLP categorical critic, [256]x2 actor)")
    ev = _train(data_dir, run_dir, steps, eval_episodes, seed)
    step("3/7 export the actor to ONNX (parity-checked against JAX)")
    onnx_path = _export(run_dir)
    step("4/7 lac.load the artifact (no JAX on this path) and act in the environment")
    _act(onnx_path, seed)
    step(
        f"5/7 latency at batch 1 ({iters} measured calls): the artifact vs a 10-step flow and a 10-step diffusion actor"
    )
    doc, latency_files = _latency(onnx_path, out, iters)
    step(f"6/7 the zoo's trained policies: {zoo_episodes} seeded episodes each, timed at batch 1")
    zoo = zoo_showcase(out, zoo_episodes, seed + 1000, iters, workers)
    step("7/7 where everything went")
    files = {
        "dataset": [str(train_file), str(val_file)],
        "run directory": str(run_dir),
        "checkpoints": str(RunDir(run_dir).checkpoints_dir),
        "metrics": str(RunDir(run_dir).metrics_csv),
        "evaluations": str(RunDir(run_dir).eval_file),
        "learning curve": str(RunDir(run_dir).curve_file),
        "ONNX policy": str(onnx_path),
        "latency results": latency_files,
    }
    if zoo is not None:
        files["zoo results"] = [str(p) for p in zoo["files"]]
    for k, v in files.items():
        print(f"{k:16s} {', '.join(v) if isinstance(v, list) else v}")
    _closing(ev, steps, episodes, doc, zoo, zoo_episodes)
    total = time.time() - t_start
    print(f"Demo took {total / 60:.1f} min.")
    return {"files": files, "eval": ev, "latency": doc, "zoo": zoo, "seconds": total}


def _train(data_dir: Path, run_dir: Path, steps: int, eval_episodes: int, seed: int) -> dict | None:
    """Step 2: ``lac-s`` on the demo's data (resumed where an earlier demo left it); its last evaluation."""
    from lac.config import make_config
    from lac.run.train import train

    cfg = make_config(
        "lac-s",
        env=ENV,
        data_dir=str(data_dir),
        steps=steps,
        eval_every=steps,
        eval_episodes=eval_episodes,
        log_every=max(1, steps // 20),
        checkpoint_every=max(1, steps // 3),
        seed=seed,
    )
    resume = RunDir(run_dir).is_run()
    summary = train(cfg if not resume else None, run_dir=run_dir, resume=resume, steps=steps)
    return summary["evals"][-1] if summary["evals"] else None


def _export(run_dir: Path) -> Path:
    """Step 3: the ONNX artifact, behind its parity gate."""
    from lac.export.artifact import export_policy

    onnx_path, meta = export_policy(run_dir, "onnx")
    par = meta["parity"]
    print(f"parity on {par['source']}: max |ONNX - JAX| {par['max_abs']:.2e} (tolerance {par['tolerance']:g})")
    return onnx_path


def _act(onnx_path: Path, seed: int) -> None:
    """Step 4: the artifact through ``lac.load`` (no JAX), one action and one episode."""
    import numpy as np

    import lac
    from lac.core.evaluate import evaluate, make_env

    policy = lac.load(onnx_path)
    print(policy)
    env = make_env(policy.metadata["env_id"])
    obs, _ = env.reset(seed=seed)
    first_action = policy.act(obs)
    print(f"policy.act(obs) -> {np.array2string(first_action, precision=3)}")
    rollout = evaluate(policy.act, env, episodes=1, seed=seed + 123)
    print(f"one episode with the ONNX policy: success {rollout['success']:.0f}, length {rollout['length_mean']:.0f}")


def _latency(onnx_path: Path, out: Path, iters: int) -> tuple[dict, list[str]]:
    """Step 5: the artifact against a 10-step flow and a 10-step diffusion actor at batch 1; the files written."""
    from lac.core.atomic import atomic_write_text
    from lac.latency_bench import markdown_table, run_latency
    from lac.runtime.latency import Protocol

    doc = run_latency(
        [onnx_path],
        baselines="FBRAC,IDQL",
        backends=("onnxruntime",),
        protocol=Protocol(warmup=min(100, iters), iters=iters),
    )
    latency_json, latency_md = out / "latency.json", out / "latency.md"
    atomic_write_text(latency_json, json.dumps(doc, indent=2) + "\n")
    table = markdown_table(doc)
    atomic_write_text(latency_md, table)
    print(table)
    return doc, [str(latency_json), str(latency_md)]


def _closing(ev: dict | None, steps: int, episodes: int, doc: dict, zoo: dict | None, zoo_episodes: int) -> None:
    """The closing lines: the demo run's success, its latency against the generative actors, the zoo's table."""
    lac_s = next(r for r in doc["results"] if r.get("artifact") == "onnx")
    ratios = {r["method"]: r["mean_ms"] / lac_s["mean_ms"] for r in doc["results"] if r["method"] in ("FBRAC", "IDQL")}
    if ev is not None:
        print(
            f"\nlac-s after {steps} steps on {episodes} episodes: success {100 * ev['success']:.0f}% over "
            f"{ev['episodes']} episodes (a short demo run; see docs/experiments/ for real budgets)"
        )
    print(
        f"the exported actor answers in {1000 * lac_s['mean_ms']:.0f} us per action (mean); the 10-step flow actor is "
        f"{ratios.get('FBRAC', float('nan')):.0f}x and the 10-step diffusion actor "
        f"{ratios.get('IDQL', float('nan')):.0f}x slower here."
    )
    if zoo is not None:  # the closing table: each trained policy's success beside its batch-1 latency
        print(f"\nthe zoo's trained policies on the demo's {zoo_episodes} seeded episodes per task:")
        print(f"{'policy':34s} {'success':>8s} {'p50 latency':>12s} {'vs zoo:' + str(zoo['ref'])}")
        for r in zoo["rows"]:
            base = zoo["ref_ms"]
            ratio = f"{r['p50_ms'] / base:.1f}x" if base else "-"
            print(f"{'zoo:' + r['name']:34s} {100 * r['success']:7.0f}% {1000 * r['p50_ms']:9.0f} us {ratio:>6s}")
        video = next((r for r in zoo["rows"] if "video" in r), None)
        if video is not None:
            print(f"video of zoo:{video['name']} (episode seeds {video['video_seeds']}): {video['video']}")


def zoo_episodes(name: str, env_id: str, episodes: int, seed: int, video: str | None) -> dict:
    """One zoo entry's seeded episodes (run in a worker process of the demo's zoo step); with ``video``, its
    first episode and, if that one fails, its first success, replayed into one video."""
    import lac
    from lac.cli.zoo import record_episodes, video_episodes
    from lac.core.evaluate import evaluate
    from lac.core.video import prepare_headless

    if video:
        prepare_headless()
    policy = lac.load(f"zoo:{name}", seed=seed)
    res = evaluate(policy.act, env_id, episodes, seed=seed, progress=False, per_episode=True)
    if video:
        shown = video_episodes(res["episode_seeds"], res["episode_success"])
        replay = lac.load(f"zoo:{name}", seed=seed).act  # its noise stream restarts with the episodes
        record_episodes(replay, env_id, shown, res, seed, Path(video), f"zoo:{name}")
        res["video"], res["video_seeds"] = video, shown
    return res


def _reference(cards: list[dict]) -> dict | None:
    """A task's reference for the latency ratios: its LAC-S entry, else its first deterministic actor."""
    ref = next((c for c in cards if c["preset"] == "lac-s"), None)
    return ref or next((c for c in cards if c.get("family", "deterministic") == "deterministic"), None)


def zoo_showcase(out: Path, episodes: int, seed: int, iters: int, workers: int = 2) -> dict | None:
    """Every zoo entry on the same seeded episodes per task, each timed at batch 1 (onnxruntime): one table
    (success beside latency, and the ratio to the task's LAC-S), Figure 1 per task from these measurements
    alone, and a video of the best LAC-S entry (by its card); None when the zoo has no entry.

    The episodes run in ``workers`` processes (an entry's outcome does not depend on which); the timing runs
    afterwards, one entry at a time in this process, with nothing else of the demo running beside it."""
    from lac.core.atomic import atomic_write_text
    from lac.runtime.zoo import entries, zoo_dir

    cards = [c for c in entries() if c.get("env_id")]
    if not cards:
        print(f"the zoo ({zoo_dir()}) has no trained policy yet: step skipped")
        return None
    cards, headline, envs = _zoo_order(cards)
    results = _zoo_run_episodes(cards, out, episodes, seed, workers, headline)
    rows, files = _zoo_rows(cards, results, seed, iters)
    # one reference for every latency ratio: the headline entry (a batch-1 call's cost is the network's, whatever
    # the task)
    ref = next((r for r, c in zip(rows, cards) if c is headline), None)
    ref_ms, ref_name = (ref["p50_ms"], ref["name"]) if ref else (None, None)
    table = _zoo_table(rows, episodes, seed, iters, ref_ms, ref_name)
    print(table)
    md, js = out / "zoo.md", out / "zoo.json"
    atomic_write_text(md, table)
    atomic_write_text(js, json.dumps({"episodes": episodes, "seed": seed, "rows": rows}, indent=2))
    files[:0] = [md, js, *_zoo_figures(rows, envs, out)]
    return {
        "rows": rows,
        "files": files,
        "ref_ms": ref_ms,
        "ref": ref_name,
        "headline": headline["name"] if headline else None,
    }


def _zoo_order(cards: list[dict]) -> tuple[list[dict], dict | None, list[str]]:
    """The cards grouped by task, the headline's task first; the headline (the best LAC-S entry by its card)."""
    refs = {
        env: _reference([c for c in cards if c["env_id"] == env]) for env in dict.fromkeys(c["env_id"] for c in cards)
    }
    headline = max((r for r in refs.values() if r is not None), key=lambda c: c["success"] or 0.0, default=None)
    envs = sorted(refs, key=lambda e: headline is None or e != headline["env_id"])  # the headline's task first
    return [c for e in envs for c in cards if c["env_id"] == e], headline, envs


def _zoo_run_episodes(
    cards: list[dict], out: Path, episodes: int, seed: int, workers: int, headline: dict | None
) -> list[dict]:
    """Each card's episodes, in ``workers`` processes; the headline's video is recorded on the way."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    workers = max(1, min(workers, len(cards)))
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [
            pool.submit(
                zoo_episodes,
                c["name"],
                c["env_id"],
                episodes,
                seed,
                str(out / f"{c['preset']}.gif") if c is headline else None,
            )
            for c in cards
        ]
        results = []
        with tqdm(total=len(cards), desc=f"zoo episodes ({workers} processes)", unit="policy") as bar:
            for f in futures:  # in order; the bar counts them as they are collected
                results.append(f.result())
                bar.update()
    return results


def _zoo_rows(cards: list[dict], results: list[dict], seed: int, iters: int) -> tuple[list[dict], list[Path]]:
    """One row per card (its episodes' success and its batch-1 latency, the entries timed here in interleaved
    rounds) and the videos written."""
    import numpy as np

    import lac
    from lac.runtime.latency import Protocol, summarize, time_interleaved

    calls = []
    for c in cards:
        policy = lac.load(f"zoo:{c['name']}", seed=seed)
        obs = np.zeros(policy.observation_space.shape, np.float32)
        calls.append(lambda p=policy, o=obs: p.act(o))
    seconds = time_interleaved(calls, Protocol(warmup=min(100, iters), iters=iters, rounds=min(10, iters)))
    rows, files = [], []
    for c, res, sec in zip(cards, results, seconds):
        timed = summarize(sec)
        rows.append(
            {
                "name": c["name"],
                "env_id": c["env_id"],
                "preset": c["preset"],
                "family": c.get("family", "deterministic"),
                "training_step": c.get("training_step"),
                "success": res["success"],
                "return_mean": res["return_mean"],
                "p50_ms": timed["p50_ms"],
                "mean_ms": timed["mean_ms"],
            }
        )
        if "video" in res:
            files.append(Path(res["video"]))
            rows[-1]["video"], rows[-1]["video_seeds"] = res["video"], res["video_seeds"]
    return rows, files


def _zoo_table(
    rows: list[dict], episodes: int, seed: int, iters: int, ref_ms: float | None, ref_name: str | None
) -> str:
    lines = [
        f"the zoo's policies, {episodes} episodes from seed {seed} per task, batch-1 latency (onnxruntime, "
        f"{iters} calls each, the policies taking turns) measured here; the ratio is to zoo:{ref_name}",
        "",
        "| policy | family | steps | success | latency p50 | vs the reference | mean return |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        ratio = f"{r['p50_ms'] / ref_ms:.1f}x" if ref_ms else "-"
        lines.append(
            f"| zoo:{r['name']} | {r['family']} | {r['training_step']} | {100 * r['success']:.0f}% | "
            f"{1000 * r['p50_ms']:.0f} us | {ratio} | {r['return_mean']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _zoo_figures(rows: list[dict], envs: list[str], out: Path) -> list[Path]:
    """Figure 1 per task: success against latency, every point measured above."""
    from lac.latency_bench import method_name
    from lac.latency_plot import plot

    figures = []
    for i, env in enumerate(envs):
        here = [r for r in rows if r["env_id"] == env]
        doc = {
            "results": [
                {
                    "backend": "onnxruntime",
                    "method": method_name(r["preset"], r["family"]),
                    "mean_ms": r["mean_ms"],
                    "score": 100 * r["success"],
                }
                for r in here
            ]
        }
        task = here[0]["name"].split("/")[0]
        title = f"{task}: the zoo's success on the demo's episodes vs batch-1 latency"
        figures.append(plot(doc, out / ("figure1.png" if i == 0 else f"figure1-{task}.png"), title=title))
    return figures
