"""Where the experiment queue stands: one row per cell of the order file, and how many cells are done.

    python docs/sweeps/queue_status.py [--root ~/lac-sweeps] [--order docs/sweeps/queue_order.txt] [--specs 'scene_*']
    python docs/sweeps/queue_status.py --finished RUN_DIR              # exit 0 when the run is finished
    python docs/sweeps/queue_status.py --zoo-due RUN_DIR SPEC_TOML ZOO  # exit 0 when harvest.sh --zoo should card it

A cell is *done* when its harvested copy in docs/results/runs/PREFIX-<preset>-s<seed> has its summary at all its
planned steps (offline and online), as docs/sweeps/queue.sh and harvest.sh decide it; *running* when a lane holds
its run directory's lock under ROOT/<spec name>/runs/; *started* when that directory has steps but no lane holds
it (it resumes from its last checkpoint); *queued* otherwise. It reads files only, so it is safe beside the lanes.
"""

from __future__ import annotations

import argparse
import fcntl
import fnmatch
import json
import os
import re
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(1, str(REPO))  # lac's run-directory layout (lac.run.rundir: standard library only), from this tree
from lac.run.rundir import RunDir  # noqa: E402


def order_lines(order: Path) -> list[tuple[str, str, str]]:
    """``(spec, prefix, cell)`` of each line of the order file that names a cell, in order."""
    rows = []
    for line in order.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3 and not parts[0].startswith("#"):
            rows.append((parts[0], parts[1], parts[2]))
    return rows


def short_name(cell: str) -> str:
    """``puzzle-3x3-task1-fql-s1`` -> ``fql-s1``, as harvest.sh names the copy."""
    return re.sub(r"^.*?-task[0-9]-", "", cell, count=1)


def planned_steps(run: Path) -> int | None:
    return RunDir(run).planned_steps()


def finished(run: Path) -> bool:
    """The run's summary is at all its planned steps (offline and online), as the sweep decides it."""
    return RunDir(run).finished()


def zoo_due(run: Path, spec_toml: Path, zoo: Path) -> bool:
    """Whether ``harvest.sh --zoo`` cards a finished run: a preset as it is (not an ablation), trained offline, the
    seed the spec's ``[zoo_seed]`` names for it (default 0; ``false`` cards none of that preset), whose entry is
    missing or was carded from fewer steps (e.g. from the 40K checkpoint of a 100K run, or from another seed's)."""
    cfg = json.loads(RunDir(run).config_file.read_text())
    preset, seed = cfg["preset"], int(cfg["seed"])
    if short_name(run.name) != f"{preset}-s{seed}" or int(cfg.get("online_steps") or 0) > 0:
        return False
    spec = tomllib.loads(spec_toml.read_text()) if spec_toml.exists() else {}
    carded_seed = spec.get("zoo_seed", {}).get(preset, 0)  # false: the spec cards no seed of this preset
    if carded_seed is False or seed != carded_seed:
        return False
    task = re.match(r"^(.*?-task[0-9])-", run.name)
    if task is None:
        return False
    card = zoo / task.group(1) / preset / "card.json"
    return not card.exists() or int(json.loads(card.read_text())["training_step"]) < int(cfg["steps"])


def held(run: Path) -> bool:
    """Whether a lane holds the run directory's lock now."""
    lock = run / ".lock"
    if not lock.exists():
        return False
    with open(lock) as f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def cell_state(spec: str, prefix: str, cell: str, root: Path, repo: Path) -> tuple[str, str]:
    """``(state, progress)`` of one cell of the queue."""
    copy = repo / "docs" / "results" / "runs" / f"{prefix}-{short_name(cell)}"
    if finished(copy):
        return "done", f"{planned_steps(copy)}/{planned_steps(copy)}"
    name = tomllib.loads((repo / "docs" / "sweeps" / spec).read_text())["name"]
    run = root / name / "runs" / cell
    if not run.is_dir():
        return "queued", ""
    total = planned_steps(run)
    progress = f"{RunDir(run).logged_step()}/{total if total is not None else '?'}"
    if finished(run):
        return "finished, not harvested", progress
    return ("running" if held(run) else "started"), progress


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", default=os.path.expanduser("~/lac-sweeps"), help="where the sweep directories are")
    parser.add_argument("--order", default=str(REPO / "docs" / "sweeps" / "queue_order.txt"), help="the order file")
    parser.add_argument("--repo", default=str(REPO), help="the repository whose docs/results/runs holds the copies")
    parser.add_argument("--specs", default="*", help="only the cells of specs whose file name matches this pattern")
    parser.add_argument("--finished", metavar="RUN_DIR", help="only answer, by the exit status, whether it finished")
    parser.add_argument(
        "--zoo-due",
        nargs=3,
        metavar=("RUN_DIR", "SPEC_TOML", "ZOO"),
        help="only answer, by the exit status, whether harvest.sh --zoo cards the (finished) run",
    )
    args = parser.parse_args(argv)
    if args.finished is not None:
        return 0 if finished(Path(args.finished)) else 1
    if args.zoo_due is not None:
        return 0 if zoo_due(*map(Path, args.zoo_due)) else 1
    rows = [row for row in order_lines(Path(args.order)) if fnmatch.fnmatch(row[0], args.specs)]
    print("| cell | spec | state | steps |")
    print("| --- | --- | --- | --- |")
    done = 0
    for spec, prefix, cell in rows:
        state, progress = cell_state(spec, prefix, cell, Path(args.root), Path(args.repo))
        done += state == "done"
        print(f"| {cell} | {spec} | {state} | {progress} |")
    print(f"\n{done} of {len(rows)} cells done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
