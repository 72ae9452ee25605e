"""Checkpoints: flax msgpack (no pickle), written atomically, sealed with a digest, the last few kept.

A checkpoint holds the whole train state plus the sampler's RNG state and the step, so a resumed
run continues bit for bit. The file is a small msgpack envelope ``{format, version, sha256,
payload}`` around the serialised state: the payload's sha256 is checked before anything is
restored, so a corrupted checkpoint is an error naming the file, never a silently different state.
Writes are atomic (temporary file, fsync, rename), so a ``kill -9`` at any moment leaves the
newest complete checkpoint in place; a checkpoint that fails its check is never skipped for an
older one without the user's say (move it aside, or name the older one with ``--checkpoint``).
"""

from __future__ import annotations

import hashlib
import json
import threading
import warnings
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from lac.core.atomic import atomic_write_bytes
from lac.core.errors import UserError
from lac.run.rundir import CHECKPOINT_NAME, checkpoint_name, list_checkpoints, step_of

ENVELOPE_FORMAT, ENVELOPE_VERSION = "lac-checkpoint", 2


class CheckpointError(UserError):
    pass


def checkpoint_path(ckpt_dir: Path, step: int) -> Path:
    """The checkpoint of ``step`` in ``ckpt_dir`` (named as lac.run.rundir names checkpoints)."""
    return Path(ckpt_dir) / checkpoint_name(step)


def save(ckpt_dir: Path, state, step: int, extra: dict, keep: int = 3) -> Path:
    """Write ``state`` and ``extra`` (JSON-able) for ``step``; keep the newest ``keep`` checkpoints."""
    return _write(Path(ckpt_dir), host_copy(state), step, extra, keep)


def host_copy(state):
    """The state's arrays copied to the host: a copy, never a view of a device buffer that a donated update may
    overwrite while a background write still reads it."""
    return jax.tree_util.tree_map(lambda x: np.array(x, copy=True), jax.device_get(state))


class BackgroundSaver:
    """Checkpoints serialised, hashed and written on a thread while training goes on: the state is copied to the
    host on the caller's thread first, one write is in flight at a time (the next save waits for it), and an error
    of a write is raised by the next call. The write itself is `save`'s (atomic, sealed, pruned)."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def save(self, ckpt_dir: Path, state, step: int, extra: dict, keep: int = 3) -> None:
        host = host_copy(state)
        self.wait()

        def run() -> None:
            try:
                _write(Path(ckpt_dir), host, step, extra, keep)
            except BaseException as e:  # raised on the training thread by the next call
                self._error = e

        self._thread = threading.Thread(target=run, name=f"checkpoint-{step}", daemon=False)
        self._thread.start()

    def wait(self) -> None:
        """Block until the write in flight (if any) is on disk; raise its error, if it had one."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            error, self._error = self._error, None
            raise error


def _write(ckpt_dir: Path, host_state, step: int, extra: dict, keep: int) -> Path:
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    payload = {
        "state": serialization.to_state_dict(host_state),
        "extra": json.dumps(extra),
        "step": int(step),
    }
    path = checkpoint_path(ckpt_dir, step)
    atomic_write_bytes(path, seal(serialization.msgpack_serialize(payload)))
    # Prune only checkpoints at or before this step: never the one just written.
    upto = [p for p in list_checkpoints(ckpt_dir) if step_of(p) <= step]
    for old in upto[:-keep]:
        old.unlink(missing_ok=True)
    return path


def seal(payload: bytes) -> bytes:
    """The envelope: the payload and its sha256."""
    return serialization.msgpack_serialize(
        {
            "format": ENVELOPE_FORMAT,
            "version": ENVELOPE_VERSION,
            "sha256": hashlib.sha256(payload).hexdigest(),
            "payload": payload,
        }
    )


def _unseal(path: Path, data: bytes) -> bytes:
    """The verified payload bytes of a checkpoint file (format-1 files, without an envelope, with a warning)."""
    try:
        outer = serialization.msgpack_restore(data)
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {path} cannot be read ({type(e).__name__}: {e}); it is truncated or "
            f"corrupted. {_older_hint(path)}"
        ) from e
    if isinstance(outer, dict) and outer.get("format") == ENVELOPE_FORMAT:
        if outer.get("version") != ENVELOPE_VERSION or set(outer) != {"format", "version", "sha256", "payload"}:
            raise CheckpointError(
                f"checkpoint {path} has an unknown envelope (version {outer.get('version')!r}, "
                f"fields {sorted(outer)}): corrupted, or written by a newer lac-rl. "
                f"{_older_hint(path)}"
            )
        payload, recorded = outer.get("payload"), outer.get("sha256")
        if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != recorded:
            raise CheckpointError(
                f"checkpoint {path} failed its integrity check (sha256 of its content does not "
                f"match the recorded digest): the file is corrupted. {_older_hint(path)}"
            )
        return payload
    if isinstance(outer, dict) and {"state", "extra", "step"} <= set(outer) and "format" not in outer:
        warnings.warn(
            f"checkpoint {path} was written before checkpoints carried a digest; it cannot be checked for corruption",
            RuntimeWarning,
            stacklevel=3,
        )
        return data
    raise CheckpointError(
        f"checkpoint {path} is not a LAC checkpoint (or its header is corrupted). {_older_hint(path)}"
    )


def _older_hint(path: Path) -> str:
    older = (
        [p for p in list_checkpoints(Path(path).parent) if step_of(p) < step_of(path)]
        if CHECKPOINT_NAME.match(Path(path).name)
        else []
    )
    if older:
        return (
            f"Move it aside to resume from the previous checkpoint {older[-1].name}, or name that one with "
            f"--checkpoint {older[-1]}."
        )
    return "No older checkpoint is left in its directory; the run has to start again."


_ADDED_FIELDS = ("rng", "value_params", "value_opt")


def load(path: Path, template):
    """Restore ``(state, extra, step)`` from a checkpoint file into the structure of ``template``."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror or e})") from e
    body = _unseal(path, data)
    try:
        payload = serialization.msgpack_restore(body)
        saved = payload["state"]
        # Checkpoints from before the actor families lack the families' fields: the template's
        # (its rng and empty value head) are what such a deterministic run had implicitly.
        for key, value in serialization.to_state_dict(template).items():
            if key in _ADDED_FIELDS and key not in saved:
                saved[key] = value
        state = serialization.from_state_dict(template, saved)
        extra = json.loads(payload["extra"])
        step = int(payload["step"])
    except Exception as e:  # msgpack raises several types on truncated or foreign bytes
        raise CheckpointError(
            f"checkpoint {path} cannot be restored ({type(e).__name__}: {e}). {_older_hint(path)}"
        ) from e
    # Shapes must match the template exactly (from_state_dict does not check them).
    for a, b in zip(jax.tree_util.tree_leaves(template), jax.tree_util.tree_leaves(state)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(
                f"checkpoint {path} does not match this configuration "
                f"(a parameter has shape {np.shape(b)}, expected {np.shape(a)})"
            )
    return state, extra, step


def latest(ckpt_dir: Path, template):
    """The newest checkpoint, as ``(state, extra, step, path)``; None if there are none.

    Writes are atomic, so the newest file is complete unless it was damaged afterwards: a newest
    checkpoint that fails to load or to verify is an error naming it (and the older one to use),
    never a silent fallback to older weights.
    """
    found = list_checkpoints(ckpt_dir)
    if not found:
        return None
    return (*load(found[-1], template), found[-1])


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
