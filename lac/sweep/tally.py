"""What a sweep's driver shows and keeps while its cells run: the live view (one bar over the sweep's gradient
steps) and the tally of each cell's attempts, written to the sweep's status.json after every one."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from lac.core.atomic import atomic_write_text
from lac.run.rundir import RunDir
from lac.sweep.cell import BUSY_EXIT, CONFLICT_EXIT, current_step, planned_steps, run_state
from lac.sweep.spec import Cell

Log = Callable[[str], object]


def last_error(log: Path) -> str:
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no log"
    return lines[-1][:300] if lines else "no output"


class View:
    """Live view: one bar over the sweep's gradient steps (its ETA is the sweep's), counts in the postfix."""

    def __init__(self, cells: list[Cell], sweep_dir: Path, progress: bool) -> None:
        self.cells, self.sweep_dir = cells, sweep_dir
        self.total = sum(planned_steps(c.config) for c in cells)
        self.bar = None
        if progress:
            from tqdm import tqdm  # (the train extra)

            # Steps already done before this invocation count as initial, so the rate (and ETA) is this one's.
            initial = min(self.total, sum(current_step(sweep_dir / "runs" / c.name) for c in cells))
            self.bar = tqdm(total=self.total, initial=initial, desc="sweep", unit="step", dynamic_ncols=True)
        self.rate: dict[str, tuple[float, int]] = {}
        # a resumed cell goes back to its checkpoint (its log is cut there): the bar never goes back with it
        self.seen = {c.name: current_step(sweep_dir / "runs" / c.name) for c in cells}

    def update(self, state: dict[str, str]) -> None:
        if self.bar is None:
            return
        done_steps, speeds = 0, []
        now = time.time()
        for c in self.cells:
            run_dir = self.sweep_dir / "runs" / c.name
            step = planned_steps(c.config) if state[c.name] == "done" else current_step(run_dir)
            self.seen[c.name] = max(self.seen[c.name], step)
            done_steps += self.seen[c.name]
            if state[c.name] == "running":
                t0, s0 = self.rate.setdefault(c.name, (now, step))
                if now - t0 > 5 and step > s0:
                    speeds.append(f"{c.name} {step} ({(step - s0) / (now - t0):.1f}/s)")
        self.bar.n = min(done_steps, self.total)
        counts = {k: sum(1 for v in state.values() if v == k) for k in ("queued", "running", "done", "failed")}
        self.bar.set_postfix_str(
            " ".join(f"{k} {v}" for k, v in counts.items()) + (" | " + "; ".join(speeds) if speeds else ""),
            refresh=False,
        )
        self.bar.refresh()

    def write(self, msg: str, log: Log = print) -> None:
        (self.bar.write if self.bar is not None else log)(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def read_status(sweep_dir: Path) -> dict:
    try:
        return json.loads((sweep_dir / "status.json").read_text())
    except (OSError, ValueError):
        return {}


class Tally:
    """Each cell's attempts and how they ended, written to the sweep's status.json after every one."""

    def __init__(self, sweep_dir: Path, cells: list, state: dict[str, str], retries: int, view, log: Log) -> None:
        self.sweep_dir, self.state, self.retries, self.view, self.log = sweep_dir, state, retries, view, log
        self.steps = {c.name: planned_steps(c.config) for c in cells}
        self.status = read_status(sweep_dir)
        self.attempts = {c.name: 0 for c in cells}
        self.failed: dict[str, str] = {}

    def finish(self, name: str, rc: int) -> bool:
        """Record an attempt's end; True if the cell should be queued again."""
        run_dir = self.sweep_dir / "runs" / name
        entry = self.status.setdefault(name, {"attempts": 0})
        entry["attempts"] = entry.get("attempts", 0) + 1
        if rc == 0 and run_state(run_dir, self.steps[name]) == "done":
            self.state[name] = "done"
            entry.update(state="done", error=None)
            score = (RunDir(run_dir).summary() or {}).get("score")
            self.view.write(f"done   {name}" + ("" if score is None else f" (score {100 * score:.1f}%)"), self.log)
            self.failed.pop(name, None)
            again = False
        else:
            error = (
                "busy: trained by another process"
                if rc == BUSY_EXIT
                else last_error(self.sweep_dir / "logs" / f"{name}.log")
            )
            self.failed[name] = error
            entry.update(state="failed", error=error, exit_code=rc)
            again = rc not in (BUSY_EXIT, CONFLICT_EXIT) and self.attempts[name] <= self.retries
            self.state[name] = "queued" if again else "failed"
            self.view.write(
                f"failed {name} (attempt {self.attempts[name]}, exit {rc}): {error}" + ("; retrying" if again else ""),
                self.log,
            )
        atomic_write_text(self.sweep_dir / "status.json", json.dumps(self.status, indent=2) + "\n")
        return again
