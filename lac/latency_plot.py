"""Figure 1's drawing: success against per-action latency on a log axis, with each point's spread over seeds and
labels that stand apart (``lac bench plot``, ``lac report --figure1``, the demo's figures)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

from lac.core.errors import UserError


def plot(doc: dict, out: Path, scores: dict | None = None, title: str = "success vs latency") -> Path:
    """Success versus per-action latency (Figure 1): one point per method that has a score, with its spread over
    seeds (``score_std``, a vertical bar) where it has one; labels placed where they overlap no other label."""
    import matplotlib  # (the train extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (the train extra)

    scores = dict(scores or {})
    points = []
    backends = sorted({r["backend"] for r in doc["results"]})
    for r in doc["results"]:
        score = r.get("score", scores.get(r["method"]))
        if score is not None:
            label = r["method"] if len(backends) == 1 else f"{r['method']} ({r['backend']})"
            points.append((r["mean_ms"], score, r.get("score_std"), label, r["method"].startswith("LAC")))
    if not points:
        raise UserError(
            'no method has a score: pass --scores SCORES.json ({"METHOD": success_percent, ...}) '
            "or measure artifacts from run directories that have summary.json"
        )
    fig, ax = plt.subplots(figsize=(7, 4.6))
    for x, y, err, _, lac_point in points:
        color = "tab:red" if lac_point else "tab:blue"
        if err:
            ax.errorbar(x, y, yerr=err, fmt="none", ecolor=color, alpha=0.5, capsize=3)
        ax.scatter(x, y, s=90 if lac_point else 50, marker="*" if lac_point else "o", color=color, zorder=3)
    ax.set_xscale("log")
    xs = [p[0] for p in points]
    ax.set_xlim(min(xs) / 2.5, max(xs) * 4)  # a margin; _fit_labels_right widens it where a label needs more
    ax.set_ylim(-5, 110)
    spread = any(p[2] for p in points)
    ylabel = "success (%): mean, bar ± sample std over seeds" if spread else "success (%)"
    ax.set(xlabel="per-action latency at batch 1 (log scale)", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    labelled = [(x, y, label) for x, y, _, label, _ in points]
    _fit_labels_right(ax, labelled)
    latency_ticks(ax)
    _place_labels(ax, labelled)
    out = Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def latency_ticks(ax) -> None:
    """A log latency axis's ticks at 1-2-5 per decade, or 1-3, or 1 where the range is too wide for those labels
    to stand apart, each in the unit that reads best."""
    import matplotlib.ticker as ticker  # (the train extra)

    ax.xaxis.set_minor_locator(ticker.NullLocator())
    ax.xaxis.set_major_formatter(ticker.FuncFormatter(_latency_tick))
    renderer = ax.figure.canvas.get_renderer()
    lo, hi = ax.get_xlim()
    for subs in ((1.0, 2.0, 5.0), (1.0, 3.0), (1.0,)):
        ax.xaxis.set_major_locator(ticker.LogLocator(base=10, subs=subs))
        ax.figure.canvas.draw()
        shown = [t for t, x in zip(ax.get_xticklabels(), ax.get_xticks()) if lo <= x <= hi and t.get_text()]
        boxes = [t.get_window_extent(renderer).expanded(1.2, 1.0) for t in shown]
        if not any(a.overlaps(b) for a, b in itertools.pairwise(boxes)):
            return


def _latency_tick(ms: float, _pos=None) -> str:
    """A latency axis tick in the unit that reads best: 20 us, 500 us, 2 ms."""
    return f"{ms * 1000:g} us" if ms < 1 else f"{ms:g} ms"


LABEL_OFFSETS = [(6, 4), (6, -12), (-6, 8), (-6, -14), (6, 16), (6, -24), (-6, 20), (-6, -26), (6, 28), (6, -36)]


def _fit_labels_right(ax, points: list[tuple[float, float, str]]) -> None:
    """Widen a log x axis on the right until every label fits at its first place, right of its point."""
    renderer = ax.figure.canvas.get_renderer()
    for _ in range(4):  # each widening shrinks a decade's width in pixels: a few rounds settle it
        frame = ax.get_window_extent(renderer)
        lo, hi = ax.get_xlim()
        per_decade = frame.width / math.log10(hi / lo)
        over = 0.0
        for x, y, label in points:
            text = ax.annotate(label, (x, y), textcoords="offset points", xytext=LABEL_OFFSETS[0], fontsize=8)
            over = max(over, text.get_window_extent(renderer).x1 + 4 - frame.x1)
            text.remove()
        if over <= 0:
            return
        ax.set_xlim(lo, hi * 10 ** (over / per_decade))


def _place_labels(ax, points: list[tuple[float, float, str]]) -> None:
    """Each point's label beside it, at the first of a few offsets (right, below, left, further out) where its box
    overlaps no other point and no label placed before, and stays inside the axes."""
    from matplotlib.transforms import Bbox  # (the train extra)

    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    markers = {}  # each point's marker, as a box in display space: a label is not drawn over another point
    for x, y, label in points:
        px, py = ax.transData.transform((x, y))
        markers[label] = Bbox.from_extents(px - 5, py - 5, px + 5, py + 5)
    placed = []
    for x, y, label in sorted(points, key=lambda p: (-p[1], p[0])):
        others = [b for name, b in markers.items() if name != label]
        for dx, dy in LABEL_OFFSETS:
            text = ax.annotate(
                label,
                (x, y),
                textcoords="offset points",
                xytext=(dx, dy),
                ha="left" if dx > 0 else "right",
                fontsize=8,
            )
            box = text.get_window_extent(renderer).expanded(1.05, 1.15)
            inside = box.x0 >= frame.x0 and box.x1 <= frame.x1 and box.y0 >= frame.y0 and box.y1 <= frame.y1
            if inside and not any(box.overlaps(b) for b in placed + others):
                placed.append(box)
                break
            text.remove()
        else:  # nowhere free: the first offset, drawn over
            ax.annotate(label, (x, y), textcoords="offset points", xytext=LABEL_OFFSETS[0], fontsize=8)
