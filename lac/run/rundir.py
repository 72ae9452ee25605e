"""A run directory and its layout: the names of its files, of its checkpoints and of its online buffers, and what
is asked of it (is it a run, its planned and last steps, is it finished). Training, fine-tuning, the sweep, its
queue and harvest, the zoo and the reports read and name a run's files through it. Standard library only (no JAX,
no numpy): the queue's scripts read runs through it beside the lanes.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

CHECKPOINT_NAME = re.compile(r"^ckpt_(\d{9})\.msgpack$")
BUFFER_GLOB = "online_*.npz"


def checkpoint_name(step: int) -> str:
    """A checkpoint's file name: ``ckpt_000001000.msgpack`` for step 1000."""
    return f"ckpt_{step:09d}.msgpack"


def step_of(path: str | Path) -> int:
    """The training step a checkpoint file is named for (``ckpt_000001000.msgpack`` -> 1000)."""
    m = CHECKPOINT_NAME.match(Path(path).name)
    if m is None:
        raise ValueError(f"{path} is not named as a checkpoint (ckpt_<9-digit step>.msgpack)")
    return int(m.group(1))


def buffer_name(step: int) -> str:
    """The file name of the online buffer saved with the checkpoint at ``step`` (beside it)."""
    return f"online_{step:09d}.npz"


def list_checkpoints(ckpt_dir: str | Path) -> list[Path]:
    """The checkpoint files in ``ckpt_dir``, oldest first (none when it does not exist)."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    return sorted(p for p in ckpt_dir.iterdir() if CHECKPOINT_NAME.match(p.name))


class RunDir:
    """One run's directory: ``config.json``, ``metadata.json``, ``metrics.jsonl`` (and ``.csv``), ``eval.jsonl``,
    ``summary.json``, ``learning_curve.png`` and ``checkpoints/`` (the checkpoints, and beside each the online
    buffer of a fine-tune)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    @property
    def config_file(self) -> Path:
        return self.path / "config.json"

    @property
    def metadata_file(self) -> Path:
        return self.path / "metadata.json"

    @property
    def metrics_file(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def metrics_csv(self) -> Path:
        return self.path / "metrics.csv"

    @property
    def eval_file(self) -> Path:
        return self.path / "eval.jsonl"

    @property
    def summary_file(self) -> Path:
        return self.path / "summary.json"

    @property
    def curve_file(self) -> Path:
        return self.path / "learning_curve.png"

    @property
    def checkpoints_dir(self) -> Path:
        return self.path / "checkpoints"

    def is_run(self) -> bool:
        """Whether a run lives here (its config is written first, when the run starts)."""
        return self.config_file.exists()

    def read_json(self, path: Path) -> dict | None:
        """One of the run's JSON files, or None where it is missing or cut short."""
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def metadata(self) -> dict:
        """The run's recorded metadata ({} before it has any)."""
        return self.read_json(self.metadata_file) or {}

    def summary(self) -> dict | None:
        return self.read_json(self.summary_file)

    def planned_steps(self) -> int | None:
        """The run's last step as its config plans it: its offline steps, then its online ones."""
        cfg = self.read_json(self.config_file)
        return None if cfg is None else int(cfg["steps"]) + int(cfg.get("online_steps") or 0)

    def finished(self, steps: int | None = None) -> bool:
        """Whether its summary is at ``steps`` (default: its planned last step)."""
        steps = self.planned_steps() if steps is None else steps
        summary = self.summary()
        return steps is not None and summary is not None and summary.get("steps") == steps

    def logged_step(self) -> int:
        """The last step ``metrics.jsonl`` logged (0 before any; a line a kill cut short is passed over), read from
        the file's tail."""
        try:
            with open(self.metrics_file, "rb") as f:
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

    def checkpoint(self, step: int) -> Path:
        return self.checkpoints_dir / checkpoint_name(step)

    def checkpoints(self) -> list[Path]:
        """Its checkpoints, oldest first."""
        return list_checkpoints(self.checkpoints_dir)

    def last_checkpoint_step(self) -> int | None:
        """The step of its newest checkpoint (None without one)."""
        found = self.checkpoints()
        return step_of(found[-1]) if found else None

    def buffer(self, step: int) -> Path:
        """The online buffer saved with the checkpoint at ``step``."""
        return self.checkpoints_dir / buffer_name(step)
