"""The runtime's error for an artifact it cannot serve (raised by ``load``, the backends' checks and the zoo)."""

from __future__ import annotations


class LoadError(ValueError):
    """An artifact that cannot be served: missing, truncated, corrupted, foreign, or of an unknown version."""
