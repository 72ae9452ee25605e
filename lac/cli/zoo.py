"""``lac zoo``: trained artifacts with cards (lac.runtime.zoo is the loader; this writes and lists entries)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import numpy as np

from lac.core.atomic import fsync_dir
from lac.core.errors import UserError
from lac.run.rundir import RunDir

NOT_RECORDED = "not recorded by the run (it trained before runs recorded their data file)"
ZOO_HELP = "the zoo folder (default $LAC_ZOO_DIR or the package's lac/runtime/zoo_entries)"


def add(sub) -> None:
    p = sub.add_parser(
        "zoo",
        help="the zoo of trained policies: list them, or add a run directory's artifact with its card",
        description="`lac zoo list` prints the zoo's entries (load one with lac.load('zoo:ENV-TASK/PRESET') or "
        "lac eval --policy zoo:...). `lac zoo add RUN_DIR` exports the run's ONNX actor if needed, evaluates it "
        "over --episodes seeded episodes, times it at batch 1 and writes the entry with its card (card.json and "
        "card.md): the same command regenerates a card.",
    )
    zsub = p.add_subparsers(dest="zoo_command", required=True)
    ls = zsub.add_parser("list", help="the entries as a table")
    ls.add_argument("--zoo", default=None, help=ZOO_HELP)
    a = zsub.add_parser("add", help="add (or refresh) run directories' artifacts and cards, one entry per run")
    a.add_argument("run_dir", nargs="+", help="one or more run directories (e.g. a sweep's runs/*)")
    a.add_argument(
        "--name", default=None, help="ENV-TASK/PRESET (one run only; default from the run, e.g. puzzle-3x3-task1/lac-s)"
    )
    a.add_argument("--episodes", type=int, default=50, help="seeded evaluation episodes on the card (default 50)")
    a.add_argument("--seed", type=int, default=0, help="seed of the card's episodes (default 0)")
    a.add_argument("--iters", type=int, default=2000, help="timed batch-1 calls for the card's latency")
    a.add_argument(
        "--video",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="render the card's first episode (and, if it fails, its first success) to episode.gif beside it, "
        "replayed after the evaluation (default on; rendering never changes an episode)",
    )
    a.add_argument("--zoo", default=None, help=ZOO_HELP)
    n = zsub.add_parser(
        "annotate",
        help="add an entry's two other figures to its card: the artifact on fresh seeds, the run's own evaluation",
    )
    n.add_argument("name", help="ENV-TASK/PRESET, e.g. scene-task1/lac-s")
    n.add_argument(
        "--run", default=None, help="the run directory it was carded from, or its harvested copy (its eval.jsonl)"
    )
    n.add_argument("--zoo", default=None, help=ZOO_HELP)


def run(args) -> int:
    if getattr(args, "video", False):  # MuJoCo picks its GL backend when it is first imported
        from lac.core.video import prepare_headless

        prepare_headless()
    from lac.runtime.zoo import entries, zoo_dir

    root = Path(args.zoo) if args.zoo else zoo_dir()
    if args.zoo_command == "list":
        rows = entries(root)
        if not rows:
            print(f"the zoo in {root} has no entries yet (lac zoo add RUN_DIR adds one)")
            return 0
        print(
            "| name | preset | steps | success: the card's | the run's at that step | fresh seeds | return | "
            "latency p50 | size |"
        )
        print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for c in rows:
            run, fresh = c.get("run_evaluation"), c.get("fresh_evaluation")
            print(
                f"| zoo:{c['name']} | {c['preset']} | {c['training_step']} | {100 * c['success']:.1f}% "
                f"{'' if c['success'] >= 0.5 else '(baseline) '}"
                f"({c['episodes']} ep. from seed {c['eval_seed']}) | "
                f"{_pct_or(run, 'not kept')} | "
                f"{_pct_or(fresh, '-')}{' (from seed %s)' % fresh['seed'] if fresh else ''} | "
                f"{c['return_mean']:.1f} | {1e3 * c['latency_p50_ms']:.1f} us | {c['bytes'] / 1024:.0f} KiB |"
            )
        print(
            "\nThree figures per policy, each over its own episodes: the card's evaluation (lac eval, the card's "
            "seeds), the run's own evaluation at the carded step (eval.jsonl, training's seeds) and 50 fresh "
            "episodes from seed 1000; they differ by chance of the episodes."
        )
        return 0
    if args.zoo_command == "annotate":
        card = annotate_entry(root, args.name, Path(args.run) if args.run else None)
        print(f"zoo:{card['name']}: {three_figures(card)}")
        return 0
    if args.name and len(args.run_dir) > 1:
        raise UserError("--name names one entry: give one run directory with it")
    if len(args.run_dir) > 1:  # one entry per environment-task and preset: two seeds would overwrite each other
        from lac.run.records import load_config

        names: dict[str, str] = {}
        for run_dir in args.run_dir:
            name = default_name(load_config(Path(run_dir)))
            if name in names:
                raise UserError(f"{names[name]} and {run_dir} would both be zoo:{name}: add one of them")
            names[name] = run_dir
    for run_dir in args.run_dir:
        card = add_entry(Path(run_dir), root, args.name, args.episodes, args.seed, args.iters, video=args.video)
        print(
            f"zoo:{card['name']}: success {100 * card['success']:.1f}% over {card['episodes']} episodes, latency p50 "
            f"{1e3 * card['latency_p50_ms']:.1f} us, {card['bytes'] / 1024:.0f} KiB -> {root / card['name']}",
            flush=True,
        )
    return 0


def default_name(cfg) -> str:
    from lac.data.names import parse

    return f"{parse(cfg.env).task_label}/{cfg.preset}{'-online' if cfg.online_steps else ''}"  # (fine-tuned online)


def add_entry(
    run_dir: Path, root: Path, name: str | None, episodes: int, seed: int, iters: int, video: bool = False
) -> dict:
    """Export (if needed), evaluate, time and write ``root/name/{policy.onnx,card.json,card.md}`` (and, with
    ``video``, ``episode.gif``: the card's first episode and, if it fails, its first success, replayed).
    A policy's ONNX artifact in the run is exported again when it is older than the run's last checkpoint."""
    import lac
    from lac.core.atomic import atomic_write_text
    from lac.core.evaluate import evaluate
    from lac.core.procs import source_commit
    from lac.export.artifact import export_policy
    from lac.run.records import load_config
    from lac.runtime.latency import Protocol, summarize, time_calls
    from lac.runtime.zoo import replay_platform

    if episodes < 1:
        raise UserError("a card needs at least one evaluation episode (--episodes)")
    cfg = load_config(run_dir)
    name = name or default_name(cfg)
    onnx = run_dir / "policy.onnx"
    if not onnx.exists() or lac.load(onnx).metadata.get("training_step") != _last_step(run_dir):
        onnx, _ = export_policy(run_dir, "onnx")  # (a card from an earlier checkpoint is replaced by the latest)
    policy = lac.load(onnx, seed=seed)
    meta = policy.metadata
    env_id = meta.get("env_id")
    if not env_id:
        raise UserError(f"{run_dir}'s artifact names no environment to evaluate in")
    dest = root / name
    stage = staging(root, name)  # the entry is written here whole, then swapped into place (publish)
    res = evaluate(policy.act, env_id, episodes, seed=seed, progress=True, per_episode=True)
    shown = video_episodes(res["episode_seeds"], res["episode_success"]) if video else []
    if shown:
        record_episodes(lac.load(onnx, seed=seed).act, env_id, shown, res, seed, stage / "episode.gif", f"zoo:{name}")
    fresh = fresh_evaluation(onnx, env_id, episodes)
    obs = np.zeros(policy.observation_space.shape, np.float32)
    timed = summarize(time_calls(lambda: policy.act(obs), Protocol(warmup=100, iters=iters)))
    run_meta = json.loads(RunDir(run_dir).metadata_file.read_text())
    shutil.copyfile(onnx, stage / "policy.onnx")
    card = {
        "name": name,
        "env_id": env_id,
        "dataset": meta.get("dataset"),
        "dataset_stats": run_meta.get("dataset_stats"),
        "preset": cfg.preset,
        "family": meta.get("family", "deterministic"),
        "training_step": meta.get("training_step"),
        "train_seed": cfg.seed,
        "lac_version": run_meta.get("lac_version"),
        "trained_at_commit": [s.get("source_commit") for s in run_meta.get("history", [])],
        "commit_at_carding": source_commit(),
        **_dataset_record(cfg, run_meta),
        "reproduce": reproduce_card(cfg, Path("runs") / run_dir.name, meta.get("training_step")),
        "evaluate": f"lac eval --policy zoo:{name} --episodes {episodes} --seed {seed}",
        "episodes": episodes,
        "eval_seed": seed,
        "success": res["success"],
        "return_mean": res["return_mean"],
        "episode_seeds": res["episode_seeds"],
        "episode_success": res["episode_success"],
        "episode_return": res["episode_return"],
        "latency_p50_ms": timed["p50_ms"],
        "latency_iters": iters,
        "bytes": (stage / "policy.onnx").stat().st_size,
        "sha256": meta.get("sha256"),
        "parity": meta.get("parity"),
        "video": "episode.gif" if shown else None,
        "video_bytes": (stage / "episode.gif").stat().st_size if shown else None,
        "video_seeds": shown,
        "replay_platform": replay_platform(),  # where episode_return replays exactly (tests/test_zoo.py)
        "run_evaluation": run_evaluation(run_dir, meta.get("training_step")),
        "fresh_evaluation": fresh,
    }
    atomic_write_text(stage / "card.json", json.dumps(card, indent=2) + "\n")
    atomic_write_text(stage / "card.md", card_markdown(card))
    publish(stage, dest)
    return card


FRESH_SEED = 1000  # a card's second look: episodes from seed 1000, none of them among the card's own (seed 0)


def fresh_evaluation(artifact: Path, env_id: str, episodes: int, seed: int = FRESH_SEED) -> dict:
    """The artifact on ``episodes`` episodes from ``seed`` (``lac eval --policy ... --seed 1000``): a figure on
    episodes the card's own evaluation did not choose."""
    import lac
    from lac.core.evaluate import evaluate

    res = evaluate(lac.load(artifact, seed=seed).act, env_id, episodes, seed=seed, progress=True)
    return {"seed": seed, "episodes": episodes, "success": res["success"], "return_mean": res["return_mean"]}


def run_evaluation(run_dir: Path, step: int | None) -> dict | None:
    """The run's own evaluation at the carded step (its eval.jsonl: the seeds training evaluates with), or None
    where the run evaluated at no such step."""
    from lac.run.records import read_jsonl

    rec = next((e for e in read_jsonl(RunDir(run_dir).eval_file) if e.get("step") == step), None)
    if rec is None:
        return None
    source = f"{Path(run_dir).name}/eval.jsonl"
    return {"step": step, "episodes": rec["episodes"], "success": rec["success"], "source": source}


def annotate_entry(root: Path, name: str, run_dir: Path | None, episodes: int | None = None) -> dict:
    """An entry's card with its two other figures (``lac zoo annotate``): the fresh-seed evaluation of its artifact
    and, from ``run_dir`` (the run it was carded from, or its harvested copy), the run's own evaluation at the
    carded step; the entry is rewritten whole (its card.json and card.md)."""
    from lac.core.atomic import atomic_write_text
    from lac.run.records import load_config

    dest = root / name
    if not (dest / "card.json").exists():
        raise UserError(f"no zoo entry {name} in {root}")
    card = json.loads((dest / "card.json").read_text())
    if run_dir is not None:
        cfg = load_config(run_dir)
        planned = reproduce_card(cfg, Path("runs") / run_dir.name, card["training_step"])
        if _without_run_dir(planned) != _without_run_dir(card["reproduce"]):
            raise UserError(
                f"{run_dir} is not the run zoo:{name} was carded from: it reproduces as `{planned}`, the card as "
                f"`{card['reproduce']}`"
            )
        card["run_evaluation"] = run_evaluation(run_dir, card["training_step"])
    card.setdefault("run_evaluation", None)
    card["fresh_evaluation"] = fresh_evaluation(dest / "policy.onnx", card["env_id"], episodes or card["episodes"])
    stage = staging(root, name)
    for f in dest.iterdir():
        if f.name not in ("card.json", "card.md"):
            shutil.copyfile(f, stage / f.name)
    atomic_write_text(stage / "card.json", json.dumps(card, indent=2) + "\n")
    atomic_write_text(stage / "card.md", card_markdown(card))
    publish(stage, dest)
    return card


def _without_run_dir(command: str) -> str:
    return command.split(" --run-dir ")[0]


def _aside(root: Path, name: str, what: str) -> Path:
    """A hidden folder beside the zoo's entries for entry ``name`` (one level deep: no glob of entries finds it)."""
    return root / f".{name.replace('/', '.')}.{what}"


def staging(root: Path, name: str) -> Path:
    """An empty folder to write entry ``name`` in; an entry a kill left aside while it was swapped goes back first."""
    dest, old = root / name, _aside(root, name, "old")
    if old.exists() and not dest.exists():  # killed between the two renames of publish: the old entry returns
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.rename(old, dest)
    stage = _aside(root, name, "staging")
    if stage.exists():  # a staging a kill interrupted
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    return stage


def publish(stage: Path, dest: Path) -> None:
    """Put a fully written entry in place of ``dest``'s: the old entry aside, the new one in, the old one removed.
    A reader sees the old entry or the new one whole (or, between the renames, none, which ``staging`` repairs)."""
    old = stage.with_name(stage.name[: -len(".staging")] + ".old")
    if old.exists():
        shutil.rmtree(old)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        os.rename(dest, old)
    os.rename(stage, dest)
    fsync_dir(dest.parent)
    if old.exists():
        shutil.rmtree(old)


def video_episodes(seeds: list[int], success: list[float | None]) -> list[int]:
    """The episodes a card shows: the first seeded one and, if it fails, the first that succeeds (if any)."""
    if not seeds:
        return []
    shown = [seeds[0]]
    if not (success[0] or 0) >= 1.0:
        shown += [s for s, ok in zip(seeds, success) if (ok or 0) >= 1.0][:1]
    return shown


def record_episodes(act, env_id: str, seeds: list[int], res: dict, seed: int, path: Path, label: str) -> None:
    """Replay the evaluation ``res`` (run from seed ``seed``) up to the last of the episodes ``seeds`` with
    ``act``, a policy loaded afresh (a generative policy's noise stream then restarts where the evaluation's
    did), rendering only those episodes into one video, each labelled with its seed and outcome; a replay whose
    outcome differs from the evaluation's is an error."""
    from lac.core.evaluate import evaluate
    from lac.core.video import Recorder

    index = [res["episode_seeds"].index(s) for s in seeds]
    recorder = Recorder(path, label, every=8, fps=12, only=tuple(index))
    again = evaluate(act, env_id, max(index) + 1, seed=seed, per_episode=True, recorder=recorder)
    for i in index:
        if again["episode_success"][i] != res["episode_success"][i]:
            raise UserError(
                f"episode seed {res['episode_seeds'][i]} replayed with success {again['episode_success'][i]}, "
                f"evaluated with {res['episode_success'][i]}: the policy or the environment is not deterministic"
            )
    recorder.close()


def _pct_or(figure: dict | None, missing: str) -> str:
    return missing if not figure or figure.get("success") is None else f"{100 * figure['success']:.1f}%"


def three_figures(c: dict) -> str:
    """A card's three figures side by side: its own evaluation, the run's at the carded step, fresh seeds."""
    run, fresh = c.get("run_evaluation"), c.get("fresh_evaluation")
    parts = [f"the card's {100 * c['success']:.1f}% (from seed {c['eval_seed']})"]
    if run is not None and run.get("success") is not None:
        parts.append(
            f"the run's own evaluation at step {run['step']}: {100 * run['success']:.1f}% ({run['episodes']} episodes)"
        )
    else:
        parts.append("the run's own evaluation at the carded step: not kept")
    if fresh is not None and fresh.get("success") is not None:
        parts.append(f"{fresh['episodes']} fresh episodes from seed {fresh['seed']}: {100 * fresh['success']:.1f}%")
    else:
        parts.append("fresh episodes: not measured")
    return "three figures for one policy, each a different set of episodes: " + "; ".join(parts)


def showcase_line(c: dict) -> str:
    """A card's first line: its name, and, below 50% success, that it is a baseline and not a showcase."""
    if c["success"] is not None and c["success"] < 0.5:
        return f"# zoo:{c['name']} (a baseline: {100 * c['success']:.0f}% success, below 50%)"
    return f"# zoo:{c['name']}"


def card_markdown(c: dict) -> str:
    par = c.get("parity") or {}
    trained = ", ".join(dict.fromkeys(x or "unrecorded" for x in c.get("trained_at_commit") or [])) or "unrecorded"
    seeds = c.get("video_seeds") or c["episode_seeds"][:1]
    outcome = dict(zip(c["episode_seeds"], c["episode_success"]))
    shows = " and ".join(f"seed {s} ({'success' if (outcome.get(s) or 0) >= 1 else 'no success'})" for s in seeds)
    return "\n".join(
        [
            showcase_line(c),
            "",
            f"- environment: `{c['env_id']}` (dataset `{c['dataset']}`)",
            f"- preset `{c['preset']}` (family {c['family']}), {c['training_step']} training steps, "
            f"seed {c['train_seed']}",
            f"- success {100 * c['success']:.1f}% over {c['episodes']} episodes (seeds {c['episode_seeds'][0]}, ...), "
            f"mean return {c['return_mean']:.1f}: this card's own evaluation (`lac eval` from seed {c['eval_seed']})",
            f"- {three_figures(c)}",
            f"- batch-1 latency p50 {1e3 * c['latency_p50_ms']:.1f} us (onnxruntime, {c['latency_iters']} calls, "
            f"measured when carded), {c['bytes'] / 1024:.0f} KiB, parity max |ONNX - JAX| {par.get('max_abs')}",
            _data_line(c),
            f"- trained at commit {trained}; carded at {c.get('commit_at_carding')}",
            f"- reproduce: `{c['reproduce']}`",
            f"- evaluate: `{c['evaluate']}`",
            *(["", f"![episodes: {shows}]({c['video']})", "", f"The video: {shows}."] if c.get("video") else []),
            "",
        ]
    )


def reproduce_card(cfg, run_dir: Path, training_step: int | None) -> str:
    """The command that trains the card's policy: a card from a checkpoint before the run's planned end (its
    offline steps, then its online ones) stops there; training does not read the planned steps, except CAC's
    schedule, kept as planned."""
    import dataclasses

    from lac.algo.actors import FAMILY_CLASSES
    from lac.report.runs import reproduce_command

    if training_step is not None and training_step < cfg.steps + cfg.online_steps:
        cfg = FAMILY_CLASSES[cfg.family].first_plan(cfg)  # (what stays as planned: CAC's schedule)
        offline = min(training_step, cfg.steps)
        cfg = dataclasses.replace(cfg, steps=offline, online_steps=training_step - offline)
    return reproduce_command(cfg, run_dir)


def _last_step(run_dir: Path) -> int | None:
    """The step of the run's newest checkpoint (None without one)."""
    return RunDir(run_dir).last_checkpoint_step()


def _data_line(c: dict) -> str:
    """The card's line on its training data: the file's digest and how it was made, or that the run recorded none
    (then the file the data directory held when it was carded, named as that)."""

    def made(p) -> str:
        if isinstance(p, dict):
            return f"generated by {p['generated_by']} with ogbench {p['ogbench_version']}, seed {p['seed']}"
        return str(p)

    if c.get("dataset_sha256"):
        return f"- data: sha256 `{c['dataset_sha256'][:16]}...`, {made(c.get('dataset_provenance'))}"
    line = f"- data: {c.get('dataset_provenance') or NOT_RECORDED}"
    if isinstance(at := c.get("dataset_at_carding"), dict) and at.get("dataset_sha256"):
        sha, how = at["dataset_sha256"][:16], made(at.get("dataset_provenance"))
        line += f"; the file here when carded: sha256 `{sha}...`, {how}"
    return line


def _dataset_record(cfg, run_meta: dict) -> dict:
    """The training data's digest and provenance as the run recorded them when it trained. A run from before runs
    recorded them has none: its card says so, and names apart the file the data directory held when it was carded
    (which the run may or may not have trained on)."""
    from lac.data.loading import dataset_record

    if "dataset_sha256" in run_meta:
        return {k: run_meta.get(k) for k in ("dataset_sha256", "dataset_provenance")}
    if cfg.dataset is not None:  # the user's own file: its config names it, whenever the run trained
        return dataset_record(cfg.env, cfg.dataset, cfg.data_dir)
    return {
        "dataset_sha256": None,
        "dataset_provenance": NOT_RECORDED,
        "dataset_at_carding": dataset_record(cfg.env, cfg.dataset, cfg.data_dir),
    }
