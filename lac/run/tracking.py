"""The trackers a run can log to beside its own records (``--log-to tensorboard``, ``wandb`` or both): the
scalars of each metrics.jsonl row and each evaluation's success and return, at the same steps.

TensorBoard's event files are written with the ``tensorboard`` package's own writer and protocol buffers (the
``tensorboard`` extra; no TensorFlow), under ``RUN_DIR/tensorboard``: ``tensorboard --logdir RUN_DIR`` shows them. A
resumed run starts its file with a session-start event at the step after its checkpoint, so TensorBoard drops what
a killed process logged past the checkpoint it resumed from, as the run's JSONL logs are cut back there.

Weights & Biases (the ``wandb`` extra) logs under ``RUN_DIR/wandb``, as one W&B run per training run: its id is kept
in ``RUN_DIR/wandb/run_id``, so a resumed run continues it (W&B itself drops a step at or before the last it holds).
It is online where this machine is logged in to W&B (``WANDB_API_KEY``, or ``wandb login``'s ``~/.netrc`` entry) and
offline otherwise, or where going online fails (``wandb sync RUN_DIR/wandb/offline-run-*`` uploads it later);
``WANDB_MODE`` chooses instead, and ``WANDB_PROJECT`` names the project (default ``lac``).
"""

from __future__ import annotations

import netrc
import os
import secrets
import time
from collections.abc import Callable
from pathlib import Path

from lac.core.atomic import atomic_write_text
from lac.core.errors import UserError


def parse(log_to: str) -> tuple[str, ...]:
    """``"tensorboard"`` (or a comma-separated list; Config.validate checks each name) -> the tracker names."""
    return tuple(dict.fromkeys(n.strip() for n in log_to.split(",") if n.strip()))


class TensorBoard:
    """Scalars as TensorBoard events in ``run_dir/tensorboard``."""

    def __init__(self, run_dir: Path, start: int) -> None:
        try:
            from tensorboard.compat.proto import event_pb2, summary_pb2  # (the tensorboard extra)
            from tensorboard.summary.writer.event_file_writer import EventFileWriter  # (the tensorboard extra)
        except ImportError as e:
            raise UserError(
                "--log-to tensorboard needs the tensorboard package: pip install 'lac-rl[tensorboard]'"
            ) from e
        self._event, self._summary = event_pb2, summary_pb2
        self.logdir = Path(run_dir) / "tensorboard"
        self._writer = EventFileWriter(str(self.logdir))
        start_log = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
        # TensorBoard drops every event at or past a session start's step: the resumed run's next step, so that the
        # logs up to its checkpoint stay and what a killed process logged after it goes
        self._writer.add_event(event_pb2.Event(wall_time=time.time(), step=int(start) + 1, session_log=start_log))

    def scalars(self, step: int, values: dict[str, float], prefix: str) -> None:
        summary = self._summary.Summary(
            value=[self._summary.Summary.Value(tag=f"{prefix}{k}", simple_value=float(v)) for k, v in values.items()]
        )
        self._writer.add_event(self._event.Event(wall_time=time.time(), step=int(step), summary=summary))

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def wandb_logged_in() -> bool:
    """Whether W&B has credentials here: ``WANDB_API_KEY``, or an ``api.wandb.ai`` entry in ``~/.netrc``."""
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (OSError, netrc.NetrcParseError):
        return False


class WandB:
    """Scalars as one W&B run, resumed with the training run, under ``run_dir/wandb``."""

    def __init__(self, run_dir: Path, start: int, config: dict, log: Callable[[str], None] = print) -> None:
        try:
            import wandb  # (the wandb extra)
        except ImportError as e:
            raise UserError("--log-to wandb needs the wandb package: pip install 'lac-rl[wandb]'") from e
        self.dir = Path(run_dir) / "wandb"
        self.dir.mkdir(parents=True, exist_ok=True)
        id_file = self.dir / "run_id"
        if not id_file.exists():  # the W&B run of this training run, kept for its resumes
            atomic_write_text(id_file, secrets.token_hex(4) + "\n")
        self.run_id = id_file.read_text().strip()
        mode = os.environ.get("WANDB_MODE") or ("online" if wandb_logged_in() else "offline")
        kwargs = dict(
            project=os.environ.get("WANDB_PROJECT", "lac"),
            name=Path(run_dir).name,
            id=self.run_id,
            resume="allow",
            dir=str(Path(run_dir)),
            config=config,
        )
        try:
            self._run = wandb.init(mode=mode, **kwargs)
        except Exception as e:  # no network, or W&B refused: the run goes on offline
            if mode == "offline":
                raise
            log(f"note: W&B did not start online ({type(e).__name__}: {e}); logging offline under {self.dir}")
            self._run = wandb.init(mode="offline", **kwargs)
        self.mode = self._run.settings.mode
        log(f"W&B run {self.run_id} ({self.mode}) from step {start + 1}")

    def scalars(self, step: int, values: dict[str, float], prefix: str) -> None:
        self._run.log({f"{prefix}{k}": float(v) for k, v in values.items()}, step=int(step))

    def flush(self) -> None:
        """(W&B writes as it logs.)"""

    def close(self) -> None:
        self._run.finish()


class Trackers:
    """Every tracker a run logs to (none: every call does nothing)."""

    def __init__(
        self, log_to: str, run_dir: Path, start: int, config: dict | None = None, log: Callable[[str], None] = print
    ) -> None:
        names = parse(log_to)
        self._all: list[TensorBoard | WandB] = [TensorBoard(run_dir, start)] if "tensorboard" in names else []
        if "wandb" in names:
            self._all.append(WandB(run_dir, start, config or {}, log))

    def metrics(self, step: int, record: dict) -> None:
        """One metrics.jsonl row (its numbers, under ``train/``)."""
        values = {k: v for k, v in record.items() if k != "step" and isinstance(v, (int, float))}
        for t in self._all:
            t.scalars(step, values, "train/")

    def evaluation(self, step: int, record: dict) -> None:
        """One evaluation: its success (where the environment reports one) and return, under ``eval/``."""
        values = {k: record[k] for k in ("success", "return_mean", "return_std") if record.get(k) is not None}
        for t in self._all:
            t.scalars(step, values, "eval/")
            t.flush()

    def flush(self) -> None:
        """Everything logged so far to disk (at each checkpoint: a resume starts from what it wrote)."""
        for t in self._all:
            t.flush()

    def close(self) -> None:
        """Flush and close every tracker (again: nothing happens)."""
        for t in self._all:
            t.close()
        self._all = []
