"""``lac sweep``: a cross product of ordinary run directories, resumable and idempotent, on local processes or Ray.

A spec (TOML) names environments x presets x overrides x seeds::

    name = "puzzle3x3-t1"
    envs = ["puzzle-3x3-play-singletask-task1-v0"]
    presets = ["lac-s", "td3bc"]
    seeds = [0, 1, 2, 3]
    retries = 1                      # extra attempts for a run that fails (default 1)
    [set]                            # Config fields for every run
    steps = 100000
    eval_every = 10000
    [grid]                           # Config fields crossed with everything else
    n_step = [1, 4]
    [[variants]]                     # a list of configurations (a table each), crossed with the rest;
    [[variants]]                     # an empty table is the preset as it is
    critic_loss = "mse"
    [zoo_seed]                       # which seed of a preset docs/sweeps/harvest.sh --zoo cards (0; false: none)
    lac-s = 1

The sweep directory holds ``spec.toml`` (the spec as given), ``sweep.json`` (every cell's resolved
config), ``runs/<cell>/`` (ordinary run directories, the layout of ``lac train``), ``logs/<cell>.log``
and ``status.json`` (attempts and errors). Running the same sweep again skips finished runs,
resumes interrupted ones from their checkpoints (``--resume`` semantics, bit for bit) and retries
failed ones. Each run trains in its own process (`lac.sweep.cell`), which holds a lock on its
run directory, so two drivers never train one run at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from io import TextIOWrapper
from pathlib import Path
from typing import TYPE_CHECKING

from lac.core.atomic import atomic_write_text
from lac.core.errors import UserError
from lac.data import generate as generation  # (called through the module: tests stand in for it)
from lac.data.names import parse, shard_files
from lac.sweep.cell import (
    cell_command,
    cell_conflicts,
    learning_fields,
    main,
    planned_steps,
    run_state,
    sweep_id,
    thread_env,
    with_defaults,
)
from lac.sweep.spec import Cell, SweepSpecError, expand, read_spec
from lac.sweep.tally import Tally, View

if TYPE_CHECKING:
    from lac.data.names import DatasetName

Log = Callable[[str], object]

# ---- the sweep directory ---------------------------------------------------------------------


def prepare(spec_path: str | os.PathLike[str], sweep_dir: str | os.PathLike[str]) -> tuple[list[Cell], dict]:
    """Validate the spec and write (or check) the sweep directory; return the cells and the spec."""
    spec, text = read_spec(spec_path)
    cells = expand(spec)
    sweep_dir = Path(sweep_dir)
    record = sweep_dir / "sweep.json"
    before = json.loads(record.read_text()) if record.exists() else {}
    if before:
        old = {c["name"]: c["config"] for c in before["cells"]}
        # Only a started run is bound to its configuration; a field added to Config since the record
        # was written counts as its default (what the run had implicitly).
        changed = [
            c.name
            for c in cells
            if c.name in old
            and run_state(sweep_dir / "runs" / c.name, 0) != "new"
            and learning_fields(with_defaults(old[c.name])) != learning_fields(c.config)
        ]
        if changed:
            raise SweepSpecError(
                f"{sweep_dir} was started with a different configuration for {changed[:3]}; "
                f"use a new sweep directory (only steps, evaluation, logging, checkpoint and data_dir "
                f"settings may change)"
            )
    (sweep_dir / "runs").mkdir(parents=True, exist_ok=True)
    (sweep_dir / "logs").mkdir(exist_ok=True)
    atomic_write_text(sweep_dir / "spec.toml", text)
    atomic_write_text(
        record,
        json.dumps(
            {"id": before.get("id") or uuid.uuid4().hex, "spec": spec, "cells": [dataclasses.asdict(c) for c in cells]},
            indent=2,
        )
        + "\n",
    )
    return cells, spec


# ---- the driver ------------------------------------------------------------------------------


def run_sweep(
    spec_path: str | os.PathLike[str],
    sweep_dir: str | os.PathLike[str],
    engine: str = "local",
    jobs: int | None = None,
    cpus_per_run: int | None = None,
    gpus_per_run: float = 0.0,
    address: str | None = None,
    progress: bool = True,
    poll: float = 1.0,
    log: Log = print,
    only: list[str] | None = None,
    seeds_together: bool = False,
) -> dict:
    """Run every unfinished cell of a sweep spec (or the cells named in ``only``, in the spec's order).

    Args:
        spec_path: The sweep's TOML spec (environments x presets x seeds, a grid, settings).
        sweep_dir: Its directory: the spec's copy, one run directory per cell, logs and status.
        engine: ``local`` (child processes on this machine) or ``ray`` (one Ray task per run).
        jobs: Runs at once (local engine; default: the cores over ``cpus_per_run``).
        cpus_per_run: Cores each run is pinned to (local) or asks Ray for.
        gpus_per_run: GPUs each run asks Ray for.
        address: The Ray cluster to join (default: start one here).
        progress: Show a progress bar.
        poll: Seconds between status checks.
        log: Where progress lines go.
        only: Cell names to run, of those the spec makes.
        seeds_together: The seeds of one configuration train as one vmapped state in one process (local engine,
            ``lac train --seeds``).

    Returns:
        ``{"done": [...], "failed": {name: error}, "skipped": [...]}``.

    Raises:
        UserError: An unknown engine or cell name, or a spec that does not parse.
    """
    if engine not in ("local", "ray"):
        raise UserError(f"unknown engine {engine!r}; choose local or ray")
    if seeds_together and engine != "local":
        raise UserError("--seeds-together runs on the local engine (a Ray task trains one run)")
    sweep_dir = Path(sweep_dir)
    cells, spec = prepare(spec_path, sweep_dir)
    cells = _only(cells, only)
    state = _initial_state(cells, sweep_dir)
    skipped = [n for n, s in state.items() if s == "done"]
    log(
        f"sweep {sweep_dir}: {len(cells)} runs, {len(skipped)} already finished, "
        f"{len(cells) - len(skipped)} to run on the {engine} engine"
    )
    view = View(cells, sweep_dir, progress)
    tally = Tally(sweep_dir, cells, state, spec.get("retries", 1), view, log)
    attempts, finish, failed = tally.attempts, tally.finish, tally.failed
    try:
        if engine == "local":
            _generate_data(cells, state, view, log)
            groups = seed_groups(cells) if seeds_together else {c.name: [c.name] for c in cells}
            _local(cells, sweep_dir, state, attempts, finish, view, jobs, cpus_per_run, poll, groups)
        else:
            _ray(cells, sweep_dir, state, attempts, finish, view, cpus_per_run or 1, gpus_per_run, address, poll)
    finally:
        view.close()
    done = [n for n, s in state.items() if s == "done"]
    failures = {n: failed[n] for n, s in state.items() if s == "failed"}
    result = {"done": done, "failed": failures, "skipped": skipped}
    log(f"sweep {sweep_dir}: {len(done)}/{len(cells)} runs done" + (f", {len(failures)} failed:" if failures else ""))
    for n, err in failures.items():
        log(f"  {n}: {err} (log: {sweep_dir / 'logs' / (n + '.log')})")
    return result


def _only(cells: list, only: list[str] | None) -> list:
    """The cells ``--only`` names, in the spec's order (all of them without it); an unknown name is refused."""
    if not only:
        return cells
    unknown = sorted(set(only) - {c.name for c in cells})
    if unknown:
        raise SweepSpecError(
            f"--only names cells the spec does not have: {', '.join(unknown)}; "
            f"its cells are {', '.join(c.name for c in cells)}"
        )
    return [c for c in cells if c.name in only]


def _initial_state(cells: list, sweep_dir: Path) -> dict[str, str]:
    """``done`` for each cell whose run is finished as this sweep's configuration, else ``queued`` (a run of another
    configuration is not this cell's: its process reports the conflict)."""
    ident, state = sweep_id(sweep_dir), {}
    for c in cells:
        run_dir = sweep_dir / "runs" / c.name
        at_end = run_state(run_dir, planned_steps(c.config)) == "done"
        state[c.name] = "done" if at_end and not cell_conflicts(run_dir, c.config, ident) else "queued"
    return state


def _cores() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))


def _generate_data(cells: list[Cell], state: dict[str, str], view: View, log: Log) -> None:
    """Generate each missing dataset that queued runs would generate, once, on all the sweep's cores, before
    they start: otherwise the first run generates it on its own share while the others wait for it."""
    wanted: dict[tuple[str, str | None], DatasetName] = {}
    for c in cells:
        cfg = c.config
        if state[c.name] != "queued" or not cfg.get("generate_data") or cfg.get("dataset") is not None:
            continue
        try:
            name = parse(cfg["env"])
        except UserError:
            continue  # the run reports it
        if name.generatable and not all(p.exists() for pair in shard_files(name, cfg.get("data_dir")) for p in pair):
            wanted.setdefault((name.base, cfg.get("data_dir")), name)
    workers = len(_cores())
    for (base, data_dir), name in wanted.items():
        view.write(f"generating {base} for the sweep's runs first ({workers} workers)", log)
        try:
            generation.generate(name, data_dir, workers=workers, progress=view.bar is not None)
        except UserError as e:  # the runs that need it fail with this error, the others go on
            view.write(f"could not generate {base}: {e}", log)


def _local(
    cells: list[Cell],
    sweep_dir: Path,
    state: dict[str, str],
    attempts: dict[str, int],
    finish: Callable[[str, int], bool],
    view: View,
    jobs: int | None,
    cpus_per_run: int | None,
    poll: float,
    groups: dict[str, list[str]] | None = None,
) -> None:
    """Run the queued cells ``jobs`` at a time, each process pinned to its cores; ``groups``: the cells that one
    process trains together (each cell alone by default)."""
    groups = groups or {c.name: [c.name] for c in cells}
    cores = _cores()
    if cpus_per_run is None:
        cpus_per_run = max(1, len(cores) // jobs) if jobs else 1
    jobs = jobs or max(1, len(cores) // cpus_per_run)
    # Each concurrent run gets its own share of the cores (pinned), and thread pools of that size.
    slots = [[cores[(i * cpus_per_run + k) % len(cores)] for k in range(cpus_per_run)] for i in range(jobs)]
    running: dict[str, tuple[subprocess.Popen[bytes], int, TextIOWrapper]] = {}
    free = list(range(jobs))
    order = [c.name for c in cells]
    try:
        while True:
            for name in order:
                if not free:
                    break
                if state[name] == "queued":
                    members = [n for n in groups[name] if state[n] == "queued"]
                    key = ",".join(members)  # one cell, or seeds that one process trains together
                    slot = free.pop(0)
                    for n in members:
                        attempts[n] += 1
                        state[n] = "running"
                        if n != members[0]:
                            with open(sweep_dir / "logs" / f"{n}.log", "a") as note:
                                note.write(f"trained in one process with {key} (log: {members[0]}.log)\n")
                    logf = open(sweep_dir / "logs" / f"{members[0]}.log", "a")  # noqa: SIM115 - closed when it ends
                    env = {**os.environ, **thread_env(len(slots[slot])), "LAC_SWEEP_ENGINE": "local"}
                    proc = subprocess.Popen(
                        cell_command(sweep_dir, key, slots[slot], parent=os.getpid()),
                        stdout=logf,
                        stderr=subprocess.STDOUT,
                        env=env,
                        start_new_session=True,
                    )
                    running[key] = (proc, slot, logf)
            for key, (proc, slot, logf) in list(running.items()):
                rc = proc.poll()
                if rc is not None:
                    logf.close()
                    del running[key]
                    free.append(slot)
                    for n in key.split(","):
                        finish(n, rc)
            view.update(state)
            if not running and not any(s == "queued" for s in state.values()):
                return
            time.sleep(poll)
    finally:
        for proc, _, logf in running.values():  # interrupted driver: stop the runs it started
            proc.kill()
            proc.wait()
            logf.close()


def seed_groups(cells: list[Cell]) -> dict[str, list[str]]:
    """Each cell's group: the cells whose configurations differ only in the seed, in the spec's order."""
    by_key: dict[str, list[str]] = {}
    for c in cells:
        by_key.setdefault(json.dumps({k: v for k, v in c.config.items() if k != "seed"}, sort_keys=True), []).append(
            c.name
        )
    return {n: names for names in by_key.values() for n in names}


def _ray_task(sweep_dir: str, name: str, env: dict) -> int:
    """One cell inside a Ray worker: the same ``_cell`` process, its output in the sweep's log."""
    with open(Path(sweep_dir) / "logs" / f"{name}.log", "a") as logf:
        return subprocess.run(
            cell_command(sweep_dir, name, parent=os.getpid()),
            stdout=logf,
            stderr=subprocess.STDOUT,
            env={**os.environ, **env},
        ).returncode


def _ray(
    cells: list[Cell],
    sweep_dir: Path,
    state: dict[str, str],
    attempts: dict[str, int],
    finish: Callable[[str, int], bool],
    view: View,
    cpus_per_run: int,
    gpus_per_run: float,
    address: str | None,
    poll: float,
) -> None:
    try:
        import ray  # (the ray extra)
    except ImportError as e:
        raise UserError("the ray engine needs Ray: pip install 'lac-rl[ray]'") from e
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False, include_dashboard=False)
    task = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)(_ray_task)
    env = {**thread_env(int(max(1, cpus_per_run))), "LAC_SWEEP_ENGINE": "ray"}
    pending = {}

    def submit(name: str) -> None:
        attempts[name] += 1
        state[name] = "running"
        pending[task.remote(str(sweep_dir.resolve()), name, env)] = name

    for c in cells:
        if state[c.name] == "queued":
            submit(c.name)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=poll)
            for ref in ready:
                name = pending.pop(ref)
                try:
                    rc = ray.get(ref)
                except Exception as e:  # the task itself died (node lost, ...)
                    rc = 1
                    with open(sweep_dir / "logs" / f"{name}.log", "a") as f:
                        f.write(f"ray task failed: {type(e).__name__}: {str(e).splitlines()[0][:200]}\n")
                if finish(name, rc):
                    submit(name)
            view.update(state)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


# ``python -m lac.sweep.engine _cell ...``: the per-run command of sweep drivers written before lac.sweep.cell
if __name__ == "__main__":
    sys.exit(main())
