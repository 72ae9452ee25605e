"""``lac report SWEEP_DIR``: the paper's table shapes (Tables 2 and 3) and learning-curve grids with seed bands."""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lac.config import Config
from lac.core.errors import UserError
from lac.report.runs import seed_label
from lac.sweep.cell import is_sweep_dir, load_cells


def expand_run_dirs(paths) -> tuple[list[Path], list[str], dict]:
    """Run directories from run directories and sweep directories (every cell of a sweep, started or not);
    the sweep specs met (their text); and each sweep cell's planned Config, by its run directory."""
    dirs, specs, planned = [], [], {}
    for p in map(Path, paths):
        if is_sweep_dir(p):
            specs.append((p / "spec.toml").read_text() if (p / "spec.toml").exists() else "")
            for c in load_cells(p):
                d = p / "runs" / c.name
                dirs.append(d)
                planned[str(d)] = Config.from_dict(c.config)
        else:
            dirs.append(p)
    return dirs, specs, planned


def has_seeds(rows: list[dict]) -> bool:
    """Whether some configuration has two or more runs (seeds) on one environment and task: then the table
    shapes (mean +- std over seeds) say something the per-run table does not."""
    keys = [(r["env"], r["method"]) for r in rows]
    return len(set(keys)) < len(keys)


def env_task(env: str) -> tuple[str, str]:
    """``puzzle-3x3-play-singletask-task1-v0`` -> ``("puzzle-3x3-play", "task1")``."""
    base = env.replace("-singletask", "")
    parts = base.rsplit("-", 2)
    if len(parts) == 3 and parts[1].startswith("task"):
        return parts[0], parts[1]
    return base, "default"


SPREAD = (
    "mean ± sample std over seeds (ddof 1) [95% bootstrap confidence interval of the mean: scipy.stats.bootstrap, "
    "percentile method, 10,000 resamples; with two seeds it spans their two values]"
)


def seed_stats(values: list[float]) -> dict:
    """The seeds' values summarised: mean, sample std (ddof 1; None for one seed), count, range, and a 95% bootstrap
    confidence interval of the mean (None for fewer than two seeds)."""
    a = np.asarray(values, float)
    if not len(a):
        return {"mean": None, "std": None, "n": 0, "min": None, "max": None, "ci95": None}
    return {
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if len(a) > 1 else None,
        "n": len(a),
        "min": float(a.min()),
        "max": float(a.max()),
        "ci95": bootstrap_ci(a) if len(a) > 1 else None,
    }


def bootstrap_ci(values, confidence: float = 0.95, resamples: int = 10_000) -> list[float]:
    """The percentile bootstrap interval of the mean (seeded: the same seeds give the same interval). BCa, scipy's
    default, needs more than two seeds to estimate its acceleration, so the percentile method is used throughout."""
    from scipy import stats  # (the train extra: scipy comes with JAX)

    a = np.asarray(values, float)
    if np.all(a == a[0]):  # no spread: every resample's mean is the mean
        return [float(a[0]), float(a[0])]
    res = stats.bootstrap(
        (a,), np.mean, confidence_level=confidence, n_resamples=resamples, method="percentile", random_state=0
    )
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def separated(a: dict, b: dict) -> bool:
    """Whether two cells' seeds do not overlap: every seed of one above every seed of the other, with two or more
    finished seeds on each side (one seed has no spread to separate)."""
    if a.get("n", 0) < 2 or b.get("n", 0) < 2:
        return False
    return a["min"] > b["max"] or b["min"] > a["max"]


def separation_text(a: dict, b: dict) -> str:
    """What two cells' seeds say of their difference: they separate, they overlap, or one side has one seed."""
    if a.get("n", 0) < 2 or b.get("n", 0) < 2:
        return "one seed on a side: no spread to separate"
    return "seeds separate" if separated(a, b) else "seeds overlap"


def spread_text(c: dict) -> str:
    """``mean ± std [lo, hi]`` of a cell (``mean (one seed)`` for one)."""
    if c["n"] < 2:
        return f"{c['mean']:.1f} (one seed)"
    lo, hi = c["ci95"]
    return f"{c['mean']:.1f} ± {c['std']:.1f} [{lo:.1f}, {hi:.1f}]"


def sweep_tables(rows: list[dict]) -> dict:
    """Table 2's cells (environment/task rows x method columns, mean +- std over seeds), each environment's
    mean +- std, and per-seed scores; Table 3 is drawn from the same cells against ``table3_reference``.
    Unfinished runs are counted out and marked."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    tasks = list(dict.fromkeys(env_task(r["env"]) for r in rows))
    cells = {}
    for env, task in tasks:
        for m in methods:
            members = [r for r in rows if env_task(r["env"]) == (env, task) and r["method"] == m]
            if not members:
                continue
            finished = [r for r in members if r["steps_done"] >= r["steps_planned"]]
            scored = [r for r in finished if r["score"] is not None]
            cells[(env, task, m)] = {
                **seed_stats([r["score"] for r in scored]),
                "seeds": len(members),
                "finished": len(finished),
                "per_seed": {str(r["seed"]): (r["score"] if r in finished else None) for r in members},
                "unfinished": {str(r["seed"]): r["steps_done"] for r in members if r not in finished},
                "not_started": [str(r["seed"]) for r in members if not r.get("started", True)],
                "mean_return": seed_stats([r["return_mean"] for r in finished if r.get("return_mean") is not None])[
                    "mean"
                ],
            }
    envs = list(dict.fromkeys(e for e, _ in tasks))
    env_means, env_std = {}, {}
    for env in envs:
        for m in methods:
            here = [cells[(e, t, m)] for e, t in tasks if e == env and (e, t, m) in cells]
            per_task = [c["mean"] for c in here]
            if per_task and all(c["mean"] is not None and c["finished"] == c["seeds"] for c in here):
                env_means[(env, m)] = sum(per_task) / len(per_task)
                # the spread over seeds of each seed's mean over the tasks (seeds finished on every task)
                seeds = set.intersection(*({k for k, v in c["per_seed"].items() if v is not None} for c in here))
                if seeds:
                    env_std[(env, m)] = seed_stats([sum(c["per_seed"][k] for c in here) / len(here) for k in seeds])[
                        "std"
                    ]
    return {"methods": methods, "tasks": tasks, "cells": cells, "env_means": env_means, "env_std": env_std}


def _env_text(t: dict, env: str, m: str) -> str:
    if (env, m) not in t["env_means"]:
        return ""
    std = t["env_std"].get((env, m))
    return f"{t['env_means'][(env, m)]:.1f}" + ("" if std is None else f" ± {std:.1f}")


def table3_reference(methods: list[str]) -> str:
    """Table 3's row to compare against: the full configuration, i.e. the first LAC preset without overrides
    (``lac-s``, ``lac-l``); else the first method without overrides; else the first."""
    plain = [m for m in methods if " (" not in m]
    return next((m for m in plain if m in ("lac-s", "lac-l")), plain[0] if plain else methods[0])


def _cell_text(c: dict | None, bold: bool = False) -> str:
    if c is None:
        return ""
    if c["mean"] is None:
        text = "unfinished" if c["finished"] < c["seeds"] else "no evaluations"
    else:
        text = spread_text(c)
        if bold:
            text = f"**{text}**"
    if c["finished"] < c["seeds"]:
        text += f" ({c['finished']}/{c['seeds']} seeds done)"
    return text


def _ahead_of_all(row: list[dict | None]) -> int | None:
    """The index of the cell whose seeds are all above every seed of every other cell in the row, if one is."""
    done = [(i, c) for i, c in enumerate(row) if c is not None and c["mean"] is not None]
    if len(done) < 2:
        return None
    i, best = max(done, key=lambda ic: ic[1]["mean"])
    return i if all(separated(best, c) for j, c in done if j != i) else None


def sweep_markdown(rows: list[dict], specs: list[str]) -> str:
    t = sweep_tables(rows)
    methods, tasks, cells = t["methods"], t["tasks"], t["cells"]
    out = [
        f"Table 2 shape: score (success %, mean of the last three evaluations) as {SPREAD}; a row's best is in bold "
        "only where its seeds (two or more) are above every seed of every other method (elsewhere the seeds do not "
        "separate them); "
        "runs that have not reached their planned steps are left out and counted.",
        "",
    ]
    out += ["| environment | task | " + " | ".join(methods) + " |", "|" + " --- |" * (len(methods) + 2)]
    for env in dict.fromkeys(e for e, _ in tasks):
        for e, task in (x for x in tasks if x[0] == env):
            row = [cells.get((e, task, m)) for m in methods]
            ahead = _ahead_of_all(row)
            out.append(
                f"| {e} | {task} | " + " | ".join(_cell_text(c, bold=i == ahead) for i, c in enumerate(row)) + " |"
            )
        if sum(1 for x in tasks if x[0] == env) > 1:
            out.append(f"| {env} | **mean** | " + " | ".join(_env_text(t, env, m) for m in methods) + " |")
    out.append("")
    if len(methods) > 1:
        ref = table3_reference(methods)
        out += [
            f"Table 3 shape: each configuration against `{ref}` (the full configuration), per task; a difference is "
            "one the seeds show only where they separate (no seed of one within the other's range).",
            "",
        ]
        out += [f"| environment | task | configuration | score | Δ vs {ref} |", "| --- | --- | --- | --- | --- |"]
        for e, task in tasks:
            base = cells.get((e, task, ref), {}).get("mean")
            for m in [ref] + [m for m in methods if m != ref]:
                c = cells.get((e, task, m))
                if c is None:
                    continue
                ref_cell = cells.get((e, task, ref), {})
                delta = "" if m == ref or c["mean"] is None or base is None else f"{c['mean'] - base:+.1f}"
                if delta:
                    delta += f" ({separation_text(c, ref_cell)})"
                out.append(f"| {e} | {task} | {m} | {_cell_text(c)} | {delta} |")
        out.append("")
    out += [
        "Per seed (score %; a run short of its planned steps shows `step N`, one not begun `not started`; "
        "mean return of the last three "
        "evaluations, over finished seeds):",
        "",
    ]
    seeds = sorted({s for c in cells.values() for s in c["per_seed"]}, key=int)
    out += [
        "| environment | task | configuration | " + " | ".join(f"seed {s}" for s in seeds) + " | mean return |",
        "|" + " --- |" * (len(seeds) + 4),
    ]
    for (e, task, m), c in cells.items():
        vals = []
        for s in seeds:
            if s in c["not_started"]:
                vals.append("not started")
            elif s in c["unfinished"]:
                vals.append(f"step {c['unfinished'][s]}")
            elif c["per_seed"].get(s) is not None:
                vals.append(f"{c['per_seed'][s]:.1f}")
            else:
                vals.append("—" if s in c["per_seed"] else "")
        mr = "" if c["mean_return"] is None else f"{c['mean_return']:.1f}"
        out.append(f"| {e} | {task} | {m} | " + " | ".join(vals) + f" | {mr} |")
    out.append("")
    if specs:
        out += ["Reproduce: `lac sweep SPEC` with the spec", ""]
        for text in specs:
            out += ["```toml", text.rstrip(), "```", ""]
    return "\n".join(out) + "\n"


def curve_panels(rows: list[dict], panel: Callable[[dict], tuple[str, int]] | None = None) -> dict[tuple, list[str]]:
    """The learning-curve panels, (environment, task, panel title or "") -> the methods drawn in it, in order."""
    places: dict[tuple, list[str]] = {}
    for env, task in dict.fromkeys(env_task(r["env"]) for r in rows):
        here = [r for r in rows if env_task(r["env"]) == (env, task)]
        if panel is not None:
            here = sorted(here, key=lambda r: panel(r)[1])
        for r in here:
            methods = places.setdefault((env, task, panel(r)[0] if panel is not None else ""), [])
            if r["method"] not in methods:
                methods.append(r["method"])
    return places


def plot_seed_bands(
    rows: list[dict], out: Path, title: str | None = None, panel: Callable[[dict], tuple[str, int]] | None = None
) -> Path:
    """Learning curves, a panel per task (or, with ``panel``, per task and the panel title it gives a run, panels and
    lines in the order of the place it gives): per configuration the mean success over seeds at each evaluation
    with a ± sample-std band (none for one seed)."""
    import matplotlib  # (the train extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (the train extra)

    if not any(r["evals"] for r in rows):
        raise UserError("no run has an evaluation yet; nothing to plot")
    places = curve_panels(rows, panel)
    if panel is None:  # a row per environment, its tasks across
        envs = list(dict.fromkeys(e for e, _, _ in places))
        ncols = max(sum(1 for e, _, _ in places if e == env) for env in envs)
        grid = [(envs.index(k[0]), sum(1 for j in list(places)[:i] if j[0] == k[0])) for i, k in enumerate(places)]
        nrows = len(envs)
    else:  # the panels in reading order, three to a row
        ncols = min(3, len(places))
        nrows = -(-len(places) // ncols)
        grid = [divmod(i, ncols) for i in range(len(places))]
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(7.0, 5.0 * ncols), 4.2 * nrows), squeeze=False)
    for i, ax in enumerate(axes.flat):  # a grid cell no panel takes stays blank
        if divmod(i, ncols) not in grid:
            ax.axis("off")
    for (env, task, name), (row, col) in zip(places, grid):
        ax = axes[row][col]
        for m in places[(env, task, name)]:
            members = [r for r in rows if env_task(r["env"]) == (env, task) and r["method"] == m and r["evals"]]
            if not members:
                continue
            steps = sorted({s for r in members for s, _ in r["evals"]})
            mean, std, counts = [], [], []
            for s in steps:
                v = [dict(r["evals"])[s] for r in members if s in dict(r["evals"])]
                mean.append(np.mean(v))
                std.append(np.std(v, ddof=1) if len(v) > 1 else 0.0)
                counts.append(len(v))
            mean, std = np.array(mean), np.array(std)
            (line,) = ax.plot(steps, mean, "o-", label=f"{m} ({seed_label(counts)})")
            lo, hi = np.clip(mean - std, 0, 100), np.clip(mean + std, 0, 100)
            ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2)
        head = f"{env} {task}" + (f": {name}" if name else "")
        ax.set(xlabel="gradient steps", ylabel="success (%)", ylim=(-2, 102), title=head)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title="mean over seeds, band ± sample std", title_fontsize=7)
    if title:
        fig.suptitle(textwrap.fill(title, width=int(14 * fig.get_figwidth())), fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


__all__ = ["curve_panels", "expand_run_dirs", "plot_seed_bands", "sweep_markdown", "sweep_tables", "table3_reference"]
