"""``lac eval`` and ``lac export``: acting with a trained run, in its environment or as an exported artifact
(ONNX, TFLite, C), and the inference settings both take."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lac.core.errors import UserError

TARGETS = ("aarch64", "cortex-m", "host")  # lac export --target (lac.export.c_actor.TARGET_BLOCK's keys)


def add_eval(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a run's checkpoint or an exported policy in its environment",
        description="Evaluate the latest checkpoint of RUN_DIR (JAX actor), or an exported "
        "policy file with --policy (no JAX needed), in the run's or the policy's environment (or --env).",
    )
    p.add_argument("run_dir", nargs="?", default=None, help="a run directory")
    p.add_argument("--policy", default=None, help="an exported .onnx/.tflite (or a run dir's export)")
    p.add_argument("--env", default=None, help="env id (default: the run's or the policy's)")
    p.add_argument("--checkpoint", default=None, help="a specific checkpoint file")
    p.add_argument("--episodes", type=int, default=50, help="episodes (default 50)")
    p.add_argument(
        "--envs",
        type=int,
        default=1,
        help="environments stepped side by side, one policy call per step for all (default 1: on a CPU the "
        "simulator's step dominates; docs/benchmarks.md)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the episodes and of a generative policy's noise (default 0)"
    )
    p.add_argument("--json", default=None, metavar="OUT", help="also write the result as JSON")
    p.add_argument(
        "--video",
        default=None,
        metavar="OUT",
        help="also render the first --video-episodes episodes offscreen to OUT (.gif, or .mp4 with the video extra), "
        "with the policy, step and success in an overlay; the actions are the same as without it",
    )
    p.add_argument("--video-episodes", type=int, default=1, metavar="N", help="episodes in the video (default 1)")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar (default on)"
    )
    _inference_options(p)


def run_eval(args) -> int:
    if args.video is not None:  # MuJoCo picks its GL backend when it is first imported: before anything imports it
        from lac.core.video import prepare_headless

        prepare_headless()
    from lac.core.evaluate import evaluate

    if (args.run_dir is None) == (args.policy is None):
        raise UserError("give a run directory or --policy PATH (one of them)")
    if args.envs < 1:
        raise UserError("--envs must be >= 1")
    if args.policy is not None:
        import lac

        if any(v is not None for v in _inference(args).values()):
            raise UserError("--num-samples and --consistency-sample-steps change a run directory's inference only")
        policy = lac.load(args.policy, seed=args.seed)  # a generative artifact's noise, reproducible
        env_id = args.env or policy.metadata.get("env_id")
        if not env_id:
            raise UserError("the policy does not name its env; pass --env")
        recorder = _recorder(args, f"{policy.metadata.get('preset', 'policy')} ({Path(args.policy).name})")
        res = evaluate(
            policy.act, env_id, args.episodes, seed=args.seed, progress=args.progress, recorder=recorder, envs=args.envs
        )
        res.update(policy=str(policy.source), env=env_id, training_step=policy.metadata.get("training_step"))
    else:
        from lac.data.user_data import to_env_action
        from lac.run.train import restore

        run, state, step, path = restore(args.run_dir, args.checkpoint, inference=_inference(args))
        env_id = args.env or run.metadata["env_id"]
        if env_id is None:
            raise UserError(f"{args.run_dir} was trained without an evaluation environment; pass --env ID")
        act = run.agent.host_policy(batched=args.envs > 1)(state, args.seed)
        space = run.metadata["action_space"]
        recorder = _recorder(args, f"{run.cfg.preset} (step {step})")
        res = evaluate(
            lambda o: to_env_action(act(o), space["low"], space["high"]),
            env_id if (args.env or recorder or args.envs > 1) else run.env,
            args.episodes,
            seed=args.seed,
            progress=args.progress,
            recorder=recorder,
            envs=args.envs,
        )
        res.update(run_dir=str(args.run_dir), checkpoint=str(path), step=step, env=env_id)
    res["seed"] = args.seed
    if recorder is not None:
        res["video"] = str(recorder.close())
        shown = min(args.video_episodes, args.episodes)
        print(f"video: {res['video']} ({len(recorder.frames)} frames of {shown} episode(s))")
    succ = "" if res["success"] is None else f"success {100 * res['success']:.1f}%, "
    print(
        f"{res['env']}: {succ}mean return {res['return_mean']:.1f} +- {res['return_std']:.1f} over {res['episodes']} "
        f"episodes (mean length {res['length_mean']:.0f})"
    )
    if args.json:
        from lac.core.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(res, indent=2) + "\n")
    return 0


def _recorder(args, label: str):
    """The eval's video recorder, or None without --video."""
    if args.video is None:
        return None
    from lac.core.video import Recorder

    return Recorder(args.video, label, episodes=args.video_episodes)


def _inference_options(p) -> None:
    """Inference settings a trained run can act with instead of its own (lac.config.INFERENCE_SETTINGS)."""
    p.add_argument(
        "--num-samples",
        type=int,
        default=None,
        metavar="N",
        help="act with N candidates ranked by the critic (IDQL, CAC; default: the run's)",
    )
    p.add_argument(
        "--consistency-sample-steps",
        type=int,
        default=None,
        metavar="K",
        help="CAC: act with a K-step sampler (1 with --num-samples 1: one pass; default: the run's)",
    )


def _inference(args) -> dict:
    return {k: getattr(args, k, None) for k in ("num_samples", "consistency_sample_steps")}


def add_export(sub) -> None:
    p = sub.add_parser(
        "export",
        help="export a run's actor to ONNX, TFLite or C, gated by a parity check",
        description="Export the actor of RUN_DIR's latest checkpoint to a self-describing ONNX "
        "(jax2onnx) or TFLite (jax2tf) file, or to a dependency-free C99 source and "
        "header generated from the ONNX graph (--format c; RUN_DIR may then also be an "
        "exported policy.onnx). The JAX actor and the exported model are "
        "compared on 1,000 observations at batch 1 and 64; past the tolerance (1e-5 "
        "ONNX and C, 1e-4 TFLite) nothing is written. With --quantize int8 the int8 model "
        "is written only if its success over --gate-episodes stays within "
        "--max-success-drop of the float model's on the same episodes.",
    )
    p.add_argument("run_dir", help="a run directory (or, for --format c, a policy .onnx)")
    p.add_argument("--format", default="onnx", choices=["onnx", "tflite", "c"])
    p.add_argument(
        "--out", default=None, help="output file (default RUN_DIR/policy.<format>; for c the .c file, its .h beside it)"
    )
    p.add_argument("--opset", type=int, default=20, help="ONNX opset (default 20: one Gelu node per layer)")
    p.add_argument("--checkpoint", default=None, help="a specific checkpoint file (default: the latest)")
    p.add_argument(
        "--quantize",
        default=None,
        choices=["int8"],
        help="int8: quantize with the run's own observations (default RUN_DIR/policy.int8.<format>); "
        "written only if success over --gate-episodes is within --max-success-drop of float's",
    )
    p.add_argument(
        "--max-success-drop",
        type=float,
        default=5.0,
        metavar="POINTS",
        help="int8 gate: largest allowed drop in success, in percentage points (default 5)",
    )
    p.add_argument("--gate-episodes", type=int, default=50, help="int8 gate: evaluation episodes (default 50)")
    p.add_argument("--gate-seed", type=int, default=0, help="int8 gate: seed of the evaluation episodes")
    _inference_options(p)
    p.add_argument(
        "--target",
        default="host",
        choices=TARGETS,
        help="c: where the actor will run, which sets the float32 weight layout's default block (host and "
        "aarch64: 64 outputs, whose accumulators a SIMD unit's registers hold; cortex-m: 16, which stay in the "
        "FPU's registers); default host",
    )
    p.add_argument(
        "--c-block",
        type=int,
        default=None,
        metavar="N",
        help="c: output channels per packed float32 weight block, overriding --target's (docs/edge.md)",
    )


def _export_options(args):
    from lac.export.gate import ExportOptions

    return ExportOptions(
        quantize=args.quantize,
        max_success_drop=args.max_success_drop / 100.0,
        gate_episodes=args.gate_episodes,
        gate_seed=args.gate_seed,
        progress=True,
    )


def run_export(args) -> int:
    from lac.export.artifact import export_policy

    if args.format == "c":
        return run_export_c(args)
    path, meta = export_policy(
        args.run_dir,
        args.format,
        args.out,
        _export_options(args),
        opset=args.opset,
        checkpoint_file=args.checkpoint,
        inference=_inference(args),
    )
    par = meta["parity"]
    print(
        f"wrote {path} ({path.stat().st_size / 1024:.1f} KiB, {meta['precision']}; step {meta['training_step']}, "
        f"{meta['env_id']})"
    )
    what = "parity" if par["tolerance"] is not None else "int8 action error"
    print(
        f"{what} vs JAX on {par['source']}: batch 64 max {par['batch_64']['max_abs']:.2e} "
        f"mean {par['batch_64']['mean_abs']:.2e}; batch 1 max {par['batch_1']['max_abs']:.2e} "
        f"mean {par['batch_1']['mean_abs']:.2e}"
        + (f" (tolerance {par['tolerance']:g})" if par["tolerance"] is not None else "")
    )
    if "selection" in par:
        sel = par["selection"]
        print(
            f"{sel['flips']} actions differ at a near-tie of candidates' scores (largest score gap "
            f"{sel['max_flip_gap']:.3g}, within twice the scores' error {sel['scores_max_abs']:.3g}); candidates "
            f"match to {sel['candidates_max_abs']:.2e}"
        )
    if "quantization" in meta:
        g = meta["quantization"]["gate"]
        print(
            f"success gate over {g['episodes']} episodes (seed {g['seed']}): int8 {100 * g['int8_success']:.1f}% "
            f"vs float {100 * g['float_success']:.1f}% (drop {100 * g['success_drop']:.1f} points, allowed "
            f"{100 * g['max_success_drop']:g}); mean return {g['int8_return_mean']:.1f} vs {g['float_return_mean']:.1f}"
        )
    return 0


def c_block(args) -> int:
    """The float32 C actor's block: ``--c-block`` where given, else ``--target``'s (lac.export.c_actor.TARGET_BLOCK)."""
    from lac.export.c_actor import TARGET_BLOCK

    return args.c_block if args.c_block is not None else TARGET_BLOCK[args.target]


def run_export_c(args) -> int:
    from lac.export.c_export import export_c

    path, meta = export_c(
        args.run_dir, args.out, _export_options(args), checkpoint_file=args.checkpoint, opset=args.opset,
        block=c_block(args),
    )  # fmt: skip
    c, par = meta["c"], meta["parity"]
    header = Path(meta["c_files"]["header"])
    kind = "int8 weights and activations" if meta["precision"] == "int8" else f"{meta['precision']} weights"
    print(
        f"wrote {path} ({path.stat().st_size / 1024:.1f} KiB) and {header} ({kind}; "
        f"{c['parameters']} parameters, {c['multiply_adds']} multiply-adds per action; step "
        f"{meta['training_step']}, {meta['env_id']})"
    )
    what = "parity" if par["tolerance"] is not None else "int8 action error"
    print(
        f"{what} vs {par['reference']} on {par['source']}: batch 64 max {par['batch_64']['max_abs']:.2e} "
        f"mean {par['batch_64']['mean_abs']:.2e}; batch 1 max {par['batch_1']['max_abs']:.2e}"
        + (f" (tolerance {par['tolerance']:g})" if par["tolerance"] is not None else "")
    )
    if "quantization" in meta:
        g = meta["quantization"]["gate"]
        print(
            f"success gate over {g['episodes']} episodes (seed {g['seed']}): int8 {100 * g['int8_success']:.1f}% "
            f"vs float {100 * g['float_success']:.1f}% (drop {100 * g['success_drop']:.1f} points, allowed "
            f"{100 * g['max_success_drop']:g})"
        )
    print(f"load it with lac.load({str(path)!r}) (compiled on first load), or compile both files into firmware")
    return 0
