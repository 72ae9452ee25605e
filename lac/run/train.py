"""The training loop (Algorithm 1): a run built from its config (lac.run.build), its sampler, and the gradient
steps between the bookkeeping's logs, evaluations and checkpoints (lac.run.bookkeeping); `restore` loads a run."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from lac.config import INFERENCE_SETTINGS, Config
from lac.run import checkpoint
from lac.run.bookkeeping import Bookkeeping
from lac.run.build import Run, make_sampler, open_run, previous_metadata
from lac.run.errors import RunDirError
from lac.run.records import load_config, write_csv
from lac.run.rundir import RunDir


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
    state = run_loop(Lanes.one(book), state, start)
    return book.finish(state, start)


@dataclasses.dataclass
class Lanes:
    """The runs one loop trains: one run's state, or the states of K seeds of one configuration stacked on a
    leading axis and stepped by one vmapped update (lac.run.multiseed). ``update`` takes one batch (of each seed),
    ``fused`` a chunk of them (``lax.scan``)."""

    books: list[Bookkeeping]
    stacked: bool
    update: Callable
    fused: Callable

    @classmethod
    def one(cls, book: Bookkeeping) -> Lanes:
        agent = book.run.agent
        return cls([book], False, agent.jit_update(), agent.jit_fused_update())

    @classmethod
    def seeds(cls, books: list[Bookkeeping]) -> Lanes:
        agent = books[0].run.agent  # (one agent: the seeds differ in their states and samplers only)
        update = jax.jit(jax.vmap(agent.update), donate_argnums=(0,))
        fused = jax.jit(lambda s, b: jax.lax.scan(jax.vmap(agent.update), s, b), donate_argnums=(0,))
        return cls(books, True, update, fused)

    def batch(self) -> dict:
        """The next batch of each run (stacked on the seeds' axis)."""
        if not self.stacked:
            return self.books[0].batches.sample()
        return stack_trees([b.sampler.sample() for b in self.books])

    def batches(self, chunk: int) -> dict:
        """The next ``chunk`` batches of each run: ``[chunk, ...]``, or ``[chunk, seed, ...]`` for seeds."""
        if not self.stacked:
            return self.books[0].sampler.sample_many(chunk)
        many = [b.sampler.sample_many(chunk) for b in self.books]
        return {key: np.stack([m[key] for m in many], axis=1) for key in many[0]}

    def members(self, state, info):
        """Each run's bookkeeping with its own state and diagnostics."""
        if not self.stacked:
            yield self.books[0], state, info
            return
        for i, book in enumerate(self.books):
            yield book, take_tree(state, i), take_tree(info, i)


def stack_trees(trees):
    """Trees of one structure -> one tree of their leaves stacked on a new leading axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def take_tree(tree, i: int):
    """Entry ``i`` of every leaf along the leading axis."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def run_loop(lanes: Lanes, state, start: int):
    """Algorithm 1's loop from step ``start`` to the run's last: gradient steps in calls that end at each log,
    evaluation and checkpoint, where each run's bookkeeping sees its state. Returns the last state."""
    cfg, first = lanes.books[0].cfg, lanes.books[0]
    intervals = (cfg.log_every, cfg.checkpoint_every) + ((cfg.eval_every,) if first.eval_episodes else ())
    bar = progress_bar(cfg, start)
    for book in lanes.books:
        book.clock(start)
    try:
        step = start
        while step < cfg.total_steps:
            state, info, chunk = _update_call(state, step, cfg, lanes, intervals, bar)
            step += chunk
            if bar is not None:
                bar.update(chunk)
            at_end = step == cfg.total_steps
            logs = step % cfg.log_every == 0 or at_end
            evals = bool(first.eval_episodes) and (step % cfg.eval_every == 0 or at_end)
            saves = step % cfg.checkpoint_every == 0 or at_end
            if logs or evals or saves:
                last = info if chunk == 1 else jax.tree_util.tree_map(lambda v: v[-1], info)  # a chunk's last step
                for book, one, one_info in lanes.members(state, last):
                    if logs:
                        book.log_metrics(one, one_info, step, bar)
                    if evals:
                        book.evaluate(one, step, bar)
                    if saves:
                        book.save(one, step)
    finally:
        if bar is not None:
            bar.close()
        for book in lanes.books:
            write_csv(book.dir.metrics_file, book.dir.metrics_csv)
            book.trackers.flush()  # (closed by book.finish; flushed here when training stopped)
            book.saver.wait()  # (also when training stopped: the last checkpoint reaches the disk)
    return state


def _update_call(state, step: int, cfg: Config, lanes: Lanes, intervals, bar):
    """``(state, info, steps)``: the next call of the update from ``step`` on; offline, as many steps as reach the
    next log, evaluation or checkpoint in one call: K = ``updates_per_call`` where K steps fit before it, else one;
    online (one run), one environment step and one gradient step on the mixed data."""
    if step >= cfg.steps:  # online fine-tuning: one environment step, then one gradient step on both data
        (book,) = lanes.books
        if step == cfg.steps and book.eval_episodes and not any(e["step"] == step for e in book.evals):
            book.evaluate(state, step, bar)  # the offline policy's success, the "before" of the pair
        book.online_phase().step(state)
        state, info = lanes.update(state, lanes.batch())
        return state, info, 1
    chunk = steps_to_boundary(step, cfg.steps, cfg.updates_per_call, intervals)
    if chunk == 1:
        state, info = lanes.update(state, lanes.batch())
    else:  # chunk steps in one call (each step's diagnostics stacked; a log reads the last)
        state, info = lanes.fused(state, lanes.batches(chunk))
    return state, info, chunk


def progress_bar(cfg: Config, start: int):
    """The training bar (None without ``progress``), starting at ``start``."""
    if not cfg.progress:
        return None
    return tqdm(total=cfg.total_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)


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
        found = checkpoint.latest(RunDir(run_dir).checkpoints_dir, template)
        if found is None:
            raise RunDirError(f"{run_dir} has no loadable checkpoint in {run_dir / 'checkpoints'}")
        state, _, step, path = found
    return run, state, step, path
