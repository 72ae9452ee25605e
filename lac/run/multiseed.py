"""Seeds in one process: several seeds of one configuration trained as one vmapped state on one device.

Each seed keeps what a single-seed run has: its own initialisation, its own batch sampler (seeded by the seed),
its own evaluation seeds, and its own standard run directory (config, logs, evaluations, checkpoints, summary),
so each is resumable and reportable on its own, and ``lac report`` reads them as seeds of one configuration. One
call of the vmapped update steps all of them (``updates_per_call`` steps of each, as a single run fuses them); the
dataset, the agent and the evaluation environment are shared, and the loop is the single run's
(`lac.run.train.run_loop`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from lac.config import Config
from lac.core.errors import UserError
from lac.run.bookkeeping import Bookkeeping
from lac.run.build import Run, default_run_dir, make_sampler, open_run, previous_metadata
from lac.run.train import Lanes, run_loop, stack_trees, take_tree


def parse_seeds(text: str) -> list[int]:
    """``"0-7"``, ``"0,2,5"`` or a mix (``"0-3,8"``) -> the seeds, in order, each once."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise UserError(f"--seeds takes seeds like 0-7 or 0,2,5, not {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UserError(f"--seeds {text!r}: give distinct seeds >= 0")
    return seeds


def seed_run_dirs(cfg: Config, seeds: list[int], pattern: str | None) -> list[Path]:
    """Each seed's run directory: ``pattern`` with ``{seed}`` filled in, else the default one per seed."""
    if pattern is None:
        return [default_run_dir(dataclasses.replace(cfg, seed=s)) for s in seeds]
    if "{seed}" not in pattern:
        raise UserError("with --seeds, --run-dir names each seed's directory with {seed}, e.g. runs/scene-{seed}")
    return [Path(pattern.format(seed=s)) for s in seeds]


def train_seeds(
    cfg: Config | None,
    seeds: list[int],
    run_dirs: list[Path] | None = None,
    resume: bool = False,
    log=print,
    settings: dict | None = None,
) -> list[dict]:
    """Train ``cfg`` for each of ``seeds`` as one vmapped state, or resume the seeds' ``run_dirs`` (all at one
    step; ``cfg`` None; ``settings``: the ``RESUME_SETTINGS`` to change, e.g. ``steps``); returns each seed's
    summary, as `lac.run.train.train` returns one."""
    if cfg is None and not resume:
        raise UserError("train_seeds needs a config, or resume=True with the seeds' run directories")
    dirs = run_dirs if run_dirs is not None else seed_run_dirs(cfg, seeds, None)  # type: ignore[arg-type]
    opened = [open_run(None if resume else dataclasses.replace(cfg, seed=s), d, resume, None, None, settings)  # type: ignore[type-var]
              for s, d in zip(seeds, dirs)]  # fmt: skip
    cfgs = [c for c, _ in opened]
    if cfgs[0].online_steps:
        raise UserError("--seeds trains offline (no online steps: fine-tune each seed's run on its own)")
    if [c.seed for c in cfgs] != list(seeds):
        raise UserError(f"the run directories hold seeds {[c.seed for c in cfgs]}, not {list(seeds)}")
    if len({dataclasses.replace(c, seed=0).to_json() for c in cfgs}) != 1:
        raise UserError("the runs given to --seeds differ in more than their seed; resume them one by one")
    first = Run.build(cfgs[0])
    agent = first.agent
    runs = [dataclasses.replace(first, cfg=c, metadata=dict(first.metadata)) for c in cfgs]
    books, states, starts = [], [], []
    for run, (c, d) in zip(runs, opened):
        state = agent.init(c.seed)
        run.metadata["param_counts"] = agent.param_counts(state)
        before = previous_metadata(d, run) if resume else {}
        book = Bookkeeping(run, d, make_sampler(run), log)
        start = 0
        if resume:
            state, start = book.resume(state, None)
        book.record_start(before, start)
        books.append(book)
        states.append(state)
        starts.append(start)
    if len(set(starts)) != 1:
        raise UserError(f"the seeds' runs stand at different steps {starts}: resume them one by one")
    state = run_loop(Lanes.seeds(books), stack_trees(states), starts[0])
    return [book.finish(take_tree(state, i), starts[0]) for i, book in enumerate(books)]
