"""Loading OGBench singletask datasets through OGBench itself (its relabelling gives rewards and masks)."""

from __future__ import annotations

import json
import os
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from lac.core.errors import UserError
from lac.core.evaluate import fix_env, quiet_env_construction
from lac.data import cache
from lac.data.dataset import OfflineDataset
from lac.data.generate import generate, provenance_path, unavailable_message
from lac.data.names import DatasetName, dataset_files, parse, shard_files
from lac.runtime.integrity import sha256_file


class DatasetError(UserError, RuntimeError):
    """A dataset that cannot be used: missing, corrupt, truncated, or not matching its environment."""


REQUIRED_KEYS = ("observations", "actions", "terminals", "qpos")


# what a damaged zip or .npy header can raise: zipfile (BadZipFile; NotImplementedError for a garbled version,
# compression method or flag; RuntimeError for a flag that reads "encrypted"), zlib mid-stream, numpy's
# header parser (ValueError, SyntaxError, tokenize.TokenError), a short read (EOFError, OSError)
_READ_ERRORS = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    zlib.error,
    NotImplementedError,
    RuntimeError,
    EOFError,
    ValueError,
    SyntaxError,
    tokenize.TokenError,
    OSError,
    KeyError,
)


def _corrupt(path: Path, e: BaseException) -> DatasetError:
    return DatasetError(
        f"{path} is corrupt or truncated ({type(e).__name__}: {e}). Delete it and regenerate it "
        f"(lac data generate ...) or copy it again."
    )


def npz_shape(path: Path) -> tuple[int, int, int]:
    """``(rows, obs_dim, act_dim)`` of an OGBench ``.npz`` from its arrays' headers, without decompressing them."""
    try:
        dims = []
        with zipfile.ZipFile(path) as z:
            for key in ("observations", "actions"):
                with z.open(f"{key}.npy") as f:
                    version = np.lib.format.read_magic(f)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    dims.append(read(f)[0])
        (n, obs_dim), (_, act_dim) = dims
    except _READ_ERRORS as e:
        raise _corrupt(path, e) from e
    return int(n), int(obs_dim), int(act_dim)


def check_file(path: Path) -> dict[str, tuple]:
    """Open an ``.npz`` without pickle and read every array once; return ``{key: shape}`` or raise DatasetError."""
    try:
        with np.load(path, allow_pickle=False) as f:
            shapes = {}
            for k in f.files:
                shapes[k] = f[k].shape  # forces a read: catches truncation and CRC errors
    except _READ_ERRORS as e:
        raise _corrupt(path, e) from e
    missing = [k for k in REQUIRED_KEYS if k not in shapes]
    if missing:
        raise DatasetError(f"{path} is not an OGBench dataset: missing arrays {missing} (has {sorted(shapes)})")
    n = shapes["observations"][0]
    bad = {k: s for k, s in shapes.items() if len(s) == 0 or s[0] != n}
    if bad:
        raise DatasetError(f"{path}: arrays disagree on length (observations has {n} rows; {bad})")
    return shapes


def verify_digests(train_path: Path, val_path: Path) -> str:
    """Check generated files against the sha256 digests their provenance recorded.

    Returns ``"verified"``, or ``"no provenance"`` for files without one (official OGBench files;
    their zip CRCs are still checked by `check_file`). A mismatch is a DatasetError.
    """
    prov_path = provenance_path(train_path)
    if not prov_path.exists():
        return "no provenance"
    try:
        prov = json.loads(prov_path.read_text())
        recorded = {name: rec["sha256"] for name, rec in prov["files"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise DatasetError(
            f"{prov_path} is corrupted ({type(e).__name__}: {e}); regenerate the dataset "
            f"(lac data generate ... --overwrite) or delete the provenance file if the data "
            f"files are official OGBench ones"
        ) from e
    for path in (train_path, val_path):
        if path.name not in recorded:
            raise DatasetError(
                f"{prov_path} records no digest for {path.name}; regenerate the dataset "
                f"(lac data generate ... --overwrite)"
            )
        actual = sha256_file(path)
        if actual != recorded[path.name]:
            raise DatasetError(
                f"{path} failed its integrity check: sha256 {actual[:12]}... does not match "
                f"{recorded[path.name][:12]}... recorded in {prov_path.name} when it was generated. "
                f"The file is corrupted or was replaced: regenerate it (lac data generate "
                f"... --overwrite) or copy it again"
            )
    return "verified"


def dataset_record(env: str, dataset: str | None = None, data_dir=None) -> dict:
    """The training data's sha256 and provenance as its data directory records them (a run's metadata, a zoo
    card): OGBench's generation can differ across machines, so a result says which file it came from."""
    if dataset is not None:
        return {"dataset_sha256": None, "dataset_provenance": f"the user's own data: {dataset}"}
    train, _ = dataset_files(parse(env), data_dir)
    prov_path = provenance_path(train)
    if prov_path.exists():
        prov = json.loads(prov_path.read_text())
        keep = ("generated_by", "ogbench_version", "mujoco_version", "seed", "recipe", "created")
        return {
            "dataset_sha256": prov["files"][train.name]["sha256"],
            "dataset_provenance": {k: prov.get(k) for k in keep},
        }
    return {"dataset_sha256": None, "dataset_provenance": "official OGBench file (no provenance file)"}


def ensure_files(
    name: DatasetName, data_dir=None, generate_missing: bool = False, **gen_kwargs
) -> list[tuple[Path, Path]]:
    """Every ``(train, val)`` file pair of a dataset (one, or a release's shards), generating them if allowed and
    possible; else a clear error that names what is missing."""
    pairs = shard_files(name, data_dir)
    missing = [p for pair in pairs for p in pair if not p.exists()]
    if not missing:
        return pairs
    if not name.generatable:
        raise DatasetError(unavailable_message(name, data_dir))
    if generate_missing:
        generate(name, data_dir, **gen_kwargs)
        return pairs
    if name.sharded:
        shown = ", ".join(p.name for p in missing[:4]) + (f" and {len(missing) - 4} more" if len(missing) > 4 else "")
        raise DatasetError(
            f"dataset {name.base} is a release of {name.num_shards} shards in {pairs[0][0].parent}/ and {len(missing)} "
            f"of its {2 * len(pairs)} files are missing ({shown}). Copy OGBench's shards there, or generate them with "
            f"OGBench's oracles (each shard is a 1M-transition dataset): lac data generate {name.base} "
            f"--dir {pairs[0][0].parent.parent}"
        )
    train, val = pairs[0]
    have = (
        "only " + (train.name if train.exists() else val.name) if (train.exists() or val.exists()) else "neither file"
    )
    raise DatasetError(
        f"dataset {name.base} is not in {train.parent} ({have} of {train.name}, {val.name}). "
        f"Generate it with OGBench's oracles: lac data generate {name.base} --dir {train.parent}"
    )


def load_singletask(
    dataset: str | DatasetName,
    data_dir=None,
    *,
    generate_missing: bool = False,
    make_env: bool = True,
    with_val: bool = True,
    progress: bool = False,
    **gen_kwargs,
):
    """Load a singletask dataset (a name, or its parsed `DatasetName`): ``(env, train, val)`` with OGBench's
    rewards and masks.

    ``env`` is the singletask evaluation env (None when ``make_env`` is False); ``val`` is None unless
    ``with_val`` (a sharded release's validation split is its first shard's). The training arrays are the
    memory-mapped cache beside the data (`lac.data.cache`): the first load, or one after a source changed,
    goes through OGBench file by file and builds it. Where the cache cannot be written (a read-only data
    directory) a single-file dataset trains from memory, as before the cache; a sharded one needs it.
    """
    name = dataset if isinstance(dataset, DatasetName) else parse(dataset)  # parsed once, by the caller or here
    if not name.singletask:
        raise DatasetError(
            f"{dataset if isinstance(dataset, str) else name.base!r} is a goal-conditioned data name; training "
            f"needs a singletask name such as {name.singletask_name!r}"
        )
    pairs = ensure_files(name, data_dir, generate_missing, **gen_kwargs)
    sources = [train for train, _ in pairs]
    cdir = cache.cache_dir(sources[0].parent, name.singletask_name)
    hit = cache.read(cdir, sources)
    env = _make_singletask_env(name) if (make_env or with_val or hit is None) else None
    if hit is not None:  # the sources are the ones the cache was verified and built from
        train_ds = hit[0]
    else:

        def load(train_path: Path) -> OfflineDataset:
            return _load_file(name, env, train_path, pairs[sources.index(train_path)][1], split="train")

        extra = {"singletask": name.singletask_name, "env_id": name.env_id}
        try:
            train_ds = cache.build(cdir, sources, load, npz_shape, extra, progress=progress)[0]
        except OSError as e:
            if name.sharded:
                raise DatasetError(
                    f"cannot write the cache {cdir} ({e.strerror or e}); a sharded dataset trains from its "
                    f"memory-mapped cache only: make {cdir.parent.parent} writable or copy the shards elsewhere"
                ) from e
            train_ds = load(sources[0])
    if env is not None and (
        train_ds.obs_dim != env.observation_space.shape[0] or train_ds.act_dim != env.action_space.shape[0]
    ):
        raise DatasetError(f"the cache {cdir} does not match env {name.env_id}: delete it to rebuild it")
    val_ds = _load_file(name, env, pairs[0][0], pairs[0][1], split="val") if with_val else None
    if not make_env and env is not None:
        env.close()
        env = None
    return env, train_ds, val_ds


def _load_file(name: DatasetName, env, train_path: Path, val_path: Path, split: str) -> OfflineDataset:
    """One file of a pair through OGBench (digests and zip checked first), relabelled for ``name``'s task exactly
    as ``ogbench.make_env_and_datasets`` relabels it, but reading only that file."""
    import ogbench  # (the train extra)
    from ogbench.relabel_utils import relabel_dataset  # (the train extra)

    verify_digests(train_path, val_path)
    path = train_path if split == "train" else val_path
    check_file(path)
    d = ogbench.load_dataset(str(path), compact_dataset=True, add_info=True)
    relabel_dataset(name.env_id, env, d)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    o, a = d["observations"], d["actions"]
    if o.ndim != 2 or o.shape[1] != obs_dim or a.ndim != 2 or a.shape[1] != act_dim:
        raise DatasetError(
            f"{path} does not match env {name.env_id}: observations {o.shape}, actions {a.shape}; "
            f"the env expects (N, {obs_dim}) and (N, {act_dim}). Was it made for another environment?"
        )
    return OfflineDataset.from_compact(d)


def _make_singletask_env(name: DatasetName):
    import ogbench  # (the train extra)

    with quiet_env_construction():
        env = ogbench.make_env_and_datasets(name.ogbench_singletask_name, env_only=True)
    return fix_env(env)


def dataset_info(dataset: str, data_dir=None) -> dict:
    """Size, transitions, episodes, reward range, success fraction, cache and provenance of a dataset."""
    name = parse(dataset)
    pairs = ensure_files(name, data_dir)
    info: dict = {"dataset": name.base, "files": {}}
    if name.sharded:  # a release of shards: their count and size (each one is checked when the cache is built)
        files = [p for pair in pairs for p in pair]
        info["shards"] = {
            "dir": str(pairs[0][0].parent),
            "count": len(pairs),
            "bytes": sum(p.stat().st_size for p in files),
        }
    else:
        for p in pairs[0]:
            shapes = check_file(p)
            info["files"][str(p)] = {
                "bytes": os.path.getsize(p),
                "rows": int(shapes["observations"][0]),
                "obs_dim": int(shapes["observations"][1]),
                "act_dim": int(shapes["actions"][1]),
            }
    st_name = name if name.singletask else parse(name.singletask_name)
    _, tr, _ = load_singletask(st_name.singletask_name, data_dir, make_env=False, with_val=False, progress=True)
    info["singletask"] = st_name.singletask_name
    info["train"] = tr.stats()
    cdir = cache.cache_dir(pairs[0][0].parent, st_name.singletask_name)
    if (cdir / "manifest.json").exists():
        bad = cache.verify(cdir)
        info["cache"] = {
            "dir": str(cdir),
            "bytes": cache.size_on_disk(cdir),
            "arrays": json.loads((cdir / "manifest.json").read_text())["arrays"],
            "intact": not bad,
            **({"damaged": bad} if bad else {}),
        }
        if bad:  # a digest mismatch: drop the manifest, so the next load rebuilds the cache from the source
            (cdir / "manifest.json").unlink()
    prov = provenance_path(pairs[0][0])
    info["provenance"] = json.loads(prov.read_text()) if prov.exists() else "official OGBench file (no provenance file)"
    return info
