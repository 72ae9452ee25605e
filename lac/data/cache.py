"""The memory-mapped store of an OGBench dataset: exactly the arrays training reads, as uncompressed ``.npy``.

The first load of an OGBench dataset (an official, generated or copied ``.npz``, or a directory of shards such
as ``puzzle-4x4-play-100m-v0/``) goes through OGBench itself, one file at a time, for its singletask relabelling
of rewards and masks, and streams the resulting rows into one set of arrays beside the data:

    <data dir>/.lac-cache/<singletask name>-v<CACHE_VERSION>/{observations,actions,...}.npy + manifest.json

(for a sharded release, inside its directory). Every later load maps them read-only (``np.load(mmap_mode="r")``):
the kernel pages rows in as the sampler touches them and can evict them again, so a run's anonymous memory does
not grow with the dataset. Shards follow each other in index order; ``ends`` and ``valid_index`` hold global row
numbers, and as every shard ends with a final state that is not a transition, no n-step window crosses a shard.

Robustness: the build writes into ``<cache>.partial/`` and records after each source file how far it got, so a
build that is killed resumes at the next file; the manifest (array shapes, dtypes, sha256 digests, the sources'
sizes and modification times, the dataset's statistics) is written last and the directory is renamed into place.
A changed source (``lac data generate --overwrite``, a copied file), a new cache version, or an array that does not
match its manifest makes it a miss and the cache is rebuilt. One process builds a cache at a time (a lock file).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import mmap
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lac.core.atomic import atomic_write_text
from lac.data.dataset import OfflineDataset
from lac.runtime.integrity import sha256_file

CACHE_VERSION = 2  # 2: sources listed (shards), stats in the manifest, built by streaming
ARRAYS = ("observations", "actions", "rewards", "masks", "valids", "ends", "valid_index")
_ROW_ARRAYS = ARRAYS[:-1]  # one row per dataset row; valid_index is derived at the end


def cache_dir(data_dir: Path, singletask_name: str) -> Path:
    """Where the cache of a dataset whose files live in ``data_dir`` goes."""
    return Path(data_dir) / ".lac-cache" / f"{singletask_name}-v{CACHE_VERSION}"


def source_key(paths: Sequence[Path]) -> list[dict]:
    """What identifies the source files the cache was built from (each one's name, size and modification time)."""
    out = []
    for p in paths:
        st = Path(p).stat()
        out.append({"name": Path(p).name, "bytes": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)})
    return out


def open_arrays(cdir: Path) -> tuple[OfflineDataset, dict]:
    """Map a cache's arrays read-only, checked against its manifest; raise OSError/ValueError/KeyError if damaged.

    The mappings are advised random access (``MADV_RANDOM``): the sampler reads scattered rows, and the kernel's
    default readahead of 128 KiB around each fault made a cold batch 45x slower here (benchmarks/data_scale.py).
    """
    manifest = json.loads((Path(cdir) / "manifest.json").read_text())
    if manifest.get("version") != CACHE_VERSION:
        raise ValueError(f"cache version {manifest.get('version')}, expected {CACHE_VERSION}")
    arrays = {}
    for name in ARRAYS:
        a = np.load(Path(cdir) / f"{name}.npy", mmap_mode="r", allow_pickle=False)
        rec = manifest["arrays"][name]
        if list(a.shape) != rec["shape"] or str(a.dtype) != rec["dtype"]:
            raise ValueError(f"{name}.npy is {a.dtype}{list(a.shape)}, its manifest says {rec['dtype']}{rec['shape']}")
        _advise_random(a)
        arrays[name] = a
    return OfflineDataset(**arrays, known_stats=manifest.get("stats")), manifest


def _advise_random(a: np.ndarray) -> None:
    m = getattr(a, "_mmap", None)  # numpy's mapping of a memmap; without it (or madvise) nothing is lost but speed
    if m is not None and hasattr(mmap, "MADV_RANDOM"):
        with contextlib.suppress(OSError, ValueError):
            m.madvise(mmap.MADV_RANDOM)


def read(cdir: Path, sources: Sequence[Path]) -> tuple[OfflineDataset, dict] | None:
    """The cached dataset, memory-mapped, with its manifest; None when there is no valid cache for these sources."""
    try:
        ds, manifest = open_arrays(cdir)
        if manifest.get("source") != source_key(sources):
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return ds, manifest


_DTYPES = {"observations": np.float32, "actions": np.float32, "rewards": np.float32, "masks": np.float32}
_DTYPES.update({"valids": np.bool_, "ends": np.int64, "valid_index": np.int64})


def build(
    cdir: Path,
    sources: Sequence[Path],
    load: Callable[[Path], OfflineDataset],
    shape: Callable[[Path], tuple[int, int, int]],
    extra: dict,
    progress: bool = False,
) -> tuple[OfflineDataset, dict]:
    """Build (or finish building) the cache of ``sources`` in order, each loaded by ``load``; return it mapped.

    ``shape(source)`` is ``(rows, obs_dim, act_dim)`` without loading it (the arrays are allocated first).
    Holds a lock for the whole build; a process that waited for another's build returns that one's cache.
    """
    cdir = Path(cdir)
    cdir.parent.mkdir(parents=True, exist_ok=True)
    with open(cdir.parent / f".{cdir.name}.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another process that is building the cache {cdir}", file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        hit = read(cdir, sources)
        if hit is not None:
            return hit
        _build_locked(cdir, list(sources), load, shape, extra, progress)
        hit = read(cdir, sources)
        if hit is None:  # pragma: no cover - only a source changing under the build gets here
            raise OSError(f"the cache {cdir} did not validate after it was built (did a source file change?)")
        return hit


def _build_locked(cdir: Path, sources: list[Path], load, shape, extra: dict, progress: bool) -> None:
    partial = cdir.with_name(cdir.name + ".partial")
    key = source_key(sources)
    shapes = [shape(p) for p in sources]
    total = sum(n for n, _, _ in shapes)
    obs_dim, act_dim = shapes[0][1], shapes[0][2]
    if any((o, a) != (obs_dim, act_dim) for _, o, a in shapes):
        raise ValueError(f"the shards disagree on observation/action sizes: {sorted({s[1:] for s in shapes})}")
    state_path = partial / "progress.json"
    state = None
    with contextlib.suppress(OSError, ValueError):
        state = json.loads(state_path.read_text())
    if state is None or state.get("source") != key or state.get("version") != CACHE_VERSION:
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        state = {"version": CACHE_VERSION, "source": key, "done": 0, "valid_counts": []}
        mode = "w+"
    else:
        mode = "r+"
    width = {"observations": (obs_dim,), "actions": (act_dim,)}
    out = {
        k: np.lib.format.open_memmap(
            partial / f"{k}.npy", mode=mode, dtype=_DTYPES[k], shape=(total, *width.get(k, ()))
        )
        for k in _ROW_ARRAYS
    }
    offsets = np.concatenate([[0], np.cumsum([n for n, _, _ in shapes])])
    bar = None
    if progress and len(sources) > 1:
        from tqdm import tqdm  # (the train extra)

        bar = tqdm(total=len(sources), initial=state["done"], desc=f"cache {cdir.name}", unit="shard")
    for i in range(state["done"], len(sources)):
        part = load(sources[i])
        lo, hi = int(offsets[i]), int(offsets[i + 1])
        if part.observations.shape != (hi - lo, obs_dim):
            raise ValueError(f"{sources[i]}: {part.observations.shape[0]} rows loaded, its header says {hi - lo}")
        for k in ("observations", "actions", "rewards", "masks", "valids"):
            out[k][lo:hi] = getattr(part, k)
        out["ends"][lo:hi] = np.where(part.ends >= 0, part.ends + lo, -1)
        for a in out.values():
            a.flush()
        state["done"] = i + 1
        state["valid_counts"].append(len(part.valid_index))
        atomic_write_text(state_path, json.dumps(state) + "\n")
        del part
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    vi = np.lib.format.open_memmap(
        partial / "valid_index.npy", mode="w+", dtype=np.int64, shape=(sum(state["valid_counts"]),)
    )
    at = 0
    for i in range(len(sources)):  # shard by shard, so no full-size temporary is ever held
        lo, hi = int(offsets[i]), int(offsets[i + 1])
        rows = np.flatnonzero(out["valids"][lo:hi]) + lo
        vi[at : at + len(rows)] = rows
        at += len(rows)
    vi.flush()
    del out, vi

    records = {}
    for k in ARRAYS:
        a = np.load(partial / f"{k}.npy", mmap_mode="r", allow_pickle=False)
        records[k] = {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": sha256_file(partial / f"{k}.npy")}
    ds = OfflineDataset(**{k: np.load(partial / f"{k}.npy", mmap_mode="r", allow_pickle=False) for k in ARRAYS})
    manifest = {"version": CACHE_VERSION, "source": key, "arrays": records, "stats": ds.stats(), **extra}
    del ds
    atomic_write_text(partial / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    state_path.unlink()
    shutil.rmtree(cdir, ignore_errors=True)
    partial.rename(cdir)
    stem = cdir.name[: -len(f"-v{CACHE_VERSION}")]
    for old in cdir.parent.glob(f"{stem}-v*"):  # the caches of earlier versions are never read again
        if old.is_dir() and old.name[len(stem) + 2 :].isdigit() and old != cdir:
            shutil.rmtree(old, ignore_errors=True)


def verify(cdir: Path) -> list[str]:
    """The arrays whose sha256 no longer matches the manifest (empty: the cache is intact)."""
    manifest = json.loads((Path(cdir) / "manifest.json").read_text())
    return [n for n, rec in manifest["arrays"].items() if sha256_file(Path(cdir) / f"{n}.npy") != rec["sha256"]]


def size_on_disk(cdir: Path) -> int:
    return sum(p.stat().st_size for p in Path(cdir).glob("*.npy"))
