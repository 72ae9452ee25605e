"""``lac train``: its options (one per Config field), a new run, a resumed one, or several seeds in one process."""

from __future__ import annotations

import argparse
from pathlib import Path


def config_options(parser: argparse.ArgumentParser, only: tuple[str, ...] | None = None) -> None:
    """One ``--field`` option per Config field (or per field ``only`` names), typed from its annotation, its help
    the field's docstring (default: the preset's)."""
    import dataclasses
    import typing

    from lac.config import Config, field_help

    hints, help_text = typing.get_type_hints(Config), field_help()
    for f in dataclasses.fields(Config):
        if f.name == "preset" or (only is not None and f.name not in only):
            continue
        t = hints[f.name]
        flag = "--" + f.name.replace("_", "-")
        args = typing.get_args(t)
        origin = typing.get_origin(t)
        kw: dict = {"default": None, "dest": f.name}
        if t is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is typing.Literal:
            kw["choices"] = list(args)
        elif origin is tuple:
            kw.update(type=int, nargs="+", metavar="N")
        else:
            base = next((a for a in args if a is not type(None)), t) if args else t
            kw["type"] = base
        default = f.default if f.default is not dataclasses.MISSING else None
        unset = UNSET_MEANS.get(f.name, "per-env")
        text = help_text.get(f.name, "")
        kw["help"] = f"{text + ' ' if text else ''}(default: {unset if default is None else default}, or the preset's)"
        parser.add_argument(flag, **kw)


# What an unset (None) field means, where it is not the per-environment default.
UNSET_MEANS = {
    "consistency_horizon": "the run's steps",
    "data_dir": "$LAC_DATA_DIR or ~/.ogbench/data",
    "dataset": "none: OGBench's",
    "eval_env": "a Minari dataset's own, else none",
    "v_min": "from --support",
    "v_max": "from --support",
}


def add(sub) -> None:
    from lac.presets import PRESETS

    p = sub.add_parser(
        "train",
        help="train a policy offline on an OGBench singletask dataset or your own (--dataset)",
        description="Train LAC (Algorithm 1), or a generative family (docs/families.md), offline on an "
        "OGBench singletask dataset or your own (--dataset, docs/own_data.md). Writes a run "
        "directory with config, metrics (JSONL/CSV), evaluations, checkpoints and a "
        "learning curve. Every Config field is an option.",
    )
    p.add_argument(
        "--preset",
        default=None,
        choices=list(PRESETS),
        help="(default: lac-s) lac-s, lac-l (Table 6), td3bc, tiny; the families of "
        "docs/families.md: fql, fawac, idql, cac (own critic) and fql+lac, ... (LAC critic)",
    )
    p.add_argument("--run-dir", default=None, help="run directory (default runs/<env>-<preset>-seed<seed>)")
    p.add_argument(
        "--resume",
        default=None,
        metavar="RUN_DIR",
        help="continue RUN_DIR from its latest checkpoint with its saved config; --steps may extend it, and only "
        "how the run goes may change: evaluation, logging, checkpoint and data-location options, --updates-per-call, "
        "and the --online-* options (which fine-tune it online after its offline steps)",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        metavar="FILE",
        help="with --resume: continue from this checkpoint instead of the latest (later ones are set aside)",
    )
    p.add_argument(
        "--seeds",
        default=None,
        metavar="SEEDS",
        help="train these seeds (0-7, 0,2,5) as one vmapped state in one process, each into its own run "
        "directory (--run-dir with {seed}; default one per seed); with --resume RUN_DIR holding {seed}: resume them",
    )
    config_options(p)


def _given(args) -> dict:
    """The Config fields given as options (an unset option is None)."""
    import dataclasses

    from lac.config import Config

    return {
        f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name, None) is not None
    }


def config_from_args(args):
    """The Config that `lac train` options describe: the preset, then every option given."""
    from lac.config import make_config

    overrides = {k: v for k, v in _given(args).items() if k != "preset"}
    if "actor_hidden" in overrides:
        overrides["actor_hidden"] = tuple(overrides["actor_hidden"])
    return make_config(args.preset or "lac-s", **overrides)


def resume_settings_from_args(args) -> dict:
    """The options `lac train --resume` takes (``RESUME_SETTINGS``); any other option given is an error."""
    from lac.config import ONLINE_SETTINGS, RESUME_SETTINGS
    from lac.core.errors import UserError

    given = _given(args)
    fixed = sorted(k for k in given if k not in RESUME_SETTINGS + ONLINE_SETTINGS)
    if fixed:
        flags = ", ".join("--" + k.replace("_", "-") for k in fixed)
        raise UserError(
            f"a resumed run keeps its saved config: {flags} cannot change with --resume (only "
            + ", ".join("--" + k.replace("_", "-") for k in RESUME_SETTINGS + ONLINE_SETTINGS)
            + ")"
        )
    return given


def run(args) -> int:
    from lac.core.errors import UserError
    from lac.run.train import train

    if args.seeds is not None:
        return _run_train_seeds(args)
    if args.resume:
        if args.run_dir:
            raise UserError("--run-dir names a new run; with --resume the run is RUN_DIR itself")
        summary = train(
            run_dir=args.resume, resume=True, checkpoint_file=args.checkpoint, settings=resume_settings_from_args(args)
        )
    else:
        if args.checkpoint:
            raise UserError("--checkpoint needs --resume RUN_DIR")
        summary = train(config_from_args(args), run_dir=args.run_dir)
    score, ret = summary["score"], summary.get("return")
    if score is None and ret is not None:  # an environment that reports no success
        result = f"mean return of the last 3 evaluations {ret:.1f}"
    else:
        result = f"score (mean success of the last 3 evaluations) {'n/a' if score is None else f'{100 * score:.1f}%'}"
    print(f"run {summary['run_dir']}: {summary['steps']} steps in {summary['wall_seconds']:.0f} s; {result}")
    return 0


def _run_train_seeds(args) -> int:
    from lac.core.errors import UserError
    from lac.run.multiseed import parse_seeds, seed_run_dirs, train_seeds

    seeds = parse_seeds(args.seeds)
    if args.checkpoint or args.seed is not None:
        raise UserError("--seeds names the seeds (no --seed) and resumes from each run's latest checkpoint")
    if args.resume:
        if "{seed}" not in args.resume:
            raise UserError("with --seeds, --resume names the seeds' run directories with {seed}")
        dirs = [Path(args.resume.format(seed=s)) for s in seeds]
        summaries = train_seeds(None, seeds, dirs, resume=True, settings=resume_settings_from_args(args))
    else:
        cfg = config_from_args(args)
        summaries = train_seeds(cfg, seeds, seed_run_dirs(cfg, seeds, args.run_dir))
    for summary in summaries:
        score = "n/a" if summary["score"] is None else f"{100 * summary['score']:.1f}%"
        print(f"run {summary['run_dir']}: {summary['steps']} steps; score (mean success, last 3 evaluations) {score}")
    return 0
