"""The errors a run raises: each is a UserError (the CLI prints its message, no traceback)."""

from __future__ import annotations

from lac.core.errors import UserError


class DivergenceError(UserError):
    """A loss became non-finite; the run stopped and kept its last good checkpoint."""


class RunDirError(UserError):
    """A run directory that is not what the call needs: none where a run is resumed, a run where one starts, a
    missing checkpoint, a change a resume may not make."""


class OnlineError(UserError):
    """Fine-tuning that cannot go on: no environment, a buffer too small for an episode, a replay that differs."""
