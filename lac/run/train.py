"""The training loop (Algorithm 1): a run built from its config, its sampler, and the gradient steps between the
bookkeeping's logs, evaluations and checkpoints (lac.run.bookkeeping)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from lac import __version__
from lac.algo.agent import LAC
from lac.config import ONLINE_SETTINGS, RESUME_SETTINGS, Config, value_support
from lac.data.dataset import NStepSampler, OfflineDataset
from lac.data.loading import dataset_record, load_singletask
from lac.data.names import parse
from lac.data.trajectories import box_dict
from lac.run import checkpoint
from lac.run.bookkeeping import Bookkeeping, RunDirError
from lac.run.records import write_csv


def default_run_dir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.env}-{cfg.preset}-seed{cfg.seed}"


@dataclasses.dataclass
class Run:
    """Everything a run needs, built from a config (used by train, eval and export)."""

    cfg: Config
    agent: LAC
    env: object
    train_data: OfflineDataset
    metadata: dict

    @classmethod
    def build(cls, cfg: Config, make_env: bool = True) -> Run:
        if cfg.dataset is not None:
            from lac.data.own import load_own

            env, train_ds, info = load_own(cfg.dataset, cfg.eval_env, make_env=make_env)
            env_id, num_subtasks, spaces = info["env_id"], 1, (info["observation_space"], info["action_space"])
        else:
            name = parse(cfg.env)  # once: the loader takes the parsed name
            env, train_ds, _ = load_singletask(
                name, cfg.data_dir, generate_missing=cfg.generate_data, make_env=make_env, with_val=False
            )
            env_id, num_subtasks = name.env_id, name.num_subtasks
            spaces = (box_dict(env.observation_space), box_dict(env.action_space)) if env is not None else (None, None)
        st = train_ds.stats()
        v_min, v_max, reward_scale = value_support(cfg, st["reward_min"], st["reward_max"], num_subtasks)
        agent = LAC(cfg, train_ds.obs_dim, train_ds.act_dim, v_min, v_max)
        meta = {
            "lac_version": __version__,
            "jax_version": jax.__version__,
            "device": str(jax.devices()[0]),
            "env_id": env_id,
            "dataset": cfg.dataset or cfg.env,
            "dataset_stats": st,
            **dataset_record(cfg.env, cfg.dataset, cfg.data_dir),  # which file it trained on (sha256, provenance)
            "num_subtasks": num_subtasks,
            "support": {"kind": cfg.support, "v_min": v_min, "v_max": v_max, "num_atoms": cfg.num_atoms},
            "reward_scale": reward_scale,
            "family": agent.family.describe(),
            "critic": agent.critic_side.describe(agent.family.in_sample),
            "obs_dim": train_ds.obs_dim,
            "act_dim": train_ds.act_dim,
            "observation_space": spaces[0],
            "action_space": spaces[1],
        }
        if cfg.dataset is not None:
            meta["defaults"] = {"gamma": cfg.gamma, "alpha": cfg.alpha, "source": "ENV_DEFAULTS['own'] unless given"}
        return cls(cfg, agent, env, train_ds, meta)

    def new_env(self):
        """Another environment like ``env``, made the same way (the online phase's, a batched evaluation's)."""
        if self.cfg.dataset is not None:
            from lac.data.own import own_env

            return own_env(self.cfg.dataset, self.cfg.eval_env)
        from lac.core.evaluate import make_env

        return make_env(self.metadata["env_id"])


def load_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise RunDirError(f"{run_dir} is not a run directory (no config.json)")
    return Config.from_dict(json.loads(path.read_text()))


def steps_to_boundary(step: int, total: int, most: int, intervals: tuple[int, ...]) -> int:
    """How many gradient steps the next call runs from ``step``: ``most`` where that many fit before the run's end and
    the next multiple of each of ``intervals`` (a log, evaluation or checkpoint sees the state at its step), else one
    (so one fused program, of ``most`` steps, is ever compiled)."""
    ends = [total] + [(step // n + 1) * n for n in intervals]
    return most if step + most <= min(ends) else 1


def train(
    cfg: Config | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    steps: int | None = None,
    progress: bool | None = None,
    log: Callable[[str], None] = print,
    checkpoint_file: str | Path | None = None,
    settings: dict | None = None,
) -> dict:
    """Train a new run from ``cfg``, or resume ``run_dir`` from its saved config and latest checkpoint.

    Args:
        cfg: The configuration of a new run ([`make_config`][lac.config.make_config]); ``None`` on resume.
        run_dir: The run's directory (default: one under ``runs/`` named from the config).
        resume: Continue ``run_dir`` instead of starting it.
        steps: On resume, a new total of offline steps (it may extend the run).
        progress: Show a progress bar (default: the config's ``progress``).
        log: Where progress lines go.
        checkpoint_file: Resume from this checkpoint instead of the latest; the run's later checkpoints are set
            aside (renamed ``.ckpt_*.superseded``), as the run continues from there.
        settings: Other fields of ``RESUME_SETTINGS`` to change on resume (evaluation, logging, checkpoints).

    Returns:
        The final summary (success rates by step, the score, timings), also written to ``summary.json``.

    Raises:
        RunDirError: A new run into a directory that holds one, or a resume of a directory that holds none.
        ConfigError: A configuration, or a change on resume, that is refused.
        DivergenceError: The losses became non-finite (the last good checkpoint is kept).
    """
    cfg, run_dir = open_run(cfg, run_dir, resume, steps, progress, settings)
    run = Run.build(cfg)
    state = run.agent.init(cfg.seed)
    sampler = make_sampler(run)
    run.metadata["param_counts"] = run.agent.param_counts(state)
    before = previous_metadata(run_dir, run) if resume else {}
    book = Bookkeeping(run, run_dir, sampler, log)
    start = 0
    if resume:
        state, start = book.resume(state, checkpoint_file)
    book.record_start(before, start)
    update, fused = run.agent.jit_update(), run.agent.jit_fused_update()
    intervals = (cfg.log_every, cfg.checkpoint_every) + ((cfg.eval_every,) if book.eval_episodes else ())
    bar = progress_bar(cfg, start)
    book.clock(start)
    try:
        step = start
        while step < cfg.total_steps:
            state, info, chunk = _update_call(state, step, cfg, book, sampler, (update, fused), intervals, bar)
            step += chunk
            if bar is not None:
                bar.update(chunk)
            at_end = step == cfg.total_steps
            if step % cfg.log_every == 0 or at_end:
                book.log_metrics(
                    state, info if chunk == 1 else jax.tree_util.tree_map(lambda v: v[-1], info), step, bar
                )
            if book.eval_episodes and (step % cfg.eval_every == 0 or at_end):
                book.evaluate(state, step, bar)
            if step % cfg.checkpoint_every == 0 or at_end:
                book.save(state, step)
    finally:
        if bar is not None:
            bar.close()
        write_csv(run_dir / "metrics.jsonl", run_dir / "metrics.csv")
        book.trackers.flush()  # (closed by book.finish; flushed here when training stopped)
        book.saver.wait()  # (also when training stopped: the last checkpoint reaches the disk)
    return book.finish(state, start)


def _update_call(state, step: int, cfg: Config, book: Bookkeeping, sampler, updates, intervals, bar):
    """``(state, info, steps)``: the next call of the update from ``step`` on; offline, as many steps as reach the
    next log, evaluation or checkpoint in one call: K = ``updates_per_call`` where K steps fit before it, else one;
    online, one environment step and one gradient step on the mixed data."""
    update, fused = updates
    if step >= cfg.steps:  # online fine-tuning: one environment step, then one gradient step on both data
        if step == cfg.steps and book.eval_episodes and not any(e["step"] == step for e in book.evals):
            book.evaluate(state, step, bar)  # the offline policy's success, the "before" of the pair
        book.online_phase().step(state)
        state, info = update(state, book.batches.sample())
        return state, info, 1
    chunk = steps_to_boundary(step, cfg.steps, cfg.updates_per_call, intervals)
    if chunk == 1:
        state, info = update(state, sampler.sample())
    else:  # chunk steps in one call (each step's diagnostics stacked; a log reads the last)
        state, info = fused(state, sampler.sample_many(chunk))
    return state, info, chunk


def progress_bar(cfg: Config, start: int):
    """The training bar (None without ``progress``), starting at ``start``."""
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.total_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)


def open_run(
    cfg: Config | None,
    run_dir: str | Path | None,
    resume: bool,
    steps: int | None,
    progress: bool | None,
    settings: dict | None,
) -> tuple[Config, Path]:
    """The run's config and directory: a new run's (never over an existing run), or a resumed run's saved config
    with only ``RESUME_SETTINGS`` changed; the directory exists afterwards."""
    if resume:
        if run_dir is None:
            raise RunDirError("resume needs the run directory")
        cfg = load_config(Path(run_dir))
    if cfg is None:
        raise RunDirError("train needs a config (or resume=True with a run directory)")
    settings = {**(settings or {}), **{k: v for k, v in (("steps", steps), ("progress", progress)) if v is not None}}
    cfg = resumed_config(cfg, Path(run_dir) if resume and run_dir is not None else None, settings)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg)
    if not resume and (run_dir / "config.json").exists():
        raise RunDirError(
            f"{run_dir} already holds a run; continue it with --resume {run_dir} or pick another --run-dir"
        )
    if not resume and cfg.family == "cac" and cfg.consistency_horizon is None:
        cfg = dataclasses.replace(cfg, consistency_horizon=cfg.steps)  # the schedule is the first plan's
    cfg.validate()
    run_dir.mkdir(parents=True, exist_ok=True)
    return cfg, run_dir


def resumed_config(cfg: Config, run_dir: Path | None, settings: dict) -> Config:
    """``cfg`` as a resume of ``run_dir`` (or a fine-tune of it) may change it: only ``RESUME_SETTINGS`` and
    ``ONLINE_SETTINGS``, and once its online steps have begun, only their number (``run_dir`` None: a new run)."""
    not_free = sorted(set(settings) - set(RESUME_SETTINGS) - set(ONLINE_SETTINGS))
    if not_free:
        raise RunDirError(
            f"a resumed run keeps what it learns; {not_free} cannot change (only {RESUME_SETTINGS + ONLINE_SETTINGS})"
        )
    if run_dir is not None:
        check_online_settings(cfg, run_dir, settings)
    return dataclasses.replace(cfg, **settings)


def check_online_settings(cfg: Config, run_dir: str | Path, settings: dict) -> None:
    """Once a run's online steps have begun, its exploration, buffer and sampling are fixed, and its offline steps
    can no longer grow."""
    done = checkpoint.last_step(Path(run_dir) / "checkpoints")
    if done is None or done <= cfg.steps:
        return
    changed = sorted(k for k in (*ONLINE_SETTINGS[1:], "steps") if k in settings and settings[k] != getattr(cfg, k))
    if changed:
        raise RunDirError(
            f"{run_dir} is fine-tuning online past its {cfg.steps} offline steps: {changed} cannot change now "
            f"(only --online-steps can)"
        )


def make_sampler(run: Run) -> NStepSampler:
    """The run's n-step batch sampler (Appendix B), seeded by the run's seed."""
    cfg, family = run.cfg, run.agent.family
    return NStepSampler(
        run.train_data,
        cfg.n_step,
        cfg.gamma,
        cfg.batch_size,
        seed=cfg.seed,
        reward_scale=run.metadata["reward_scale"],
        action_clip=family.data_action_clip,
        next_actions=family.needs_next_actions,
    )


def previous_metadata(run_dir: Path, run: Run) -> dict:
    """A resumed run's recorded metadata ({} if none); refused when the dataset now gives another support."""
    if not (run_dir / "metadata.json").exists():
        return {}
    before = json.loads((run_dir / "metadata.json").read_text())
    if before.get("support") != run.metadata["support"] or before.get("reward_scale") != run.metadata["reward_scale"]:
        raise RunDirError(
            f"{run_dir} was trained with support {before.get('support')} and reward scale "
            f"{before.get('reward_scale')}; the dataset now gives {run.metadata['support']} and "
            f"{run.metadata['reward_scale']}. Was the dataset replaced? Resume with the original."
        )
    return before


def restore(
    run_dir: str | Path,
    checkpoint_file: str | Path | None = None,
    make_env: bool = True,
    inference: dict | None = None,
) -> tuple[Run, Any, int, Path]:
    """Load a run's config, agent and train state.

    Args:
        run_dir: The run's directory.
        checkpoint_file: A checkpoint other than the latest.
        make_env: Build the run's environment too (to evaluate or act); ``False`` for export alone.
        inference: ``INFERENCE_SETTINGS`` to act with instead of the trained ones (the state is the same).

    Returns:
        ``(run, state, step, checkpoint_path)``: the built run (config, agent, environment), its train state,
        the step it was saved at and the file.

    Raises:
        RunDirError: No run or no checkpoint there, or an inference setting that may not change.
    """
    from lac.config import INFERENCE_SETTINGS

    run_dir = Path(run_dir)
    cfg = load_config(run_dir)
    inference = {k: v for k, v in (inference or {}).items() if v is not None}
    if set(inference) - set(INFERENCE_SETTINGS):
        raise RunDirError(f"only {', '.join(INFERENCE_SETTINGS)} may change at inference, not {sorted(inference)}")
    if inference:
        cfg = dataclasses.replace(cfg, **inference).validate()
    run = Run.build(cfg, make_env=make_env)
    template = run.agent.init(cfg.seed)  # (the inference settings change no parameter's shape)
    if checkpoint_file is not None:
        state, _, step = checkpoint.load(Path(checkpoint_file), template)
        path = Path(checkpoint_file)
    else:
        found = checkpoint.latest(run_dir / "checkpoints", template)
        if found is None:
            raise RunDirError(f"{run_dir} has no loadable checkpoint in {run_dir / 'checkpoints'}")
        state, _, step, path = found
    return run, state, step, path
