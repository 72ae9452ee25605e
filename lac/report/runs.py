"""``lac report``: run directories -> a results table (Markdown/JSON) and a learning-curve figure."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from lac.config import RESUME_SETTINGS, Config, ConfigError, make_config, resolve
from lac.core.errors import UserError
from lac.run.records import final_score, load_config, read_jsonl, score_standard_error
from lac.run.rundir import RunDir
from lac.sweep.cell import cell_conflicts, sweep_id


def _preset_config(cfg: Config) -> Config:
    """The preset's configuration for the run's data (an own-data family without a default alpha keeps the run's)."""
    try:
        return make_config(cfg.preset, env=cfg.env, dataset=cfg.dataset)
    except ConfigError:
        return make_config(cfg.preset, env=cfg.env, dataset=cfg.dataset, alpha=cfg.alpha)


def reproduce_command(cfg: Config, run_dir: Path) -> str:
    """The ``lac train`` command that recreates a run: the preset plus every field that differs from it."""
    base = _preset_config(cfg)
    skip = {"preset", "progress"}
    parts = [f"lac train --preset {cfg.preset}", f"--env {cfg.env}"]
    for f in dataclasses.fields(Config):
        if f.name in skip or f.name == "env":
            continue
        value, default = getattr(cfg, f.name), getattr(base, f.name)
        if value != default:
            flag = "--" + f.name.replace("_", "-")
            if isinstance(value, bool):
                parts.append(flag if value else "--no-" + f.name.replace("_", "-"))
            elif isinstance(value, tuple):
                parts.append(f"{flag} {' '.join(map(str, value))}")
            else:
                parts.append(f"{flag} {value}")
    parts.append(f"--run-dir {run_dir}")
    return " ".join(parts)


# Fields that do not change what a run learns: runs that differ only in these are seeds of one configuration.
_NOT_CONFIGURATION = {
    "seed",
    "updates_per_call",
    "steps",
    "progress",
    "data_dir",
    "generate_data",
    "log_every",
    "checkpoint_every",
    "keep_checkpoints",
}


def _as_planned(cfg: Config) -> Config:
    """The run's config as it was asked for: CAC's schedule horizon, resolved to the steps when the run
    started, counts as unset when it still equals them (a CAC run extended past them, by ``--resume --steps``
    or a sweep's raised steps, is labelled with its horizon: it learns another schedule than a fresh run)."""
    if cfg.consistency_horizon is not None and cfg.consistency_horizon == cfg.steps:
        return dataclasses.replace(cfg, consistency_horizon=None)
    return cfg


def configuration_key(cfg: Config) -> str:
    """What a run learns with, minus its seed and bookkeeping: equal keys are seeds of one configuration."""
    d = {k: v for k, v in dataclasses.asdict(_as_planned(cfg)).items() if k not in _NOT_CONFIGURATION}
    return json.dumps(d, sort_keys=True, default=list)


def method_label(cfg: Config) -> str:
    """The preset plus every learning field that differs from it (what a table column is)."""
    base, cfg = _preset_config(cfg), _as_planned(cfg)
    diffs = [
        f"{f.name}={getattr(cfg, f.name)}"
        for f in dataclasses.fields(Config)
        if f.name not in _NOT_CONFIGURATION | {"env", "preset", "eval_every", "eval_episodes"}
        and getattr(cfg, f.name) != getattr(base, f.name)
    ]
    return cfg.preset + (f" ({', '.join(diffs)})" if diffs else "")


# The training diagnostics the report shows, as the trainer logs them (lac/algo/agent.py, lac/algo/losses.py).
DIAGNOSTICS = ("q_mean", "target_mean", "critic_loss", "bc_mse", "actor_q_loss", "actor_bc_loss")
LAST_LOGS = 5


def _last_logs(metrics: list[dict]) -> dict:
    """The mean of each diagnostic over the last ``LAST_LOGS`` logged rows (one log is noisy)."""
    tail = metrics[-LAST_LOGS:]
    return {
        k: (sum(m[k] for m in tail) / len(tail) if tail and all(k in m for m in tail) else None) for k in DIAGNOSTICS
    }


def collect(run_dirs, at=(10_000, 20_000), planned: dict | None = None) -> list[dict]:
    """One row per run directory. ``planned`` maps a sweep cell's run directory to its Config (from
    ``expand_run_dirs``): a cell not started yet is a "not started" row, and a started one counts as finished
    only at the sweep's steps (a run the sweep will extend, e.g. one copied from a shorter sweep, is unfinished)."""
    planned = planned or {}
    rows = []
    for d in run_dirs:
        d = Path(d)
        started = str(d) not in planned or RunDir(d).is_run()
        cfg = _recorded_config(d) if started else planned[str(d)]
        conflicts = []
        if started and str(d) in planned:  # what the sweep resumes it with (as lac.sweep.cell.run_cell does)
            conflicts = cell_conflicts(d, json.loads(planned[str(d)].to_json()), sweep_id(d.parent.parent))
            cfg = dataclasses.replace(cfg, **{k: getattr(planned[str(d)], k) for k in RESUME_SETTINGS})
        evals = read_jsonl(RunDir(d).eval_file)
        metrics = read_jsonl(RunDir(d).metrics_file)
        meta = RunDir(d).metadata()
        by_step = {e["step"]: e for e in evals}
        row = {
            "run": d.name,
            "run_dir": str(d),
            "env": cfg.env,
            "preset": cfg.preset,
            "family": cfg.family,
            "critic": f"{cfg.critic}/{cfg.critic_loss}/n={cfg.n_step}",
            "support": cfg.support,
            "v_range": [meta.get("support", {}).get("v_min"), meta.get("support", {}).get("v_max")],
            "reward_scale": meta.get("reward_scale"),
            "actor_loss": cfg.actor_loss,
            "alpha": cfg.alpha,
            "gamma": cfg.gamma,
            "seed": cfg.seed,
            "steps_done": _steps_done(d, cfg, metrics, evals),
            "steps_planned": cfg.total_steps,
            "online": _online_pair(cfg, by_step, meta),
            "success_at": {str(s): (_pct100(by_step[s]["success"]) if s in by_step else None) for s in at},
            "score": _pct100(final_score(evals)),
            "score_se": _pct100(score_standard_error(evals)),  # from its episodes alone (a floor, not seed spread)
            "evals": [(e["step"], 100 * e["success"]) for e in evals if e.get("success") is not None],
            "return_mean": None if not evals else sum(e.get("return_mean", 0.0) for e in evals[-3:]) / len(evals[-3:]),
            "last_logs": _last_logs(metrics),
            "command": reproduce_command(cfg, d),
            "configuration": configuration_key(cfg),
            "method": method_label(cfg),
            "started": started,
            "data_file": data_file_label(meta),
            "conflicts": conflicts,  # learning fields in which a sweep cell's run differs from the cell
            # what the scaling figures (lac.report.scaling) read: the critic's recipe and depth, the actor's size,
            # and a step's cost on the machine it ran on
            "critic_recipe": (cfg.critic, cfg.critic_loss, cfg.n_step),
            "critic_layers": cfg.critic_blocks * cfg.critic_sublayers if cfg.critic == "resmlp" else cfg.critic_depth,
            "critic_width": cfg.critic_width,
            "actor_hidden": list(cfg.actor_hidden),
            "param_counts": meta.get("param_counts"),
            "obs_dim": meta.get("obs_dim"),
            "act_dim": meta.get("act_dim"),
            "steps_per_sec": _median([m["steps_per_sec"] for m in metrics[1:] if m.get("steps_per_sec")]),
            "cpu": _cpu(meta),
        }
        rows.append(row)
    return rows


def _cpu(meta: dict) -> str:
    """The CPU a run's steps ran on, from its training segments: one name, ``mixed`` where its segments ran on
    different ones, ``unrecorded`` where none says (runs from before segments recorded it)."""
    cpus = {seg.get("cpu") for seg in meta.get("history") or []}
    named = sorted(c for c in cpus if c)
    if not named:
        return "unrecorded"
    return named[0] if len(named) == 1 and None not in cpus else "mixed"


def _recorded_config(run_dir: Path) -> Config:
    """A run's config.json with the per-environment defaults the trainer fills filled in: a run written before
    such a field existed (e.g. ``expectile``) recorded none, and is the default's run, not another configuration."""
    cfg = load_config(run_dir)
    try:
        return resolve(cfg)
    except ConfigError:
        return cfg


def _steps_done(run_dir: Path, cfg: Config, metrics: list[dict], evals: list[dict]) -> int:
    """The steps a run has logged; one at its planned steps counts as finished only once its summary says so
    (until then its final evaluation is still running: it counts as far as its last evaluation)."""
    step, total = (metrics[-1]["step"] if metrics else 0), cfg.total_steps
    if step < total:
        return step
    summary = RunDir(run_dir).summary()
    if summary is not None and summary.get("steps", 0) >= total:
        return step
    return min(total - 1, evals[-1]["step"] if evals else 0)


def _online_pair(cfg: Config, by_step: dict, meta: dict) -> dict | None:
    """A fine-tuned run's success at the end of its offline steps and at its last evaluation (the FQL paper's
    Table 4 pair); None for an offline run."""
    if not cfg.online_steps:
        return None
    last = max((s for s in by_step if by_step[s].get("success") is not None), default=None)
    before = by_step.get(cfg.steps, {}).get("success")
    return {
        "offline_steps": cfg.steps,
        "online_steps": cfg.online_steps,
        "before": _pct100(before),
        "after": _pct100(by_step[last]["success"]) if last is not None and last > cfg.steps else None,
        "after_step": last if last is not None and last > cfg.steps else None,
        "from": (meta.get("finetuned_from") or {}).get("run_dir"),
    }


def online_markdown(rows: list[dict]) -> list[str]:
    """The fine-tuned runs as the FQL paper's Table 4 shows them: success offline -> after the online steps."""
    tuned = [r for r in rows if r.get("online")]
    if not tuned:
        return []
    out = ["Offline -> online (success at the last offline step -> at the last evaluation online):", ""]
    out += ["| run | seed | offline steps | online steps | offline -> online |", "| --- | --- | --- | --- | --- |"]
    for r in tuned:
        o = r["online"]
        at = f" (step {o['after_step']})" if o["after"] is not None else ""
        pair = f"{_pct(o['before'])} -> {_pct(o['after'])}{at}"
        out.append(f"| {r['run']} | {r['seed']} | {o['offline_steps']} | {o['online_steps']} | {pair} |")
    return [*out, ""]


def _median(values: list[float]) -> float | None:
    """The median of a run's logged step rates (the first log, which includes compilation, left out)."""
    return float(sorted(values)[len(values) // 2]) if values else None


def _pct100(v):
    return None if v is None else 100 * v


def _mean(values):
    return None if not values or any(v is None for v in values) else sum(values) / len(values)


def seed_means(rows: list[dict], at=(10_000, 20_000)) -> list[dict]:
    """Runs grouped by configuration (all but the seed): the mean success at each step and the mean score.

    A mean is given only when every seed of the group has the value (a run still short of a step gives none).
    """
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["configuration"], []).append(r)
    out = []
    for members in groups.values():
        first = members[0]
        done = all(m["steps_done"] >= m["steps_planned"] for m in members)
        out.append(
            {
                "runs": [m["run"] for m in members],
                "seeds": [m["seed"] for m in members],
                "configuration": (
                    f"{first['preset']} ({first['critic']}), {_support_cell(first)}, {_objective(first)}"
                ),
                "success_at": {str(s): _mean([m["success_at"][str(s)] for m in members]) for s in at},
                "score": _mean([m["score"] for m in members]) if done else None,
            }
        )
    return out


def seed_label(counts: list[int]) -> str:
    """A learning curve's legend: how many seeds each point averages (fewer where runs are unfinished)."""
    lo, hi = min(counts), max(counts)
    if lo == hi:
        return "1 seed" if hi == 1 else f"{hi} seeds"
    return f"{lo}-{hi} seeds per point"


def _objective(row: dict) -> str:
    """The actor's objective and its alpha: the deterministic family's actor loss, else the family's."""
    name = row["actor_loss"] if row.get("family", "deterministic") == "deterministic" else row["family"]
    return f"{name} ({row['alpha']:g})"


def _support_cell(r: dict) -> str:
    lo, hi = r["v_range"]
    if "/mse/" in r["critic"]:
        return "none (MSE critic)"
    cell = f"{r['support']} [{lo:g}, {hi:g}]" if lo is not None else r["support"]
    if r["reward_scale"] not in (None, 1.0):
        cell += f", rewards x{r['reward_scale']:.3g}"
    return cell


def _pct(v) -> str:
    return "—" if v is None else f"{v:.1f}%"


def data_file_label(meta: dict) -> str | None:
    """The data file a run trained on, as its metadata records it: its sha256's head, else what the run recorded
    instead (the user's own data, an official OGBench file); None for a run from before runs recorded it."""
    if "dataset_sha256" not in meta:
        return None
    sha = meta["dataset_sha256"]
    return f"`{sha[:12]}...`" if sha else meta.get("dataset_provenance")


def data_files_lines(rows: list[dict]) -> list[str]:
    """Which data file the started runs trained on, by its sha256 or, without one, what the run recorded
    instead (OGBench's oracles can generate another file on another machine, so seeds of one row may differ in
    their data); nothing when no run recorded it."""
    by: dict = {}
    for r in rows:
        if r.get("started", True):
            by.setdefault(r.get("data_file"), []).append(r["run"])
    if not any(by):
        return []
    parts = [f"{k} ({', '.join(v)})" for k, v in by.items() if k]
    if None in by:
        parts.append(f"not recorded ({len(by[None])} run{'s' * (len(by[None]) > 1)} from before runs recorded it)")
    return ["Training data, the sha256 of the file each run trained on: " + "; ".join(parts) + ".", ""]


def markdown(rows: list[dict], at=(10_000, 20_000)) -> str:
    head = (
        ["run", "preset", "critic", "support [v_min, v_max]", "actor loss (alpha)", "seed", "steps"]
        + [f"success @{s // 1000}K" for s in at]
        + ["score (last 3)", "return (last 3)"]
    )
    out = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [
            r["run"],
            r["preset"],
            r["critic"],
            _support_cell(r),
            _objective(r),
            str(r["seed"]),
            f"{r['steps_done']}/{r['steps_planned']}" if r.get("started", True) else "not started",
        ]
        cells += ["—" if r["success_at"][str(s)] is None else f"{r['success_at'][str(s)]:.0f}%" for s in at]
        if r["score"] is None:
            cells.append("—")
        elif r["steps_done"] < r["steps_planned"]:
            cells.append(f"(running: {r['score']:.1f}% so far)")
        else:
            cells.append(f"{r['score']:.1f}%")
        cells.append("—" if r["return_mean"] is None else f"{r['return_mean']:.1f}")
        out.append("| " + " | ".join(cells) + " |")
    out.append("")
    out.append(
        "Success: % of the evaluation episodes (50 unless the run says otherwise); score: mean of the last "
        "three evaluations (Appendix B), or of all when a run has fewer."
    )
    out.append("")
    out += data_files_lines(rows)
    means = seed_means(rows, at)
    if any(len(g["runs"]) > 1 for g in means):
        out.append("Mean over seeds (runs that differ only in the seed):")
        out.append("")
        head = ["configuration", "seeds"] + [f"mean success @{s // 1000}K" for s in at] + ["mean score"]
        out += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for g in means:
            cells = [g["configuration"], ", ".join(map(str, g["seeds"]))] + [_pct(g["success_at"][str(s)]) for s in at]
            cells.append(_pct(g["score"]))
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    out += online_markdown(rows)
    out.append(
        f"Critic and actor at the end of each run (mean of the last {LAST_LOGS} logs): Q and the n-step "
        "target on dataset actions, the critic's loss, the actor's mean squared distance to the dataset "
        "actions, and the two terms of its loss:"
    )
    out.append("")
    out += ["| run | " + " | ".join(DIAGNOSTICS) + " |", "|" + " --- |" * (len(DIAGNOSTICS) + 1)]
    for r in rows:
        vals = [r["last_logs"].get(k) for k in DIAGNOSTICS]
        out.append("| " + " | ".join([r["run"]] + ["—" if v is None else f"{v:.4g}" for v in vals]) + " |")
    out.append("")
    out.append("Reproduce:")
    out.append("")
    out.append("```")
    out += [r["command"] for r in rows]
    out.append("```")
    return "\n".join(out) + "\n"


def plot(rows: list[dict], out: Path, title: str | None = None) -> Path:
    import matplotlib  # (the train extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (the train extra)

    if not any(r["evals"] for r in rows):
        raise UserError("no run has an evaluation yet; nothing to plot")
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in rows:
        if r["evals"]:
            xs, ys = zip(*r["evals"])
            ax.plot(xs, ys, "o-", label=r["run"])
    if title is None:
        envs = sorted({r["env"] for r in rows})
        title = "learning curves: " + ", ".join(envs)
    ax.set(xlabel="gradient steps", ylabel="success (%)", ylim=(-2, 102), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)


__all__ = [
    "collect",
    "configuration_key",
    "markdown",
    "method_label",
    "plot",
    "reproduce_command",
    "seed_label",
    "seed_means",
]
