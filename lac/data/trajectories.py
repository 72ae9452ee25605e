"""Users' own data: D4RL-style trajectory arrays -> the compact ``OfflineDataset`` (one float32 copy).

Keys: ``observations [N, obs_dim]``, ``actions [N, act_dim]``, ``rewards [N]``, ``terminals [N]``
(the task ended: no bootstrap after ``r_t``), ``timeouts [N]`` (a time limit or truncation: the
window ends and bootstraps), and optionally ``next_observations [N, obs_dim]``. Sources: an
``.npz`` file (``np.load(..., allow_pickle=False)``), a D4RL-style ``.h5``/``.hdf5`` file (its
top-level datasets, through h5py), or a directory of one ``.npy`` per key, which is memory-mapped
(a dataset larger than RAM trains from the page cache).

Without ``next_observations``, the next state of row t is row t+1 of the same episode, so the last
step of an episode that ends by a time limit has no next state and is dropped (a terminal's next
state is never used).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lac.core.errors import UserError
from lac.data.dataset import OfflineDataset

REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")
OPTIONAL = ("next_observations",)


class TrajectoryDataError(UserError, ValueError):
    """A trajectory file that cannot be trained on; raised before any training step."""


def read_arrays(path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file or a directory of ``<key>.npy`` files (memory-mapped)."""
    path = Path(path)
    if path.is_dir():
        files = {p.stem: p for p in path.glob("*.npy")}
        missing = [k for k in REQUIRED if k not in files]
        if missing:
            raise TrajectoryDataError(
                f"{path} lacks {', '.join(f'{k}.npy' for k in missing)}; a trajectory "
                f"directory holds one .npy per key: {', '.join(REQUIRED)} "
                f"(and optionally next_observations)"
            )
        return {k: np.load(files[k], mmap_mode="r", allow_pickle=False) for k in (*REQUIRED, *OPTIONAL) if k in files}
    if not path.exists():
        raise TrajectoryDataError(f"{path} does not exist")
    if path.suffix in (".h5", ".hdf5"):
        return _read_hdf5(path)
    if path.suffix != ".npz":
        raise TrajectoryDataError(
            f"{path}: a trajectory file is an .npz, an .h5/.hdf5 (D4RL's layout) or a "
            f"directory of .npy files, got {path.suffix or 'no suffix'}"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in REQUIRED if k not in z.files]
            if missing:
                raise TrajectoryDataError(
                    f"{path} lacks the keys {missing}; it has {sorted(z.files)}. A trajectory "
                    f"file needs {', '.join(REQUIRED)} (next_observations optional)"
                )
            return {k: z[k] for k in (*REQUIRED, *OPTIONAL) if k in z.files}
    except TrajectoryDataError:
        raise
    except ValueError as e:  # object arrays need pickle, which is never allowed
        raise TrajectoryDataError(f"{path} cannot be read without pickle ({e}); save plain numeric arrays") from e
    except Exception as e:  # a damaged zip
        raise TrajectoryDataError(f"{path} is not a readable .npz ({type(e).__name__}: {e})") from e


def _read_hdf5(path: Path) -> dict[str, np.ndarray]:
    """The top-level datasets of a D4RL-style HDF5 file (h5py reads numbers only; nothing is unpickled)."""
    try:
        import h5py  # (the minari extra)
    except ImportError as e:
        raise TrajectoryDataError(f"{path}: reading HDF5 needs h5py (pip install h5py, or the minari extra)") from e
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in REQUIRED if k not in f]
            if missing:
                raise TrajectoryDataError(
                    f"{path} lacks the datasets {missing}; it has {sorted(f)}. A trajectory "
                    f"file needs {', '.join(REQUIRED)} (next_observations optional)"
                )
            return {k: np.asarray(f[k]) for k in (*REQUIRED, *OPTIONAL) if k in f}
    except TrajectoryDataError:
        raise
    except Exception as e:  # not HDF5, or damaged
        raise TrajectoryDataError(f"{path} is not a readable HDF5 file ({type(e).__name__}: {e})") from e


def _check(d: dict[str, np.ndarray], source: str) -> None:
    obs, act = d["observations"], d["actions"]
    n = len(obs)
    if obs.ndim != 2:
        raise TrajectoryDataError(
            f"{source}: observations have shape {obs.shape}; flat vectors (N, obs_dim) are "
            f"supported (a Box observation space)"
        )
    if act.ndim != 2:
        raise TrajectoryDataError(
            f"{source}: actions have shape {act.shape}; expected (N, act_dim) (a Box action space)"
        )
    if n == 0:
        raise TrajectoryDataError(f"{source} holds no steps")
    for k in ("actions", "rewards", "terminals", "timeouts", *[k for k in OPTIONAL if k in d]):
        if len(d[k]) != n:
            raise TrajectoryDataError(f"{source}: {k} has {len(d[k])} rows, observations {n}")
    for k in ("rewards", "terminals", "timeouts"):
        if d[k].ndim != 1:
            raise TrajectoryDataError(f"{source}: {k} has shape {d[k].shape}; expected ({n},)")
    if "next_observations" in d and d["next_observations"].shape != obs.shape:
        raise TrajectoryDataError(
            f"{source}: next_observations {d['next_observations'].shape} vs observations {obs.shape}"
        )
    for k in ("observations", "actions", "rewards", *[k for k in OPTIONAL if k in d]):
        bad = first_nonfinite(d[k])
        if bad is not None:
            raise TrajectoryDataError(f"{source}: {k} has a NaN or inf at row {bad}")


def first_nonfinite(a: np.ndarray, chunk: int = 1 << 20) -> int | None:
    """The first row with a non-finite value, in chunks (a memory-mapped array is never loaded whole)."""
    rows = max(1, chunk // max(1, int(np.prod(a.shape[1:]))))
    for i in range(0, len(a), rows):
        block = np.asarray(a[i : i + rows], dtype=np.float64)
        ok = np.isfinite(block).reshape(len(block), -1).all(axis=1)
        if not ok.all():
            return i + int(np.argmin(ok))
    return None


def flat_box(space, what: str, source: str):
    """``space`` if it is a flat Box (a 1-D vector of floats), else a clear error naming ``source``."""
    from gymnasium.spaces import Box  # (deferred: gymnasium's import cost only where an environment is made)

    if not isinstance(space, Box) or len(space.shape) != 1:
        raise TrajectoryDataError(
            f"{source}: the {what} space is {space}; supported is a flat Box (a 1-D vector of floats)"
        )
    return space


def box_dict(space) -> dict:
    """A Box as run metadata records it (float32: what the actor consumes and emits)."""
    return {
        "shape": list(space.shape),
        "dtype": "float32",
        "low": np.asarray(space.low).astype(float).tolist(),
        "high": np.asarray(space.high).astype(float).tolist(),
    }


def check_action_bounds(act, low, high, source: str) -> None:
    """Actions must have the action space's dimension and lie in its Box (a clear error otherwise)."""
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if lo.shape != act.shape[1:]:
        raise TrajectoryDataError(
            f"{source}: actions have {act.shape[1]} dimensions, the environment's action "
            f"space {lo.shape[0] if lo.ndim else lo.shape}"
        )
    rows = max(1, (1 << 20) // max(1, act.shape[1]))
    for i in range(0, len(act), rows):
        block = np.asarray(act[i : i + rows], np.float64)
        out = np.flatnonzero(((block < lo - 1e-6) | (block > hi + 1e-6)).any(axis=1))
        if len(out):
            raise TrajectoryDataError(
                f"{source}: actions lie outside the action space [{lo}, {hi}] (first at row "
                f"{i + out[0]}: {block[out[0]]})"
            )


def from_arrays(
    d: dict[str, np.ndarray], source: str = "<arrays>", action_low=None, action_high=None
) -> OfflineDataset:
    """Validate D4RL-style arrays (and actions against the Box bounds, if given) and build the dataset."""
    _check(d, source)
    act = d["actions"]
    if action_low is not None:
        check_action_bounds(act, action_low, action_high, source)
    term = np.asarray(d["terminals"]) > 0.5
    tout = (np.asarray(d["timeouts"]) > 0.5) & ~term
    n = len(term)
    last = term | tout
    last[-1] = True  # the data's end ends an episode (it bootstraps, like a time limit)
    starts = np.concatenate([[0], np.flatnonzero(last[:-1]) + 1])
    lengths = np.diff(np.append(starts, n))
    if "next_observations" in d:
        # Each episode gets its final state as one extra (non-transition) row.
        rows = n + len(starts)
        obs = np.empty((rows, d["observations"].shape[1]), np.float32)
        dst = np.arange(n) + np.repeat(np.arange(len(starts)), lengths)  # row of step t in the compact layout
        obs[dst] = d["observations"]
        ends = np.flatnonzero(last)
        obs[ends + np.arange(len(ends)) + 1] = np.asarray(d["next_observations"])[ends]
        valids = np.zeros(rows, bool)
        valids[dst] = True
        a = np.zeros((rows, act.shape[1]), np.float32)
        a[dst] = act
        r = np.zeros(rows, np.float32)
        r[dst] = d["rewards"]
        m = np.ones(rows, np.float32)
        m[dst] = ~term
        flags = np.zeros(rows, bool)
        flags[dst[ends]] = True
        return OfflineDataset.from_trajectory_flags(obs, a, r, m, valids, flags)
    # No next observations: a time-limit end (or the data's end) has no next state; it becomes the final
    # state row of its episode, and the step before it is the episode's last transition.
    valids = ~(last & ~term)
    valids[-1] = False
    if not valids.any():
        raise TrajectoryDataError(
            f"{source}: no step has a next state (every episode is one step long and ends "
            f"by a time limit); add next_observations"
        )
    flags = np.zeros(n, bool)
    flags[:-1] = (last[1:] & ~term[1:]) & valids[:-1]  # the step before a dropped end
    flags |= term
    return OfflineDataset.from_trajectory_flags(d["observations"], act, d["rewards"], ~term, valids, flags)


def load(path, action_low=None, action_high=None) -> OfflineDataset:
    """An ``.npz`` trajectory file or a directory of ``.npy`` arrays as an ``OfflineDataset``."""
    return from_arrays(read_arrays(path), str(path), action_low, action_high)
