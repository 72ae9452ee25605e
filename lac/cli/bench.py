"""``lac bench``'s command line: the latency harness and the success-vs-latency figure."""

from __future__ import annotations

import json
from pathlib import Path

ROUNDS_HELP = (
    "time the graphs in this many interleaved rounds, each giving every graph a warm-up and its share of --iters "
    "in turn (default 10), so a change in load during the run falls on all of them"
)


def add(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="latency harness: LAC actors against generative actors, batch 1",
        description="Per-action latency under one protocol (Appendix B: batch 1, 100 warm-up "
        "and 10,000 measured calls) for LAC artifacts and reference actors with the "
        "step counts of Table 4's baselines; and the success-vs-latency plot.",
    )
    bsub = p.add_subparsers(dest="bench_cmd", required=True, metavar="{latency,plot}")
    lat = bsub.add_parser(
        "latency",
        help="measure per-action latency",
        description="Measure LAC policies (.onnx/.tflite or run dirs) and reference actors "
        "(untrained graphs of IQL, ReBRAC, IDQL, SRPO, CAC, FBRAC, FAWAC, IFQL, FQL "
        "and LAC-S/LAC-L) with one loop per backend.",
    )
    lat.add_argument("policies", nargs="*", metavar="POLICY", help="exported LAC policies or run directories")
    lat.add_argument("--baselines", default="all", help="all, none, or a comma list such as IDQL,FBRAC")
    lat.add_argument("--backend", default="onnxruntime", help="onnxruntime, tflite, native, jax, or all")
    lat.add_argument("--warmup", type=int, default=100)
    lat.add_argument("--iters", type=int, default=10_000)
    lat.add_argument("--rounds", type=int, default=10, help=ROUNDS_HELP)
    lat.add_argument("--threads", type=int, default=1)
    lat.add_argument("--batch", type=int, default=1)
    lat.add_argument(
        "--obs-dim",
        type=int,
        default=None,
        help="reference graphs' input size (default: the first policy's, else 55 = puzzle-3x3)",
    )
    lat.add_argument("--act-dim", type=int, default=5)
    lat.add_argument("--candidates", type=int, default=None, help="candidates of IDQL/IFQL (default 32)")
    lat.add_argument("--hidden", type=int, nargs="+", default=None, help="baselines' MLP (default 512 512 512 512)")
    lat.add_argument("--json", default=None, metavar="OUT")
    lat.add_argument("--markdown", default=None, metavar="OUT")
    lat.add_argument("--no-progress", action="store_true")
    pl = bsub.add_parser(
        "plot",
        help="success-vs-latency figure (Figure 1) from run directories or a latency JSON",
        description="Draw success against per-action latency (Figure 1). Given run directories "
        "(or artifacts), their exported policies are timed in this command and their "
        "success comes from each run's summary.json (an artifact exported with other inference settings, "
        "such as CAC's one pass, takes its own `lac eval --policy ARTIFACT --json ARTIFACT.eval.json` "
        "instead); given a `lac bench latency --json` file, its measurements are used. --scores adds "
        "typed-in success.",
    )
    pl.add_argument("results", nargs="+", metavar="RUN_DIR|POLICY|LATENCY.json")
    pl.add_argument("--scores", default=None, help="JSON mapping method name to success (%%)")
    pl.add_argument("--warmup", type=int, default=100)
    pl.add_argument("--iters", type=int, default=10_000)
    pl.add_argument("--rounds", type=int, default=10, help=ROUNDS_HELP)
    pl.add_argument("--json", default=None, metavar="OUT", help="also write the latency measurements")
    pl.add_argument("-o", "--out", required=True)


def run(args) -> int:
    from lac import latency_bench as bench
    from lac.core.atomic import atomic_write_text
    from lac.latency_plot import plot

    if args.bench_cmd == "plot":
        if len(args.results) == 1 and args.results[0].endswith(".json"):
            doc = json.loads(Path(args.results[0]).read_text())
        else:
            from lac.runtime.latency import Protocol

            doc = bench.run_latency(
                bench.plot_inputs(args.results),
                "none",
                ("onnxruntime",),
                Protocol(args.warmup, args.iters, rounds=args.rounds),
            )
            print(bench.markdown_table(doc))
            if args.json:
                atomic_write_text(args.json, json.dumps(doc, indent=2) + "\n")
        bench.refresh_scores(doc)
        scores = json.loads(Path(args.scores).read_text()) if args.scores else None
        print(f"wrote {plot(doc, args.out, scores)}")
        return 0
    from lac.runtime.latency import Protocol

    backends = bench.BACKENDS if args.backend == "all" else tuple(b.strip() for b in args.backend.split(","))
    doc = bench.run_latency(
        args.policies,
        args.baselines,
        backends,
        Protocol(args.warmup, args.iters, args.threads, args.batch, args.rounds),
        obs_dim=args.obs_dim,
        act_dim=args.act_dim,
        candidates=args.candidates,
        hidden=tuple(args.hidden) if args.hidden else None,
        progress=not args.no_progress,
    )
    table = bench.markdown_table(doc)
    print(table)
    if args.json:
        atomic_write_text(args.json, json.dumps(doc, indent=2) + "\n")
    if args.markdown:
        atomic_write_text(args.markdown, table)
    return 0
