"""One cell of a sweep: its run directory's state, the check that the run there is this cell's, and the
process that trains it (``python -m lac.sweep.cell _cell``, started by either engine of `lac.sweep.engine`).

The process pins itself to its cores, holds a lock on its run directory (two drivers never train one
run at once), refuses a run of another configuration, and trains, resumes or skips the run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import fcntl
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from lac.config import RESUME_SETTINGS, Config
from lac.core.errors import UserError
from lac.core.procs import die_with_parent
from lac.run.rundir import RunDir
from lac.sweep.spec import Cell

BUSY_EXIT = 75  # the run directory is being trained by another process
CONFLICT_EXIT = 65  # the run directory holds a run of another configuration (a retry cannot help)


# ---- the sweep record and a cell's run directory ---------------------------------------------


def with_defaults(cfg: dict) -> dict:
    """A config dict with every field, the defaults filling those it lacks (an older run's config.json)."""
    defaults = {f.name: f.default for f in dataclasses.fields(Config)}
    return {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in defaults.items()}, **cfg}


def learning_fields(cfg: dict) -> dict:
    """The fields that change what a run learns (a resumed run may change only ``RESUME_SETTINGS``)."""
    return {k: v for k, v in cfg.items() if k not in RESUME_SETTINGS}


def config_conflicts(
    cell_config: dict, saved: dict, history: list | None = None, sweep_id: str | None = None
) -> list[str]:
    """The learning fields in which a started run's saved config differs from its cell's (a copied or edited
    run directory). A cell's unset CAC horizon is resolved by its run when it starts (to its steps then):
    a saved horizon matches it if it equals the cell's steps, or if this sweep started the run (its steps
    raised since), or if the run's start is not recorded in ``history`` (runs from before it was kept)."""
    want, have = learning_fields(with_defaults(cell_config)), learning_fields(with_defaults(saved))
    if want.get("consistency_horizon") is None:
        horizon = have.get("consistency_horizon")
        origin = history[0] if history and history[0].get("from_step") == 0 else None
        if (
            horizon is None
            or horizon == cell_config.get("steps")
            or origin is None
            or origin.get("sweep_id") == sweep_id
        ):
            want.pop("consistency_horizon", None)
            have.pop("consistency_horizon", None)
    return sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))


def cell_conflicts(run_dir: Path, cell_config: dict, sweep_id: str | None) -> list[str]:
    """``config_conflicts`` of the run in ``run_dir`` (finished or not) against its cell; [] if none started."""
    run = RunDir(run_dir)
    if not run.is_run():
        return []
    history = run.metadata().get("history")
    return config_conflicts(cell_config, json.loads(run.config_file.read_text()), history, sweep_id)


def read_record(sweep_dir: str | os.PathLike[str]) -> dict:
    """The sweep directory's ``sweep.json`` (its id, spec and resolved cells), as ``prepare`` wrote it."""
    record = Path(sweep_dir) / "sweep.json"
    if not record.exists():
        raise UserError(f"{sweep_dir} is not a sweep directory (no sweep.json)")
    return json.loads(record.read_text())


def sweep_id(sweep_dir: str | os.PathLike[str]) -> str | None:
    """The id ``prepare`` gave the sweep directory (a run's history records the sweep that trained it)."""
    return read_record(sweep_dir).get("id") if is_sweep_dir(sweep_dir) else None


def load_cells(sweep_dir: str | os.PathLike[str]) -> list[Cell]:
    return [Cell(c["name"], c["config"]) for c in read_record(sweep_dir)["cells"]]


def is_sweep_dir(path: str | os.PathLike[str]) -> bool:
    return (Path(path) / "sweep.json").exists()


def planned_steps(config: dict) -> int:
    """A cell's last step: its offline steps and then its online ones."""
    return int(config["steps"]) + int(config.get("online_steps") or 0)


def run_state(run_dir: Path, steps: int) -> str:
    """``done`` (summary at the planned steps), ``partial`` (started) or ``new``."""
    run = RunDir(run_dir)
    if run.finished(steps):
        return "done"
    return "partial" if run.is_run() else "new"


def current_step(run_dir: Path) -> int:
    """The run's last logged step (0 if none), read from the tail of metrics.jsonl."""
    return RunDir(run_dir).logged_step()


def thread_env(cores: int) -> dict:
    """Environment for a run limited to ``cores`` threads (XLA, BLAS, OpenMP). On a GPU, JAX would preallocate
    75% of the device's memory in each process, so the second run of a sweep sharing a GPU would fail to start:
    a sweep's runs allocate as they need (``XLA_PYTHON_CLIENT_PREALLOCATE=false``) unless the user set it, or a
    memory fraction (``XLA_PYTHON_CLIENT_MEM_FRACTION``), themselves."""
    n = str(max(1, int(cores)))
    flags = os.environ.get("XLA_FLAGS", "")
    if int(n) == 1 and "xla_cpu_multi_thread_eigen" not in flags:
        flags = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
    env = {
        "OMP_NUM_THREADS": n,
        "OPENBLAS_NUM_THREADS": n,
        "MKL_NUM_THREADS": n,
        "XLA_FLAGS": flags,
        "TF_NUM_INTRAOP_THREADS": n,
    }
    if not {"XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION"} & set(os.environ):
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return env


def keep_niceness() -> None:
    """Carry this process's nice value to its autogroup (Linux). A local-engine run is its own session, hence
    its own autogroup, and the scheduler shares the CPU between autogroups by the group's nice value, not the
    process's: without this, ``nice lac sweep`` would not yield to the machine's other work. Only a session
    leader does it: a process that shares its session's autogroup (a Ray worker's task, a test calling
    ``run_cell``, a shell) would renice every other process of that session."""
    niceness = os.nice(0)
    if niceness <= 0 or os.getsid(0) != os.getpid():
        return
    for _ in range(30):  # without CAP_SYS_ADMIN the kernel takes one autogroup renice per 100 ms (EAGAIN)
        try:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(niceness))
            return
        except OSError as e:  # other errors: no autogroup scheduling here, the process's nice value counts
            if e.errno != errno.EAGAIN:
                return
            time.sleep(0.11)


def settle(cpus: list[int] | None) -> None:
    """A run process's footing: its nice value carried to its autogroup, and pinned to ``cpus`` (if given)."""
    keep_niceness()
    if cpus:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, set(cpus))


def run_cell(sweep_dir: str | os.PathLike[str], name: str, cpus: list[int] | None = None) -> int:
    """Train (or resume, or skip) one cell; the exit code of the ``_cell`` process."""
    settle(cpus)
    sweep_dir = Path(sweep_dir)
    record = read_record(sweep_dir)
    cell = next((Cell(c["name"], c["config"]) for c in record["cells"] if c["name"] == name), None)
    if cell is None:
        print(f"no cell {name!r} in {sweep_dir}", file=sys.stderr)
        return 2
    run_dir = sweep_dir / "runs" / name
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = open(run_dir / ".lock", "w")  # noqa: SIM115 - held (with its flock) for the whole run
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"{run_dir} is being trained by another process", file=sys.stderr)
        return BUSY_EXIT
    from lac.run.train import train  # (the training side, JAX: only where it is used)

    cfg = Config.from_dict(cell.config)
    ident = record.get("id")
    conflicts = cell_conflicts(run_dir, cell.config, ident)
    if conflicts:
        print(
            f"error: {run_dir} holds a run that differs from this cell in {', '.join(conflicts[:4])}; the sweep "
            f"neither resumes it nor counts it as this cell. Move the directory away and run the sweep again",
            file=sys.stderr,
        )
        return CONFLICT_EXIT
    state = run_state(run_dir, cfg.total_steps)
    if state == "done":
        return 0
    os.environ["LAC_SWEEP_ID"] = ident or ""  # the run's history records which sweep trained it
    if state == "partial":  # the spec's steps, evaluation and bookkeeping reach the resumed run
        train(run_dir=run_dir, resume=True, settings={k: cell.config[k] for k in RESUME_SETTINGS if k in cell.config})
    else:
        train(cfg, run_dir=run_dir)
    return 0


def run_cells(sweep_dir: str | os.PathLike[str], names: list[str], cpus: list[int] | None = None) -> int:
    """Several seeds of one configuration trained as one vmapped state in this process (``lac sweep
    --seeds-together``): all new, or all resumed at one step. A group that cannot go together (a finished,
    conflicting or missing cell among them, runs at different steps, fused updates) runs its cells one by one."""
    from lac.run.multiseed import train_seeds  # (the training side, JAX: only where it is used)

    settle(cpus)
    sweep_dir = Path(sweep_dir)
    record = read_record(sweep_dir)
    by_name = {c["name"]: Cell(c["name"], c["config"]) for c in record["cells"]}
    cells = [by_name.get(n) for n in names]
    together = len(names) > 1 and all(c is not None for c in cells)
    locks = []
    if together:
        for n in names:
            (sweep_dir / "runs" / n).mkdir(parents=True, exist_ok=True)
            locks.append(open(sweep_dir / "runs" / n / ".lock", "w"))  # noqa: SIM115 - held while they train
            try:
                fcntl.flock(locks[-1], fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                print(f"{sweep_dir / 'runs' / n} is being trained by another process", file=sys.stderr)
                return BUSY_EXIT
        dirs = [sweep_dir / "runs" / n for n in names]
        ident = record.get("id")
        states = {run_state(d, planned_steps(c.config)) for d, c in zip(dirs, cells)}  # type: ignore[union-attr]
        clean = not any(cell_conflicts(d, c.config, ident) for d, c in zip(dirs, cells))  # type: ignore[union-attr]
        if clean and states in ({"new"}, {"partial"}):
            os.environ["LAC_SWEEP_ID"] = ident or ""
            cfgs = [Config.from_dict(c.config) for c in cells]  # type: ignore[union-attr]
            settings = {k: cells[0].config[k] for k in RESUME_SETTINGS if k in cells[0].config}  # type: ignore[union-attr]
            try:
                if states == {"new"}:
                    train_seeds(cfgs[0], [c.seed for c in cfgs], dirs)
                else:
                    train_seeds(None, [c.seed for c in cfgs], dirs, resume=True, settings=settings)
                return 0
            except UserError as e:
                print(f"{', '.join(names)} cannot train together ({e}); one by one instead", file=sys.stderr)
    for lock in locks:  # (run_cell takes each run's lock itself)
        lock.close()
    codes = [run_cell(sweep_dir, n, cpus) for n in names]
    return next((rc for rc in codes if rc), 0)


def cell_command(
    sweep_dir: str | os.PathLike[str], name: str, cpus: list[int] | None = None, parent: int | None = None
) -> list[str]:
    """The per-run process (``name``: one cell, or several joined by commas, trained together by ``run_cells``)."""
    cmd = [sys.executable, "-m", "lac.sweep.cell", "_cells" if "," in name else "_cell", str(sweep_dir), name]
    if cpus:
        cmd += ["--cpus", ",".join(map(str, cpus))]
    if parent is not None:
        cmd += ["--parent", str(parent)]
    return cmd


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lac.sweep.cell _cell SWEEP_DIR NAME [--cpus 0,1] [--parent PID]`` (the per-run process;
    ``_cells SWEEP_DIR NAME,NAME,...``: seeds of one configuration together)."""
    p = argparse.ArgumentParser(prog="python -m lac.sweep.cell")
    p.add_argument("command", choices=["_cell", "_cells"])
    p.add_argument("sweep_dir")
    p.add_argument("name")
    p.add_argument("--cpus", default=None)
    p.add_argument("--parent", type=int, default=None, help="die with this process (the driver or Ray worker)")
    args = p.parse_args(argv)
    if args.parent is not None:
        die_with_parent(args.parent)
    cpus = [int(x) for x in args.cpus.split(",")] if args.cpus else None
    try:
        if args.command == "_cells":
            return run_cells(args.sweep_dir, args.name.split(","), cpus)
        return run_cell(args.sweep_dir, args.name, cpus)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
