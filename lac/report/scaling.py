"""``lac report --depth-figure / --nstep-figure / --actor-figure``: the paper's scaling figures from run directories.

Figure 3: success against critic depth for three critics (a plain MLP with 1-step MSE targets, the residual LayerNorm
backbone with 1-step MSE targets, the full LAC critic). Figure 4: the residual backbone with the categorical loss,
depth against the n-step horizon, as a heatmap with its values printed. Figure 6: the 32-layer LAC critic with
actors of growing size, success against the actor's parameter count. Each point is the mean over the finished
seeds of a configuration (its spread is printed beside it), and a step's cost per depth comes from the runs' own
logs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lac.core.errors import UserError
from lac.report.sweep import seed_stats

# Figure 3's critics, by (critic network, TD loss, n): the label each line carries
DEPTH_CRITICS = {
    ("mlp", "mse", 1): "plain MLP, 1-step MSE (TD3+BC's)",
    ("resmlp", "mse", 1): "residual + LayerNorm, 1-step MSE",
    ("resmlp", "categorical", 4): "LAC: residual + LayerNorm, n = 4, categorical",
}
LAC_ACTOR = [256, 256]  # the actor of Figures 3 and 4 (lac-s's, and td3bc's)
LAC_DEPTH = 32  # the critic of Figure 6
SPREAD_LABEL = "success (%): mean; bar ± sample std, x each seed"  # the y axis of Figures 3 and 6 (see _line)


def _finished(r: dict) -> bool:
    return r["steps_done"] >= r["steps_planned"] and r["score"] is not None


def _points(rows: list[dict], key) -> dict:
    """Finished runs grouped by ``key(row)`` (None: left out) -> their seeds' stats and mean step rate."""
    groups: dict = {}
    for r in rows:
        k = key(r)
        if k is not None:
            groups.setdefault(k, []).append(r)
    out = {}
    for k, members in groups.items():
        done = [r for r in members if _finished(r)]
        rates = [r["steps_per_sec"] for r in done if r.get("steps_per_sec")]
        out[k] = {
            **seed_stats([r["score"] for r in done]),
            "runs": len(members),
            "seeds": sorted(r["seed"] for r in done),
            "scores": [r["score"] for r in sorted(done, key=lambda r: r["seed"])],  # in the seeds' order
            # a one-seed point's score: its standard error from its evaluation episodes alone (a floor, see _text)
            "episode_se": done[0].get("score_se") if len(done) == 1 else None,
            "steps_per_sec": sum(rates) / len(rates) if rates else None,
            "cpus": sorted({r.get("cpu") or "unrecorded" for r in done}),  # whose steps/s those are
        }
    return out


def depth_points(rows: list[dict]) -> dict:
    """Figure 3's points: ``(critic label, layers) -> stats`` for runs with the [256]x2 actor and width 256."""

    def key(r):
        label = DEPTH_CRITICS.get(tuple(r["critic_recipe"]))
        if label is None or r["actor_hidden"] != LAC_ACTOR or r["critic_width"] != 256:
            return None
        return label, r["critic_layers"]

    return _points(rows, key)


def _nstep_cells(rows: list[dict]) -> dict:
    """``(n, layers) -> stats`` for every run of the residual categorical critic with the [256]x2 actor."""

    def key(r):
        critic, loss, n = r["critic_recipe"]
        if (critic, loss) != ("resmlp", "categorical") or r["actor_hidden"] != LAC_ACTOR:
            return None
        return n, r["critic_layers"]

    return _points(rows, key)


def _nstep_grid(rows: list[dict]) -> tuple[dict, list[int]]:
    """Figure 4's cells at the depths that ran two horizons or more, and the depths left out for they ran one (such
    as Figure 3's 64-layer LAC critic: a point of Figure 3 that compares no horizons)."""
    cells = _nstep_cells(rows)
    horizons: dict = {}
    for n, d in cells:
        horizons.setdefault(d, set()).add(n)
    alone = sorted(d for d, ns in horizons.items() if len(ns) < 2)
    return {k: c for k, c in cells.items() if k[1] not in alone}, alone


def left_out_sentence(alone: list[int]) -> str:
    """The heatmap table's line on the depths it leaves out, in the singular or the plural as they number."""
    one = len(alone) == 1
    names = [f"{d} layers" for d in alone]
    listed = names[0] if one else ", ".join(names[:-1]) + " and " + names[-1]
    return (f"Left out of the grid, for {'it' if one else 'they'} ran one horizon only: {listed} "
            f"(Figure 3 has {'it' if one else 'them'}).")  # fmt: skip


def nstep_points(rows: list[dict]) -> dict:
    """Figure 4's cells: ``(n, layers) -> stats``, at the depths that ran two horizons or more."""
    return _nstep_grid(rows)[0]


def actor_points(rows: list[dict]) -> dict:
    """Figure 6's points: ``(actor parameters, hidden sizes) -> stats`` for the 32-layer LAC critic."""

    def key(r):
        if tuple(r["critic_recipe"]) != ("resmlp", "categorical", 4) or r["critic_layers"] != LAC_DEPTH:
            return None
        if not r.get("param_counts"):
            return None
        return r["param_counts"]["actor"], "x".join(map(str, r["actor_hidden"]))

    return _points(rows, key)


# what a one-seed score's episode standard error is, said once for the depth and actor tables and the heatmap's note
SE_FLOOR = "a floor on how sure one run's score is, since another seed adds its own spread"
EPISODE_SE_NOTE = (
    "A point of one seed carries its score's standard error from its own evaluation episodes alone (binomial, over "
    f"the last three evaluations): {SE_FLOOR}."
)


def _text(c: dict) -> str:
    if c["mean"] is None:
        return f"queued or running ({c['runs']} run(s), none finished)"
    if c["n"] < 2:
        se = "" if c.get("episode_se") is None else f"; episodes' s.e. {c['episode_se']:.1f}"
        return f"{c['mean']:.1f} (one seed: seed {c['seeds'][0]}{se})"
    lo, hi = c["ci95"]
    return f"{c['mean']:.1f} ± {c['std']:.1f} [{lo:.1f}, {hi:.1f}] ({c['n']} seeds)"


def _rate(c: dict) -> str:
    return "" if c["steps_per_sec"] is None else f"{c['steps_per_sec']:.1f}"


def depth_markdown(rows: list[dict]) -> str:
    pts = depth_points(rows)
    if not pts:
        return ""
    out = [
        "Figure 3 shape: score (success %, mean of the last three evaluations) against critic depth (hidden layers; "
        "a residual block is 4), mean ± sample std over seeds [95% bootstrap interval], and a step's cost "
        "(update steps per second, the runs' logged median, evaluations included, on the CPU named beside it: rates "
        "of two CPUs do not compare). " + EPISODE_SE_NOTE,
        "",
        "| critic | layers | score | steps/s | CPU |",
        "| --- | ---: | --- | ---: | --- |",
    ]
    order = list(DEPTH_CRITICS.values())
    for (label, layers), c in sorted(pts.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1])):
        out.append(f"| {label} | {layers} | {_text(c)} | {_rate(c)} | {', '.join(c['cpus'])} |")
    return "\n".join(out) + "\n"


def _cell_text(c: dict, fmt: str, sep: str = " ") -> str:
    """A heatmap cell's score; a cell of two seeds or more also gives its sample std and its seed count."""
    if c["n"] < 2:
        return format(c["mean"], fmt)
    return f"{c['mean']:{fmt}}{sep}± {c['std']:{fmt}} ({c['n']} seeds)"


def nstep_markdown(rows: list[dict]) -> str:
    pts, alone = _nstep_grid(rows)
    if not pts:
        return ""
    ns = sorted({n for n, _ in pts})
    depths = sorted({d for _, d in pts})
    out = [
        "Figure 4 shape: the residual LayerNorm critic with the categorical loss, score by n-step horizon (rows) and "
        "depth (columns); a cell is one seed unless it says otherwise, and one seed is one seed.",
        "",
        "| n | " + " | ".join(f"{d} layers" for d in depths) + " |",
        "| --- |" + " ---: |" * len(depths),
    ]
    for n in ns:
        cells = []
        for d in depths:
            c = pts.get((n, d))
            cells.append("" if c is None else ("queued" if c["mean"] is None else _cell_text(c, ".1f")))
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    if alone:
        out += ["", left_out_sentence(alone)]
    ses = [c["episode_se"] for c in pts.values() if c.get("episode_se") is not None]
    if ses:
        span = f"{min(ses):.1f} to {max(ses):.1f} points"
        out += ["", "Where a cell is one run, its score's standard error from its own evaluation episodes alone "
                f"(binomial, the last three evaluations) is {span}: {SE_FLOOR}."]  # fmt: skip
    return "\n".join(out) + "\n"


def actor_markdown(rows: list[dict], latency: dict | None = None) -> str:
    pts = actor_points(rows)
    if not pts:
        return ""
    latency = latency or {}
    out = [
        "Figure 6 shape: the 32-layer LAC critic with actors of growing size; score against the actor's parameters. "
        + EPISODE_SE_NOTE,
        "",
        "| actor | parameters | score | batch-1 latency (p50) |",
        "| --- | ---: | --- | ---: |",
    ]
    for (params, hidden), c in sorted(pts.items()):
        lat = latency.get(hidden)
        out.append(
            f"| {actor_shape(hidden)} | {params:,} | {_text(c)} | {'' if lat is None else f'{1000 * lat:.1f} us'} |"
        )
    return "\n".join(out) + "\n"


def _plt():
    import matplotlib  # (the train extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (the train extra)

    return matplotlib, plt


def _line(ax, xs, cs, label, marker="o"):
    """One line through the points' means. A point of two seeds or more carries a bar of ± one sample std and its
    seeds' own scores as crosses; a point of one seed says so. (No band between points: it would draw a spread at
    depths or sizes that no run measured.)"""
    done = [(x, c) for x, c in zip(xs, cs) if c["mean"] is not None]
    if not done:
        return
    x = np.array([d[0] for d in done], float)
    y = np.array([d[1]["mean"] for d in done])
    from matplotlib.transforms import offset_copy  # (the train extra)

    (line,) = ax.plot(x, y, marker + "-", label=label)
    for xi, (_, c) in zip(x, done):
        if c["n"] >= 2:
            ax.errorbar(xi, c["mean"], yerr=c["std"], color=line.get_color(), capsize=3, lw=1)
            beside = offset_copy(ax.transData, ax.figure, x=6, units="points")  # the seeds just right of the bar
            ax.plot(np.full(len(c["scores"]), xi), c["scores"], "x", color=line.get_color(), ms=4, transform=beside)
        else:
            ax.annotate("1 seed", (xi, c["mean"]), textcoords="offset points", xytext=(3, -10), fontsize=6)


def depth_figure(rows: list[dict], out: Path) -> Path:
    """Figure 3: success against critic depth (log axis), one line per critic (see ``_line`` for the spread)."""
    pts = depth_points(rows)
    if not any(c["mean"] is not None for c in pts.values()):
        raise UserError("no finished run of Figure 3's critics ([256]x2 actor, width 256) to draw")
    matplotlib, plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label in DEPTH_CRITICS.values():
        here = sorted((layers, c) for (lab, layers), c in pts.items() if lab == label)
        _line(ax, [h[0] for h in here], [h[1] for h in here], label)
    _depth_axis(ax, matplotlib)
    ax.set(ylabel=SPREAD_LABEL, ylim=(-3, 103), title="critic depth (Figure 3 shape)")
    ax.legend(fontsize=7, loc="best")
    return _save(fig, plt, out)


def nstep_figure(rows: list[dict], out: Path) -> Path:
    """Figure 4: the n-step x depth heatmap of the residual categorical critic, each cell's score printed."""
    pts = nstep_points(rows)
    if not any(c["mean"] is not None for c in pts.values()):
        raise UserError("no finished run of the residual categorical critic ([256]x2 actor) to draw")
    _, plt = _plt()
    ns = sorted({n for n, _ in pts})
    depths = sorted({d for _, d in pts})
    grid = np.full((len(ns), len(depths)), np.nan)
    for (n, d), c in pts.items():
        if c["mean"] is not None:
            grid[ns.index(n), depths.index(d)] = c["mean"]
    fig, ax = plt.subplots(figsize=(1.3 * len(depths) + 2.2, 0.8 * len(ns) + 1.8))
    im = ax.imshow(grid, cmap="viridis", vmin=0, vmax=100, origin="lower", aspect="auto")
    for i, n in enumerate(ns):
        for j, d in enumerate(depths):
            c = pts.get((n, d))
            text = "" if c is None else ("queued" if c["mean"] is None else _cell_text(c, ".0f", "\n"))
            dark = np.isnan(grid[i, j]) or grid[i, j] > 60
            ax.text(j, i, text, ha="center", va="center", fontsize=9, color="black" if dark else "white")
    ax.set_xticks(range(len(depths)), [str(d) for d in depths])
    ax.set_yticks(range(len(ns)), [str(n) for n in ns])
    ax.set(xlabel="critic depth (layers)", ylabel="n-step horizon", title="depth x n-step (Figure 4 shape)")
    fig.colorbar(im, ax=ax, label="success (%)")
    return _save(fig, plt, out)


def actor_shape(hidden: str) -> str:
    """An actor's hidden sizes as the paper writes them: "256x256" -> "[256]x2", "512x256" -> "[512, 256]"."""
    sizes = hidden.split("x")
    return f"[{sizes[0]}]x{len(sizes)}" if len(set(sizes)) == 1 else f"[{', '.join(sizes)}]"


def actor_figure(rows: list[dict], out: Path, latency: dict | None = None) -> Path:
    """Figure 6: success against the actor's parameter count (log axis); each point's shape (and its artifact's
    batch-1 latency where given) is written under it at the foot of the axes, clear of the points and their bars."""
    pts = actor_points(rows)
    if not any(c["mean"] is not None for c in pts.values()):
        raise UserError("no finished run of the 32-layer LAC critic to draw")
    _, plt = _plt()
    latency = latency or {}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    here = sorted(pts.items())
    _line(ax, [p for (p, _), _ in here], [c for _, c in here], "LAC critic, 32 layers")
    drawn = [params for (params, _), c in here if c["mean"] is not None]
    for (params, hidden), c in here:
        if c["mean"] is None:
            continue
        lat = latency.get(hidden)
        label = actor_shape(hidden) + ("" if lat is None else f"\n{1000 * lat:.0f} us")
        ax.annotate(label, (params, 2), ha="center", va="bottom", fontsize=7)
        ax.axvline(params, color="0.85", lw=0.6, zorder=0)
    ax.set_xscale("log")
    ax.set_xlim(min(drawn) / 2, max(drawn) * 2)  # room for the first and last labels
    ax.set(xlabel="actor parameters (log scale)", ylabel=SPREAD_LABEL, ylim=(-3, 103))
    foot = "its shape and batch-1 latency (p50)" if latency else "its shape"
    ax.set_title(f"actor size (Figure 6 shape); under each point, {foot}", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, plt, out)


def _depth_axis(ax, matplotlib) -> None:
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set_xlabel("critic depth (hidden layers, log scale)")
    ax.grid(alpha=0.3)


def _save(fig, plt, out: Path) -> Path:
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)
