"""The ``lac`` command line: data, train, eval, export, bench, report, demo.

Each subcommand imports its heavy dependencies only when it runs, so ``lac --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lac.cli import act as cli_act
from lac.cli import bench as cli_bench
from lac.cli import finetune as cli_finetune
from lac.cli import train as cli_train
from lac.cli import zoo as cli_zoo
from lac.cli.train import config_from_args  # noqa: F401  (part of this module's interface: tests, sweeps)


def _add_data(sub) -> None:
    p = sub.add_parser(
        "data",
        help="generate and inspect OGBench datasets",
        description="Generate OGBench manipulation datasets locally with OGBench's oracles, "
        "or print what a dataset holds.",
    )
    dsub = p.add_subparsers(dest="data_cmd", required=True, metavar="{generate,info}")
    g = dsub.add_parser(
        "generate",
        help="generate a play dataset with OGBench's scripted oracles",
        description="Generate a manipulation 'play' dataset (scene, puzzle-*, cube-*) with "
        "OGBench's plan oracles: parallel, resumable, atomic, with a provenance file.",
    )
    g.add_argument("dataset", help="e.g. puzzle-3x3-play-v0 or puzzle-3x3-play-singletask-task1-v0")
    g.add_argument("--episodes", type=int, default=None, help="train episodes (default 1000, OGBench's)")
    g.add_argument("--val-episodes", type=int, default=None, help="validation episodes (default episodes/10)")
    g.add_argument("--episode-steps", type=int, default=None, help="steps per episode (default 1001)")
    g.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--dir", default=None, help="data directory (default $LAC_DATA_DIR or ~/.ogbench/data)")
    g.add_argument("--overwrite", action="store_true", help="regenerate even if the files exist")
    i = dsub.add_parser(
        "info",
        help="size, transitions, episodes, reward range, success, provenance",
        description="Print a dataset's size, transitions, episodes, reward range, success fraction and provenance.",
    )
    i.add_argument("dataset")
    i.add_argument("--dir", default=None)
    i.add_argument("--json", action="store_true", help="print JSON")


def _run_data(args) -> int:
    if args.data_cmd == "generate":
        import time

        from lac.data.generate import generate

        t0 = time.time()
        train, val = generate(
            args.dataset,
            args.dir,
            episodes=args.episodes,
            val_episodes=args.val_episodes,
            episode_steps=args.episode_steps,
            workers=args.workers,
            seed=args.seed,
            overwrite=args.overwrite,
        )
        from lac.data.names import parse

        name = parse(args.dataset)
        if name.sharded:
            print(f"shards: {name.num_shards} pairs in {train.parent}\n({time.time() - t0:.1f} s)")
        else:
            print(f"train: {train}\nval:   {val}\n({time.time() - t0:.1f} s)")
        return 0
    from lac.data.loading import dataset_info

    info = dataset_info(args.dataset, args.dir)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"dataset     {info['dataset']}  (rewards of {info['singletask']})")
    for path, f in info["files"].items():
        print(
            f"file        {path}  {f['bytes'] / 2**20:.1f} MiB  {f['rows']} rows  "
            f"obs {f['obs_dim']}  act {f['act_dim']}"
        )
    if "shards" in info:
        sh = info["shards"]
        print(f"shards      {sh['count']} train/val pairs in {sh['dir']}  {sh['bytes'] / 2**30:.2f} GiB")
    t = info["train"]
    print(f"train       {t['transitions']} transitions, {t['episodes']} episodes")
    print(f"reward      [{t['reward_min']:g}, {t['reward_max']:g}], mean {t['reward_mean']:.3f}")
    print(f"success     {100 * t['success_fraction']:.3f}% of transitions")
    prov = info["provenance"]
    if isinstance(prov, dict):
        r = prov["recipe"]
        print(
            f"provenance  {prov['generated_by']}, ogbench {prov['ogbench_version']}, seed {prov['seed']}, "
            f"{r['train_episodes']}+{r['val_episodes']} episodes x {r['episode_steps']} steps, "
            f"oracle {r['oracle']} noise {r['noise']} smoothing {r['noise_smoothing']}, {prov['created']}"
        )
    else:
        print(f"provenance  {prov}")
    c = info.get("cache")
    if c:
        state = "intact" if c["intact"] else f"damaged ({', '.join(c['damaged'])}): rebuilt at the next load"
        arrays = ", ".join(f"{k} {a['dtype']}{tuple(a['shape'])}" for k, a in c["arrays"].items())
        print(f"cache       {c['dir']}: {c['bytes'] / 2**20:.1f} MiB, {state}")
        print(f"            memory-mapped by every run: {arrays}")
    else:
        print("cache       none yet (the first training run writes it)")
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole product end to end on a small default (minutes on 2 cores)",
        description="Generate a small puzzle-3x3 dataset, train lac-s, evaluate, export to ONNX, "
        "load it with lac.load, act in the env, run the latency harness against a "
        "10-step flow and a 10-step diffusion actor, evaluate the zoo's trained policies for the task on the same "
        "seeded episodes and time each at batch 1 (a table, Figure 1 and a video of LAC-S), and print where each "
        "file went.",
    )
    p.add_argument("--dir", default="lac-demo", help="output directory (default ./lac-demo)")
    p.add_argument("--episodes", type=int, default=40, help="dataset episodes (default 40)")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--iters", type=int, default=1000, help="latency calls per graph (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--zoo-episodes", type=int, default=10, help="seeded episodes per zoo policy (default 10)")


def _run_demo(args) -> int:
    from lac.cli.demo import run_demo

    run_demo(
        args.dir,
        episodes=args.episodes,
        steps=args.steps,
        eval_episodes=args.eval_episodes,
        workers=args.workers,
        iters=args.iters,
        seed=args.seed,
        zoo_episodes=args.zoo_episodes,
    )
    return 0


def _add_sweep(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a spec's cross product of runs (local processes or Ray), resumably",
        description="Run every cell of SPEC (a TOML file: envs x presets x [grid] overrides x [[variants]] x seeds, "
        "[set] fields for all) as an ordinary run directory under the sweep directory. "
        "Running it again skips finished runs, resumes interrupted ones from their "
        "checkpoints and retries failed ones; one failing run never stops the others.",
    )
    p.add_argument("spec")
    p.add_argument("--dir", default=None, help="sweep directory (default sweeps/<spec name>)")
    p.add_argument("--engine", default="local", choices=["local", "ray"])
    p.add_argument("--jobs", type=int, default=None, help="local: concurrent runs (default cores / cpus-per-run)")
    p.add_argument("--cpus-per-run", type=int, default=None, help="cores per run (default 1, local: cores / jobs)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="ray: GPUs per run (default 0)")
    p.add_argument(
        "--address", default=None, help="ray: cluster address (auto, ray://host:10001; default: a local Ray instance)"
    )
    p.add_argument(
        "--only",
        default=None,
        metavar="CELL[,CELL...]",
        help="run only these cells of the spec (names as in its runs/ directory); the record keeps every cell",
    )
    p.add_argument(
        "--seeds-together",
        action="store_true",
        help="local engine: the seeds of one configuration train as one vmapped state in one process (lac train "
        "--seeds), for a GPU; each still writes its own run directory",
    )
    p.add_argument("--no-progress", action="store_true")


def _only(text: str | None) -> list[str] | None:
    """``--only A,B``: the cells named; given but naming none is an error, not the whole spec."""
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        from lac.core.errors import UserError

        raise UserError("--only names no cell")
    return names


def _run_sweep(args) -> int:
    from lac.sweep.engine import read_spec, run_sweep

    spec, _ = read_spec(args.spec)
    sweep_dir = args.dir or str(Path("sweeps") / str(spec.get("name") or Path(args.spec).stem))
    result = run_sweep(
        args.spec,
        sweep_dir,
        engine=args.engine,
        jobs=args.jobs,
        cpus_per_run=args.cpus_per_run,
        gpus_per_run=args.gpus_per_run,
        address=args.address,
        progress=not args.no_progress,
        only=_only(args.only),
        seeds_together=args.seeds_together,
    )
    print(f"report: lac report {sweep_dir}")
    return 1 if result["failed"] else 0


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report",
        help="turn run directories into a results table and a learning-curve figure",
        description="Collect run directories (or sweep directories) into a Markdown (and JSON) "
        "table of success at given steps and the final score, with the command that "
        "reproduces each run, and draw their learning curves. For a sweep, or run directories "
        "holding several seeds of a configuration, the paper's table shapes come first "
        "(Table 2: mean +- std over seeds per task and environment; Table 3: configurations "
        "against the first; per-seed scores) and the figure has seed bands.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="DIR", help="run directories or sweep directories")
    p.add_argument("--at", default="10000,20000", help="steps to report success at (default 10000,20000)")
    p.add_argument("--markdown", default=None, metavar="OUT")
    p.add_argument("--json", default=None, metavar="OUT")
    p.add_argument(
        "--plot",
        default=None,
        metavar="OUT.png",
        help="draw the learning curves (success at each evaluation): one line per run, or, where runs are seeds "
        "of one configuration, their mean with a band of ± one sample std, a panel per task; Table 5's runs (two "
        "families or more, each on its own critic and the LAC critic) get a panel per family",
    )
    p.add_argument("--title", default=None, help="the figure's title (default: the runs' environments)")
    p.add_argument(
        "--figure1",
        default=None,
        metavar="OUT.png",
        help="Figure 1 from the trained policies: each method's score (mean, sample std over seeds) against the "
        "batch-1 latency of its artifact (a run's policy.onnx, else its zoo entry), all timed in one run of the "
        "harness (10,000 calls each in 10 interleaved rounds, each with a 100-call warm-up); a JSON of the points "
        "beside it",
    )
    for flag, what in (
        ("--depth-figure", "Figure 3: success against critic depth, one line per critic (plain MLP and residual "
         "LayerNorm with 1-step MSE, the LAC critic)"),
        ("--nstep-figure", "Figure 4: the residual categorical critic's depth x n-step heatmap, values printed"),
        ("--actor-figure", "Figure 6: the 32-layer LAC critic, success against the actor's parameters"),
    ):  # fmt: skip
        p.add_argument(flag, default=None, metavar="OUT.png", help=f"{what}; its table goes in the printed report")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="show the timing's progress bar"
    )


def _run_report(args) -> int:
    from lac.core.atomic import atomic_write_text
    from lac.report import runs as report
    from lac.report import sweep as report_sweep
    from lac.report import table5 as report_table5

    at = tuple(int(x) for x in args.at.split(","))
    run_dirs, specs, planned = report_sweep.expand_run_dirs(args.run_dirs)
    if not run_dirs:
        from lac.core.errors import UserError

        raise UserError(f"no run directories in {' '.join(args.run_dirs)}")
    rows = report.collect(run_dirs, at, planned)
    for r in rows:
        if r.get("conflicts"):
            print(
                f"warning: {r['run_dir']} differs from its sweep cell in {', '.join(r['conflicts'][:4])}; it is "
                f"reported as the run it is, and `lac sweep` will not resume it",
                file=sys.stderr,
            )
    text = report.markdown(rows, at)
    shapes = bool(specs) or report_sweep.has_seeds(rows)
    if shapes:  # a sweep, or seeds of one configuration (harvested runs): the paper's table shapes first
        text = report_sweep.sweep_markdown(rows, specs) + "\n" + text
    if any(r["family"] != "deterministic" for r in rows):
        text = report_table5.table5_markdown(rows) + "\n" + text
    scaling = _scaling(args, rows)
    if scaling:
        text = scaling + "\n" + text
    print(text)
    if args.markdown:
        atomic_write_text(args.markdown, text)
    if args.json:
        payload = {"runs": rows, "seed_means": report.seed_means(rows, at), "table5": report_table5.table5(rows)}
        if shapes:
            tables = report_sweep.sweep_tables(rows)
            payload["tables"] = {
                "methods": tables["methods"],
                "cells": [{"environment": e, "task": t, "method": m, **c} for (e, t, m), c in tables["cells"].items()],
                "env_means": [
                    {"environment": e, "method": m, "mean": v, "std": tables["env_std"].get((e, m))}
                    for (e, m), v in tables["env_means"].items()
                ],
                "specs": specs,
            }
        atomic_write_text(args.json, json.dumps(payload, indent=2) + "\n")
    if args.plot:
        if not shapes:
            path = report.plot(rows, args.plot, title=args.title)
        else:  # Table 5's runs (two families or more, each on both critics): a panel per family
            panel = report_table5.family_panel if report_table5.paired_families(rows) >= 2 else None
            path = report_sweep.plot_seed_bands(rows, args.plot, title=args.title, panel=panel)
        print(f"wrote {path}")
    if args.figure1:
        from lac.figures import figure1_from_runs

        path, doc = figure1_from_runs(rows, Path(args.figure1), progress=args.progress)
        for r in doc["results"]:
            spread = "" if r["score_std"] is None else f" ± {r['score_std']:.1f}"
            print(
                f"  {r['method']}: {r['score']:.1f}{spread}% ({r['seeds']} seed(s)), {1000 * r['mean_ms']:.1f} us "
                f"mean, {1000 * r['p50_ms']:.1f} us p50 ({r['artifact']})"
            )
        print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def _scaling(args, rows: list[dict]) -> str:
    """The scaling figures asked for (lac.report.scaling), drawn; their tables, to print first."""
    from lac.report import scaling

    parts = []
    for out, draw, table in (
        (args.depth_figure, scaling.depth_figure, scaling.depth_markdown),
        (args.nstep_figure, scaling.nstep_figure, scaling.nstep_markdown),
    ):
        if out:
            parts.append(table(rows))
            print(f"wrote {draw(rows, Path(out))}")
    if args.actor_figure:
        from lac.core.atomic import atomic_write_text
        from lac.figures import actor_latencies

        meta = next((r for r in rows if r.get("obs_dim")), None)
        timed = actor_latencies(rows, meta["obs_dim"], meta["act_dim"]) if meta else {}
        latency = {k: v["p50_ms"] for k, v in timed.items()}
        parts.append(scaling.actor_markdown(rows, latency))
        if timed:
            parts[-1] += (
                "\nLatency: batch 1, 10,000 calls each in 10 interleaved rounds (a 100-call warm-up in each), one "
                "thread, in one run: "
                + "; ".join(
                    f"{scaling.actor_shape(k)} {v['source'] if v['source'].startswith('untrained') else 'its artifact'}"
                    for k, v in timed.items()
                )
                + "\n"
            )
            atomic_write_text(Path(args.actor_figure).with_suffix(".json"), json.dumps(timed, indent=2) + "\n")
        print(f"wrote {scaling.actor_figure(rows, Path(args.actor_figure), latency)}")
    return "\n".join(parts)


COMMANDS = {
    "data": (_add_data, _run_data),
    "train": (cli_train.add, cli_train.run),
    "finetune": (cli_finetune.add, cli_finetune.run),
    "eval": (cli_act.add_eval, cli_act.run_eval),
    "export": (cli_act.add_export, cli_act.run_export),
    "sweep": (_add_sweep, _run_sweep),
    "bench": (cli_bench.add, cli_bench.run),
    "report": (_add_report, _run_report),
    "demo": (_add_demo, _run_demo),
    "zoo": (cli_zoo.add, cli_zoo.run),
}


def build_parser() -> argparse.ArgumentParser:
    from lac import __version__

    parser = argparse.ArgumentParser(
        prog="lac",
        description="LAC (Light Actor, deep Critic): offline RL on OGBench or your own data with a deep "
        "categorical critic and a tiny deterministic actor that exports to ONNX; the generative "
        "families it is compared with train, export and run the same way.",
    )
    parser.add_argument("--version", action="version", version=f"lac-rl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _, run = COMMANDS[args.command]
    from lac.core.errors import UserError
    from lac.runtime.policy import LoadError

    try:
        return int(run(args) or 0)
    except (UserError, LoadError) as e:
        print(f"lac {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"lac {args.command}: interrupted (work done so far is kept; run the same command to resume)",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
