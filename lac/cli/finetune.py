"""``lac finetune``: a finished run fine-tuned online (an environment step per gradient step) in a new run directory."""

from __future__ import annotations

# The options it takes besides --online-steps: how it explores and samples, and the run's bookkeeping.
OPTIONS = (
    "online_noise",
    "online_buffer_size",
    "online_sampling",
    "eval_every",
    "eval_episodes",
    "eval_envs",
    "log_every",
    "checkpoint_every",
    "keep_checkpoints",
    "progress",
    "data_dir",
)


def add(sub) -> None:
    from lac.cli.train import config_options

    p = sub.add_parser(
        "finetune",
        help="fine-tune a finished run online in its environment (offline-to-online), in a new run directory",
        description="Continue RUN_DIR's whole state (critic, actor, targets, optimisers) online: each gradient step "
        "follows one environment step whose transition joins the batches' data (uniform over offline and online "
        "transitions, as the FQL paper does; --online-sampling half for half of each). A deterministic actor "
        "explores with Gaussian noise (--online-noise), a generative one with its own. Writes a new run directory "
        "(default RUN_DIR-online<N>) that continues the run's logs and curve; lac train --resume continues it, "
        "lac export exports it.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a finished run directory")
    p.add_argument("--online-steps", type=int, required=True, help="environment (and gradient) steps online")
    p.add_argument("--run-dir", default=None, dest="out", help="the new run directory (default RUN_DIR-online<N>)")
    config_options(p, only=OPTIONS)


def run(args) -> int:
    import time

    from lac.run.finetune import finetune

    settings = {k: getattr(args, k) for k in OPTIONS if getattr(args, k, None) is not None}
    t = time.time()
    summary = finetune(args.run_dir, args.online_steps, args.out, settings)
    took = time.time() - t  # (the summary's wall_seconds counts the offline run's too)
    before = next((e for e in summary["evals"] if e["step"] == summary["offline_steps"]), None)
    last = summary["evals"][-1] if summary["evals"] else None
    pair = (
        f"; success {100 * before['success']:.1f}% at step {before['step']} -> {100 * last['success']:.1f}% at "
        f"step {last['step']}"
        if before and last and before["success"] is not None and last["success"] is not None
        else ""
    )
    print(
        f"run {summary['run_dir']}: {summary['online_steps']} online steps ({summary.get('online_episodes', 0)} "
        f"episodes) in {took:.0f} s{pair}"
    )
    return 0
