"""A run's records on disk: its saved config, the JSONL logs (read, cut back on resume, mirrored as CSV), the
learning curve, and the score (Appendix B). No JAX: the reports read runs through it."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from lac.config import Config
from lac.core.atomic import atomic_write, atomic_write_text
from lac.run.errors import RunDirError
from lac.run.rundir import RunDir


def load_config(run_dir: Path) -> Config:
    """A run directory's saved config (``config.json``), as it was written."""
    path = RunDir(run_dir).config_file
    if not path.exists():
        raise RunDirError(f"{run_dir} is not a run directory (no config.json)")
    return Config.from_dict(json.loads(path.read_text()))


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSONL log; a last line cut by a crash is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def truncate_jsonl(path: Path, max_step: int) -> None:
    """Drop records written after the checkpoint we resume from (they will be written again)."""
    if path.exists():
        keep = [r for r in read_jsonl(path) if r.get("step", 0) <= max_step]
        atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in keep))


def write_csv(jsonl: Path, csv_path: Path) -> None:
    rows = read_jsonl(jsonl)
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))

    def write(f):
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
        f.write(buf.getvalue().encode())

    atomic_write(csv_path, write)


def plot_curves(run_dir: Path) -> Path | None:
    """learning_curve.png: success rate and critic loss against gradient steps."""
    run_dir = Path(run_dir)
    evals = read_jsonl(RunDir(run_dir).eval_file)
    metrics = read_jsonl(RunDir(run_dir).metrics_file)
    if not evals and not metrics:
        return None
    import matplotlib  # (the train extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (the train extra)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    if evals and all(e.get("success") is not None for e in evals):
        axes[0].plot([e["step"] for e in evals], [100 * e["success"] for e in evals], "o-")
        axes[0].set(xlabel="gradient steps", ylabel="success (%)", title="evaluation", ylim=(-2, 102))
    elif evals:  # an environment without a success signal: its return
        axes[0].plot([e["step"] for e in evals], [e["return_mean"] for e in evals], "o-")
        axes[0].set(xlabel="gradient steps", ylabel="mean return", title="evaluation")
    if metrics:
        axes[1].plot([m["step"] for m in metrics], [m["critic_loss"] for m in metrics])
        axes[1].set_yscale("log")
    axes[1].set(xlabel="gradient steps", ylabel="critic loss", title="training")
    fig.suptitle(run_dir.name, fontsize=9)
    fig.tight_layout()
    out = RunDir(run_dir).curve_file
    tmp = run_dir / ".learning_curve.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out)
    return out


def final_score(evals: list[dict]) -> float | None:
    """Appendix B: the mean success of the last three evaluations."""
    last = [e["success"] for e in evals[-3:]]
    if not last or any(s is None for s in last):
        return None  # no evaluation, or an environment that reports no success (see final_return)
    return float(np.mean(last))


def score_standard_error(evals: list[dict]) -> float | None:
    """The standard error of ``final_score`` from its episodes alone: sqrt(sum p(1 - p) / episodes) / 3 over the last
    three evaluations, each a binomial draw of its own policy. A floor on how sure one run's score is: another seed
    adds its own spread on top."""
    last = evals[-3:]
    if not last or any(e.get("success") is None or not e.get("episodes") for e in last):
        return None
    var = sum(e["success"] * (1 - e["success"]) / e["episodes"] for e in last)
    return float(np.sqrt(var)) / len(last)


def final_return(evals: list[dict]) -> float | None:
    """The mean return of the last three evaluations (the score where an environment reports no success)."""
    return float(np.mean([e["return_mean"] for e in evals[-3:]])) if evals else None


__all__ = ["final_return", "final_score", "plot_curves", "read_jsonl", "score_standard_error"]
