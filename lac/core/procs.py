"""Child processes that do not outlive the process that started them (Linux)."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
from pathlib import Path


def die_with_parent(parent: int) -> None:
    """Get SIGKILL when the process that started this one dies (Linux): a sweep's driver, the Ray worker
    whose task was cancelled, or the run generating a dataset, so that no orphan works on.

    Set by the child itself (no ``preexec_fn`` in a threaded parent); if the parent died before this
    line, the parent is no longer ``parent`` and the child stops at once.
    """
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:
        os._exit(1)


def source_commit() -> str | None:
    """The commit of the checkout the package runs from (``+dirty`` with uncommitted changes); None outside git."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0 or not head.stdout.strip():
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
