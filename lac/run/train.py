"""The training loop: progress, evaluation, checkpoints, logs, plots, resume, divergence guard."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from pathlib import Path

import jax

from lac import __version__
from lac.algo.agent import LAC, TrainState
from lac.config import ONLINE_SETTINGS, RESUME_SETTINGS, Config, value_support
from lac.core.atomic import atomic_write_text
from lac.core.errors import UserError
from lac.core.evaluate import evaluate
from lac.core.procs import source_commit
from lac.data.dataset import NStepSampler
from lac.data.loading import load_singletask
from lac.data.names import parse
from lac.data.own import to_env_action
from lac.data.trajectories import box_dict
from lac.run import checkpoint
from lac.run.records import _truncate_jsonl, _write_csv, final_return, final_score, plot_curves


class DivergenceError(UserError):
    """A loss became non-finite; the run stopped and kept its last good checkpoint."""


class RunDirError(UserError):
    pass


def default_run_dir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.env}-{cfg.preset}-seed{cfg.seed}"


@dataclasses.dataclass
class Run:
    """Everything a run needs, built from a config (used by train, eval and export)."""

    cfg: Config
    agent: LAC
    env: object
    train_data: object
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


def load_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise RunDirError(f"{run_dir} is not a run directory (no config.json)")
    return Config.from_dict(json.loads(path.read_text()))


def training_segment(run_dir: Path, start: int) -> dict:
    """Where and how one start or resume of a run trained: a run's metadata keeps one entry per segment
    (``engine`` and ``sweep_id``: the sweep engine and sweep directory that launched it, as ``lac sweep`` sets
    ``LAC_SWEEP_ENGINE`` and ``LAC_SWEEP_ID``; None otherwise)."""
    return {
        "from_step": int(start),
        "run_dir": str(Path(run_dir).resolve()),
        "host": socket.gethostname(),
        "engine": os.environ.get("LAC_SWEEP_ENGINE") or None,
        "sweep_id": os.environ.get("LAC_SWEEP_ID") or None,
        "lac_version": __version__,
        "device": str(jax.devices()[0]),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source_commit": source_commit(),
    }


def steps_to_boundary(step: int, total: int, most: int, intervals: tuple[int, ...]) -> int:
    """How many gradient steps the next call runs from ``step``: at most ``most``, and never past the run's end or
    the next multiple of any of ``intervals`` (a log, evaluation or checkpoint sees the state at its step)."""
    ends = [total] + [(step // n + 1) * n for n in intervals]
    return max(1, min(most, min(ends) - step))


def train(
    cfg: Config | None = None,
    run_dir: str | Path | None = None,
    resume: bool = False,
    steps: int | None = None,
    progress: bool | None = None,
    log=print,
    checkpoint_file: str | Path | None = None,
    settings: dict | None = None,
) -> dict:
    """Train a new run from ``cfg``, or resume ``run_dir`` (its saved config; ``steps`` may extend it).

    ``settings``: other fields of ``RESUME_SETTINGS`` to change on resume (evaluation, logging, checkpoints).

    ``checkpoint_file``: resume from this checkpoint of the run instead of the latest; the run's
    later checkpoints are set aside (renamed ``.ckpt_*.superseded``), as the run continues from there.

    Returns the final summary, also written to ``summary.json``.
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
        _write_csv(run_dir / "metrics.jsonl", run_dir / "metrics.csv")
        book.saver.wait()  # (also when training stopped: the last checkpoint reaches the disk)
    return book.finish(state, start)


def _update_call(state, step: int, cfg: Config, book: Bookkeeping, sampler, updates, intervals, bar):
    """``(state, info, steps)``: the next call of the update from ``step`` on; offline, as many steps as reach the
    next log, evaluation or checkpoint in one call (``updates_per_call`` at most); online, one environment step and
    one gradient step on the mixed data."""
    update, fused = updates
    if step >= cfg.steps:  # online fine-tuning: one environment step, then one gradient step on both data
        if book.online is None and book.eval_episodes and not any(e["step"] == step for e in book.evals):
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
    settings = dict(settings or {})
    not_free = sorted(set(settings) - set(RESUME_SETTINGS) - set(ONLINE_SETTINGS))
    if not_free:
        raise RunDirError(
            f"a resumed run keeps what it learns; {not_free} cannot change (only {RESUME_SETTINGS + ONLINE_SETTINGS})"
        )
    if resume:
        check_online_settings(cfg, run_dir, settings)
    overrides = {**settings, **{k: v for k, v in (("steps", steps), ("progress", progress)) if v is not None}}
    cfg = dataclasses.replace(cfg, **overrides)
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


def check_online_settings(cfg: Config, run_dir: str | Path, settings: dict) -> None:
    """Once a run's online steps have begun, its exploration, buffer and sampling are fixed, and its offline steps
    can no longer grow."""
    done = checkpoint.list_checkpoints(Path(run_dir) / "checkpoints")
    if not done or int(done[-1].name[5:14]) <= cfg.steps:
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


class Bookkeeping:
    """Everything around the gradient steps of one run: resume, the run's records, logs, evaluations,
    checkpoints, the divergence guard and the summary."""

    def __init__(self, run: Run, run_dir: Path, sampler: NStepSampler, log) -> None:
        self.run, self.cfg, self.run_dir, self.sampler, self.log = run, run.cfg, run_dir, sampler, log
        self.ckpt_dir = run_dir / "checkpoints"
        self.evals: list[dict] = []
        self.wall_before = 0.0
        self.host_policy = run.agent.host_policy()
        self.batched_policy = lambda: run.agent.host_policy(batched=True)  # (eval_envs > 1)
        self.eval_envs = [run.env] if run.env is not None else []
        self.eval_episodes = self.cfg.eval_episodes if run.env is not None else 0
        self.space = run.metadata["action_space"] or {"low": -1.0, "high": 1.0}
        self.saver = checkpoint.BackgroundSaver()  # offline checkpoints are written while training goes on
        self.online, self.online_saved = None, None  # the online collector (from the first online step) and its save
        self.batches = sampler  # what the online phase draws from (offline and online together)

    def online_phase(self):
        """The online collector (built at the first online step): its environment, buffer and batches."""
        if self.online is None:
            from lac.run import online

            if self.run.env is None:
                raise online.OnlineError(
                    f"fine-tuning online needs an environment; {self.cfg.dataset} names none (give --eval-env ID)"
                )
            from lac.core.evaluate import make_env

            data = self.run.train_data
            buffer = online.OnlineBuffer(self.cfg.online_buffer_size, data.obs_dim, data.act_dim)
            env = make_env(self.run.metadata["env_id"] if self.cfg.dataset is None else self.cfg.eval_env)
            self.online = online.OnlineCollector(self.run.agent, self.cfg, env, buffer, self.space)
            self.batches = online.MixedSampler(self.sampler, buffer, half=self.cfg.online_sampling == "half")
            if self.online_saved is not None:
                online.load_buffer(self.ckpt_dir, self.online_saved["buffer"], buffer)
                self.online.set_state(self.online_saved["collector"])
        return self.online

    def resume(self, state: TrainState, checkpoint_file: str | Path | None) -> tuple[TrainState, int]:
        """The state and step to continue from (the named checkpoint, else the latest; none: step 0); the logs
        are cut back to that step."""
        if checkpoint_file is not None:
            found = _from_checkpoint(Path(checkpoint_file), self.ckpt_dir, state)
        else:
            found = checkpoint.latest(self.ckpt_dir, state)
        start, self.online_saved = 0, None
        if found is not None:
            state, extra, start, path = found
            self.online_saved = extra.get("online")
            self.sampler.set_state(extra["sampler"])
            self.evals = extra["evals"]
            self.wall_before = extra.get("wall_seconds", 0.0)
            self.log(f"resuming {self.run_dir} from {path.name} (step {start})")
        else:
            self.log(f"no checkpoint in {self.ckpt_dir}: starting {self.run_dir} from step 0")
        _truncate_jsonl(self.run_dir / "metrics.jsonl", start)
        _truncate_jsonl(self.run_dir / "eval.jsonl", start)
        return state, start

    def record_start(self, before: dict, start: int) -> None:
        """config.json and metadata.json (with this segment in its history), and the run's one-line summary."""
        cfg, run, agent = self.cfg, self.run, self.run.agent
        run.metadata["history"] = [*before.get("history", []), training_segment(self.run_dir, start)]
        if "finetuned_from" in before:  # (lac finetune): the offline run it continues
            run.metadata["finetuned_from"] = before["finetuned_from"]
        atomic_write_text(self.run_dir / "config.json", cfg.to_json() + "\n")
        atomic_write_text(self.run_dir / "metadata.json", json.dumps(run.metadata, indent=2) + "\n")
        counts = run.metadata["param_counts"]
        self.log(
            f"run {self.run_dir}: critic {counts['critic']:,} params ({cfg.critic}, {cfg.critic_loss}, "
            f"x{cfg.critic_ensemble}), {cfg.family} actor {counts['actor']:,} params {list(cfg.actor_hidden)}; "
            f"support [{agent.v_min:g}, {agent.v_max:g}] x {cfg.num_atoms}, reward scale "
            f"{run.metadata['reward_scale']:g}, gamma {cfg.gamma}, n {cfg.n_step}, alpha {cfg.alpha} "
            f"({cfg.actor_loss}); device {jax.devices()[0]}"
        )
        if cfg.eval_episodes and run.env is None:
            self.log(
                f"no evaluation environment for {cfg.dataset}: training without evaluation (give --eval-env ID, "
                f"a registered Gymnasium id, to evaluate)"
            )

    def clock(self, start: int) -> None:
        self.t0 = time.time()
        self.t_log, self.s_log = self.t0, start

    def log_metrics(self, state: TrainState, info: dict, step: int, bar) -> None:
        """One row of metrics.jsonl: the step's diagnostics (one transfer from the device) and the rate."""
        self.check_finite(state)
        now = time.time()
        rec = {
            "step": step,
            **{k: float(v) for k, v in jax.device_get(info).items()},
            **(self.online.summary() if self.online is not None else {}),
            "steps_per_sec": (step - self.s_log) / max(now - self.t_log, 1e-9),
            "wall_seconds": self.wall_before + now - self.t0,
        }
        self.t_log, self.s_log = now, step
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if bar is not None:
            bar.set_postfix(
                critic=f"{rec['critic_loss']:.4g}", actor=f"{rec['actor_loss']:.4g}", q=f"{rec['q_mean']:.4g}",
                refresh=False,
            )  # fmt: skip

    def evaluate(self, state: TrainState, step: int, bar) -> dict:
        """Appendix B: ``eval_episodes`` seeded episodes; their seeds (and a family's noise) depend on the step
        only, not on how the run got there."""
        self.check_finite(state)
        seed = self.cfg.seed * 1_000_003 + step
        n = min(self.cfg.eval_envs, self.eval_episodes)
        act = (self.host_policy if n == 1 else self.batched_policy())(state, seed)
        if n > 1 and len(self.eval_envs) < n:  # built once, kept for the run's later evaluations
            from lac.core.evaluate import make_env

            self.eval_envs += [make_env(self.run.metadata["env_id"] if self.cfg.dataset is None else self.cfg.eval_env)
                               for _ in range(n - len(self.eval_envs))]  # fmt: skip
        low, high = self.space["low"], self.space["high"]
        envs = self.run.env if n == 1 else self.eval_envs
        res = evaluate(lambda o: to_env_action(act(o), low, high), envs, self.eval_episodes, seed=seed, envs=n)
        rec = {"step": step, **res}
        self.evals.append(rec)
        with open(self.run_dir / "eval.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        plot_curves(self.run_dir)
        msg = (
            f"step {step}: "
            + (f"success {100 * rec['success']:.1f}%, " if rec["success"] is not None else "")
            + f"return {rec['return_mean']:.1f} +- {rec['return_std']:.1f} over {rec['episodes']} episodes"
        )
        (bar.write if bar is not None else self.log)(msg)
        return rec

    def check_finite(self, state: TrainState) -> None:
        bad = int(state.first_bad_step)
        if bad >= 0:
            self.saver.wait()
            last = checkpoint.list_checkpoints(self.ckpt_dir)
            where = f"the last good checkpoint is {last[-1]}" if last else "no checkpoint was written yet"
            agent = self.run.agent
            raise DivergenceError(
                f"non-finite loss at step {bad}; training stopped and {where}. Try a lower --lr, "
                f"a categorical critic, or check the support [{agent.v_min:g}, {agent.v_max:g}]."
            )

    def save(self, state: TrainState, step: int, wall: float | None = None) -> None:
        self.check_finite(state)
        wall = self.wall_before + time.time() - self.t0 if wall is None else wall
        extra = {"sampler": self.sampler.get_state(), "evals": self.evals, "wall_seconds": wall}
        if self.online is not None:  # the buffer first, so a checkpoint never names a file not yet written
            from lac.run import online

            extra["online"] = {
                "buffer": online.save_buffer(self.ckpt_dir, step, self.online.buffer),
                "collector": self.online.get_state(),
            }
        if self.online is None:
            self.saver.save(self.ckpt_dir, state, step, extra, keep=self.cfg.keep_checkpoints)
        else:  # (at once: the buffer files are pruned against the checkpoints on disk)
            self.saver.wait()
            checkpoint.save(self.ckpt_dir, state, step, extra, keep=self.cfg.keep_checkpoints)
            online.prune_buffers(self.ckpt_dir)

    def finish(self, state: TrainState, start: int) -> dict:
        """summary.json (the score: Appendix B's mean of the last three evaluations) and the learning curve."""
        cfg = self.cfg
        if self.online is None and self.online_saved is not None:  # a finished run resumed: its online record
            self.online_phase()
        self.saver.wait()
        if start >= cfg.total_steps and not checkpoint.list_checkpoints(self.ckpt_dir):
            self.save(state, start, self.wall_before)
            self.saver.wait()
        summary = {
            "run_dir": str(self.run_dir),
            "env": cfg.env,
            "preset": cfg.preset,
            "seed": cfg.seed,
            "steps": cfg.total_steps,
            **({"offline_steps": cfg.steps, "online_steps": cfg.online_steps} if cfg.online_steps else {}),
            **(self.online.summary() if self.online is not None else {}),
            "score": final_score(self.evals),
            "return": final_return(self.evals),
            "evals": self.evals,
            "param_counts": self.run.metadata["param_counts"],
            "wall_seconds": self.wall_before + time.time() - self.t0,
        }
        atomic_write_text(self.run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        plot_curves(self.run_dir)
        return summary


def _from_checkpoint(path: Path, ckpt_dir: Path, template):
    """Load a named checkpoint of this run; drop the run's later ones (they would shadow it on the next resume)."""
    if path.resolve().parent != ckpt_dir.resolve():
        raise RunDirError(f"{path} is not a checkpoint of this run (its checkpoints are in {ckpt_dir})")
    state, extra, step = checkpoint.load(path, template)
    for later in checkpoint.list_checkpoints(ckpt_dir):
        if later.name > path.name:
            later.rename(later.with_name(f".{later.name}.superseded"))
    return state, extra, step, path


def restore(
    run_dir: str | Path,
    checkpoint_file: str | Path | None = None,
    make_env: bool = True,
    inference: dict | None = None,
):
    """Load a run's config, agent and train state: ``(run, state, step, checkpoint_path)``. ``inference``:
    INFERENCE_SETTINGS to act with instead of the trained ones (the state is the same)."""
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
