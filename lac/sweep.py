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

The sweep directory holds ``spec.toml`` (the spec as given), ``sweep.json`` (every cell's resolved
config), ``runs/<cell>/`` (ordinary run directories, the layout of ``lac train``), ``logs/<cell>.log``
and ``status.json`` (attempts and errors). Running the same sweep again skips finished runs,
resumes interrupted ones from their checkpoints (``--resume`` semantics, bit for bit) and retries
failed ones. Each run trains in its own process (``python -m lac.sweep _cell``), which holds a lock
on its run directory, so two drivers never train one run at once.
"""

from __future__ import annotations

import ctypes
import dataclasses
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from lac.atomic import atomic_write_text
from lac.errors import UserError
from lac.sweep_spec import Cell, SweepSpecError, expand, read_spec  # noqa: F401  (re-exported)

BUSY_EXIT = 75  # the run directory is being trained by another process
CONFLICT_EXIT = 65  # the run directory holds a run of another configuration (a retry cannot help)


# ---- the sweep directory ---------------------------------------------------------------------

def prepare(spec_path, sweep_dir) -> tuple[list[Cell], dict]:
    """Validate the spec and write (or check) the sweep directory; return the cells and the spec."""
    spec, text = read_spec(spec_path)
    cells = expand(spec)
    sweep_dir = Path(sweep_dir)
    record = sweep_dir / "sweep.json"
    if record.exists():
        before = json.loads(record.read_text())
        old = {c["name"]: c["config"] for c in before["cells"]}
        # Only a started run is bound to its configuration; a field added to Config since the record
        # was written counts as its default (what the run had implicitly).
        changed = [c.name for c in cells if c.name in old and run_state(sweep_dir / "runs" / c.name, 0) != "new"
                   and _learning(_with_defaults(old[c.name])) != _learning(c.config)]
        if changed:
            raise SweepSpecError(f"{sweep_dir} was started with a different configuration for {changed[:3]}; "
                                 f"use a new sweep directory (only steps, evaluation, logging, checkpoint and data_dir "
                                 f"settings may change)")
    (sweep_dir / "runs").mkdir(parents=True, exist_ok=True)
    (sweep_dir / "logs").mkdir(exist_ok=True)
    atomic_write_text(sweep_dir / "spec.toml", text)
    ident = json.loads(record.read_text()).get("id") if record.exists() else None
    atomic_write_text(record, json.dumps({"id": ident or uuid.uuid4().hex, "spec": spec,
                                          "cells": [dataclasses.asdict(c) for c in cells]}, indent=2) + "\n")
    return cells, spec


def _with_defaults(cfg: dict) -> dict:
    from lac.config import Config

    defaults = {f.name: f.default for f in dataclasses.fields(Config)}
    return {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in defaults.items()}, **cfg}


def _learning(cfg: dict) -> dict:
    """The fields that change what a run learns (a resumed run may change only ``RESUME_SETTINGS``)."""
    from lac.config import RESUME_SETTINGS

    return {k: v for k, v in cfg.items() if k not in RESUME_SETTINGS}


def config_conflicts(cell_config: dict, saved: dict, history: list | None = None,
                     sweep_id: str | None = None) -> list[str]:
    """The learning fields in which a started run's saved config differs from its cell's (a copied or edited
    run directory). A cell's unset CAC horizon is resolved by its run when it starts (to its steps then):
    a saved horizon matches it if it equals the cell's steps, or if this sweep started the run (its steps
    raised since), or if the run's start is not recorded in ``history`` (runs from before it was kept)."""
    want, have = _learning(_with_defaults(cell_config)), _learning(_with_defaults(saved))
    if want.get("consistency_horizon") is None:
        horizon = have.get("consistency_horizon")
        origin = history[0] if history and history[0].get("from_step") == 0 else None
        if horizon is None or horizon == cell_config.get("steps") or origin is None \
                or origin.get("sweep_id") == sweep_id:
            want.pop("consistency_horizon", None)
            have.pop("consistency_horizon", None)
    return sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))


def cell_conflicts(run_dir: Path, cell_config: dict, sweep_id: str | None) -> list[str]:
    """``config_conflicts`` of the run in ``run_dir`` (finished or not) against its cell; [] if none started."""
    if not (run_dir / "config.json").exists():
        return []
    meta = run_dir / "metadata.json"
    history = json.loads(meta.read_text()).get("history") if meta.exists() else None
    return config_conflicts(cell_config, json.loads((run_dir / "config.json").read_text()), history, sweep_id)


def sweep_id(sweep_dir) -> str | None:
    """The id ``prepare`` gave the sweep directory (a run's history records the sweep that trained it)."""
    record = Path(sweep_dir) / "sweep.json"
    return json.loads(record.read_text()).get("id") if record.exists() else None


def load_cells(sweep_dir) -> list[Cell]:
    record = Path(sweep_dir) / "sweep.json"
    if not record.exists():
        raise UserError(f"{sweep_dir} is not a sweep directory (no sweep.json)")
    return [Cell(c["name"], c["config"]) for c in json.loads(record.read_text())["cells"]]


def is_sweep_dir(path) -> bool:
    return (Path(path) / "sweep.json").exists()


def run_state(run_dir: Path, steps: int) -> str:
    """``done`` (summary at the planned steps), ``partial`` (started) or ``new``."""
    summary = run_dir / "summary.json"
    if summary.exists():
        try:
            if json.loads(summary.read_text()).get("steps") == steps:
                return "done"
        except ValueError:
            pass
    return "partial" if (run_dir / "config.json").exists() else "new"


def current_step(run_dir: Path) -> int:
    """The run's last logged step (0 if none), read from the tail of metrics.jsonl."""
    path = run_dir / "metrics.jsonl"
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return 0
    for line in reversed(lines):
        try:
            return int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError):
            continue
    return 0


# ---- one cell (runs in its own process) ------------------------------------------------------

def thread_env(cores: int) -> dict:
    """Environment for a run limited to ``cores`` threads (XLA, BLAS, OpenMP)."""
    n = str(max(1, int(cores)))
    flags = os.environ.get("XLA_FLAGS", "")
    if int(n) == 1 and "xla_cpu_multi_thread_eigen" not in flags:
        flags = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
    return {"OMP_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "MKL_NUM_THREADS": n, "XLA_FLAGS": flags,
            "TF_NUM_INTRAOP_THREADS": n}


def keep_niceness() -> None:
    """Carry this process's nice value to its autogroup (Linux). A run is its own session, hence its own
    autogroup, and the scheduler shares the CPU between autogroups by the group's nice value, not the
    process's: without this, ``nice lac sweep`` would not yield to the machine's other work."""
    niceness = os.nice(0)
    if niceness <= 0:
        return
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(niceness))
    except OSError:  # no autogroup scheduling here: the process's nice value is what counts
        pass


def run_cell(sweep_dir, name: str, cpus: list[int] | None = None) -> int:
    """Train (or resume, or skip) one cell; the exit code of the ``_cell`` process."""
    keep_niceness()
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except (AttributeError, OSError):
            pass
    sweep_dir = Path(sweep_dir)
    cell = next((c for c in load_cells(sweep_dir) if c.name == name), None)
    if cell is None:
        print(f"no cell {name!r} in {sweep_dir}", file=sys.stderr)
        return 2
    run_dir = sweep_dir / "runs" / name
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = open(run_dir / ".lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"{run_dir} is being trained by another process", file=sys.stderr)
        return BUSY_EXIT
    from lac.config import Config
    from lac.train import train

    cfg = Config.from_dict(cell.config)
    ident = sweep_id(sweep_dir)
    conflicts = cell_conflicts(run_dir, cell.config, ident)
    if conflicts:
        print(f"error: {run_dir} holds a run that differs from this cell in {', '.join(conflicts[:4])}; the sweep "
              f"neither resumes it nor counts it as this cell. Move the directory away and run the sweep again",
              file=sys.stderr)
        return CONFLICT_EXIT
    state = run_state(run_dir, cfg.steps)
    if state == "done":
        return 0
    os.environ["LAC_SWEEP_ID"] = ident or ""  # the run's history records which sweep trained it
    if state == "partial":  # the spec's steps, evaluation and bookkeeping reach the resumed run
        from lac.config import RESUME_SETTINGS

        train(run_dir=run_dir, resume=True, settings={k: cell.config[k] for k in RESUME_SETTINGS if k in cell.config})
    else:
        train(cfg, run_dir=run_dir)
    return 0


def die_with_parent(parent: int) -> None:
    """Get SIGKILL when the process that started this run dies (Linux): the local engine's driver or
    the Ray worker whose task was cancelled, so no orphan trains on.

    Set by the child itself (no ``preexec_fn`` in a threaded driver); if the driver died before this
    line, the parent is no longer ``parent`` and the run stops at once.
    """
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:
        os._exit(1)


def cell_command(sweep_dir, name: str, cpus: list[int] | None = None, parent: int | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "lac.sweep", "_cell", str(sweep_dir), name]
    if cpus:
        cmd += ["--cpus", ",".join(map(str, cpus))]
    if parent is not None:
        cmd += ["--parent", str(parent)]
    return cmd


def _last_error(log: Path) -> str:
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no log"
    return lines[-1][:300] if lines else "no output"


# ---- the driver ------------------------------------------------------------------------------

class _View:
    """Live view: one bar over the sweep's gradient steps (its ETA is the sweep's), counts in the postfix."""

    def __init__(self, cells: list[Cell], sweep_dir: Path, progress: bool):
        self.cells, self.sweep_dir = cells, sweep_dir
        self.total = sum(c.config["steps"] for c in cells)
        self.bar = None
        if progress:
            from tqdm import tqdm

            # Steps already done before this invocation count as initial, so the rate (and ETA) is this one's.
            initial = min(self.total, sum(current_step(sweep_dir / "runs" / c.name) for c in cells))
            self.bar = tqdm(total=self.total, initial=initial, desc="sweep", unit="step", dynamic_ncols=True)
        self.rate: dict[str, tuple[float, int]] = {}

    def update(self, state: dict[str, str]) -> None:
        if self.bar is None:
            return
        done_steps, speeds = 0, []
        now = time.time()
        for c in self.cells:
            run_dir = self.sweep_dir / "runs" / c.name
            step = c.config["steps"] if state[c.name] == "done" else current_step(run_dir)
            done_steps += step
            if state[c.name] == "running":
                t0, s0 = self.rate.setdefault(c.name, (now, step))
                if now - t0 > 5 and step > s0:
                    speeds.append(f"{c.name} {step} ({(step - s0) / (now - t0):.1f}/s)")
        self.bar.n = min(done_steps, self.total)
        counts = {k: sum(1 for v in state.values() if v == k) for k in ("queued", "running", "done", "failed")}
        self.bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in counts.items()) +
                                 (" | " + "; ".join(speeds) if speeds else ""), refresh=False)
        self.bar.refresh()

    def write(self, msg: str, log=print) -> None:
        (self.bar.write if self.bar is not None else log)(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _read_status(sweep_dir: Path) -> dict:
    try:
        return json.loads((sweep_dir / "status.json").read_text())
    except (OSError, ValueError):
        return {}


def run_sweep(spec_path, sweep_dir, engine: str = "local", jobs: int | None = None, cpus_per_run: int | None = None,
              gpus_per_run: float = 0.0, address: str | None = None, progress: bool = True, poll: float = 1.0,
              log=print) -> dict:
    """Run every unfinished cell; return ``{"done": [...], "failed": {name: error}, "skipped": [...]}``."""
    if engine not in ("local", "ray"):
        raise UserError(f"unknown engine {engine!r}; choose local or ray")
    sweep_dir = Path(sweep_dir)
    cells, spec = prepare(spec_path, sweep_dir)
    retries = spec.get("retries", 1)
    status = _read_status(sweep_dir)
    state = {}
    ident = sweep_id(sweep_dir)
    for c in cells:  # a run of another configuration is not this cell's: its process reports the conflict
        run_dir = sweep_dir / "runs" / c.name
        finished = run_state(run_dir, c.config["steps"]) == "done" and not cell_conflicts(run_dir, c.config, ident)
        state[c.name] = "done" if finished else "queued"
    skipped = [n for n, s in state.items() if s == "done"]
    log(f"sweep {sweep_dir}: {len(cells)} runs, {len(skipped)} already finished, "
        f"{len(cells) - len(skipped)} to run on the {engine} engine")
    view = _View(cells, sweep_dir, progress)
    attempts = {c.name: 0 for c in cells}
    failed: dict[str, str] = {}

    def finish(name: str, rc: int) -> bool:
        """Record an attempt's end; True if the cell should be queued again."""
        run_dir = sweep_dir / "runs" / name
        steps = next(c.config["steps"] for c in cells if c.name == name)
        entry = status.setdefault(name, {"attempts": 0})
        entry["attempts"] = entry.get("attempts", 0) + 1
        if rc == 0 and run_state(run_dir, steps) == "done":
            state[name] = "done"
            entry.update(state="done", error=None)
            summary = json.loads((run_dir / "summary.json").read_text())
            score = summary.get("score")
            view.write(f"done   {name}" + ("" if score is None else f" (score {100 * score:.1f}%)"), log)
            failed.pop(name, None)
            again = False
        else:
            error = "busy: trained by another process" if rc == BUSY_EXIT else \
                _last_error(sweep_dir / "logs" / f"{name}.log")
            failed[name] = error
            entry.update(state="failed", error=error, exit_code=rc)
            again = rc not in (BUSY_EXIT, CONFLICT_EXIT) and attempts[name] <= retries
            state[name] = "queued" if again else "failed"
            view.write(f"failed {name} (attempt {attempts[name]}, exit {rc}): {error}"
                       + ("; retrying" if again else ""), log)
        atomic_write_text(sweep_dir / "status.json", json.dumps(status, indent=2) + "\n")
        return again

    try:
        if engine == "local":
            _local(cells, sweep_dir, state, attempts, finish, view, jobs, cpus_per_run, poll)
        else:
            _ray(cells, sweep_dir, state, attempts, finish, view, cpus_per_run or 1, gpus_per_run, address, poll)
    finally:
        view.close()
    done = [n for n, s in state.items() if s == "done"]
    result = {"done": done, "failed": {n: failed[n] for n, s in state.items() if s == "failed"},
              "skipped": skipped}
    log(f"sweep {sweep_dir}: {len(done)}/{len(cells)} runs done"
        + (f", {len(result['failed'])} failed:" if result["failed"] else ""))
    for n, err in result["failed"].items():
        log(f"  {n}: {err} (log: {sweep_dir / 'logs' / (n + '.log')})")
    return result


def _local(cells, sweep_dir, state, attempts, finish, view, jobs, cpus_per_run, poll) -> None:
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    if cpus_per_run is None:
        cpus_per_run = max(1, len(cores) // jobs) if jobs else 1
    jobs = jobs or max(1, len(cores) // cpus_per_run)
    # Each concurrent run gets its own share of the cores (pinned), and thread pools of that size.
    slots = [[cores[(i * cpus_per_run + k) % len(cores)] for k in range(cpus_per_run)] for i in range(jobs)]
    running: dict[str, tuple[subprocess.Popen, int, object]] = {}
    free = list(range(jobs))
    order = [c.name for c in cells]
    try:
        while True:
            for name in order:
                if not free:
                    break
                if state[name] == "queued" and name not in running:
                    slot = free.pop(0)
                    attempts[name] += 1
                    logf = open(sweep_dir / "logs" / f"{name}.log", "a")
                    env = {**os.environ, **thread_env(len(slots[slot])), "LAC_SWEEP_ENGINE": "local"}
                    proc = subprocess.Popen(cell_command(sweep_dir, name, slots[slot], parent=os.getpid()),
                                            stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True)
                    running[name] = (proc, slot, logf)
                    state[name] = "running"
            for name, (proc, slot, logf) in list(running.items()):
                rc = proc.poll()
                if rc is not None:
                    logf.close()
                    del running[name]
                    free.append(slot)
                    finish(name, rc)
            view.update(state)
            if not running and not any(s == "queued" for s in state.values()):
                return
            time.sleep(poll)
    finally:
        for proc, _, logf in running.values():  # interrupted driver: stop the runs it started
            proc.kill()
            proc.wait()
            logf.close()


def _ray_task(sweep_dir: str, name: str, env: dict) -> int:
    """One cell inside a Ray worker: the same ``_cell`` process, its output in the sweep's log."""
    with open(Path(sweep_dir) / "logs" / f"{name}.log", "a") as logf:
        return subprocess.run(cell_command(sweep_dir, name, parent=os.getpid()), stdout=logf, stderr=subprocess.STDOUT,
                              env={**os.environ, **env}).returncode


def _ray(cells, sweep_dir, state, attempts, finish, view, cpus_per_run, gpus_per_run, address, poll) -> None:
    try:
        import ray
    except ImportError as e:
        raise UserError("the ray engine needs Ray: pip install 'lac-rl[ray]'") from e
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False, include_dashboard=False)
    task = ray.remote(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)(_ray_task)
    env = {**thread_env(int(max(1, cpus_per_run))), "LAC_SWEEP_ENGINE": "ray"}
    pending = {}

    def submit(name):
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


def main(argv=None) -> int:
    """``python -m lac.sweep _cell SWEEP_DIR NAME [--cpus 0,1]`` (the per-run process)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m lac.sweep")
    p.add_argument("command", choices=["_cell"])
    p.add_argument("sweep_dir")
    p.add_argument("name")
    p.add_argument("--cpus", default=None)
    p.add_argument("--parent", type=int, default=None, help="die with this process (the driver or Ray worker)")
    args = p.parse_args(argv)
    if args.parent is not None:
        die_with_parent(args.parent)
    cpus = [int(x) for x in args.cpus.split(",")] if args.cpus else None
    try:
        return run_cell(args.sweep_dir, args.name, cpus)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
