"""Data at scale: the memory-mapped OGBench cache at 1M, 10M and 100M transitions on this machine.

For each size a synthetic dataset with puzzle-3x3's shapes (observations 55, actions 5, episodes of 1001 rows,
rewards in [-9, 0]) is written in the cache format of :mod:`lac.data.cache` (the arrays, their digests and the
manifest) as the cache of a dataset in a scratch data directory: ``puzzle-3x3-play-v0`` for 1M,
``puzzle-3x3-play-10m-v0`` and ``-100m-v0`` (OGBench's sharded releases, 10 and 100 shards) above. The shard files
themselves are empty placeholders that the manifest names (the cache identifies its sources by name, size and
modification time), so the loader takes the synthetic arrays as the release's cache and ``lac train`` runs on them
exactly as on a real release once its cache is built. The 100M cache is about 26 GB on disk; every dataset is
deleted after its row (``--keep`` keeps them). Then, per size:

- **open**: seconds for ``load_singletask`` to validate the cache and map its arrays (a fresh process);
- **memory**: a ``lac train`` run of ``lac-s``, ``--steps 500``, no evaluation, in a fresh process (its
  steps/s over the last 100 steps is the loop's throughput with the data on that footing); its
  ``/proc/<pid>/status`` polled every 20 ms: peak anonymous memory (RssAnon: what the kernel cannot evict) and
  peak file-backed resident memory (RssFile: mapped data pages, evictable), against the same run on a
  1000-transition dataset (the baseline: JAX, MuJoCo and the agent without data);
- **sampler**: ms per batch of 256 (n = 4) of the n-step sampler on the mapped arrays, warm (after reading
  the arrays once; a dataset larger than the free page cache stays partly on disk) and cold (each array's
  pages dropped first with ``posix_fadvise(DONTNEED)``: the first 50 batches).

With ``--real`` it also times a ``lac train`` of ``lac-s`` (500 steps) on the real puzzle-3x3 task-1 dataset in
``$LAC_DATA_DIR`` (or ~/.ogbench/data): the first run (cache built through OGBench) and a second (cache mapped).

    python benchmarks/data_scale.py [--sizes 1M,10M,100M] [--dir /tmp/lac-data-scale] [--real]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

OBS, ACT, EPISODE = 55, 5, 1001
TASK = "singletask-task1-v0"
SIZES = {"1M": 1_000_000, "10M": 10_000_000, "100M": 100_000_000}


def write_synthetic(data_dir: Path, rows: int) -> tuple[str, int]:
    """The cache of a synthetic dataset of ~``rows`` rows in ``data_dir``; returns ``(singletask name, bytes)``."""
    from numpy.lib.format import open_memmap

    from lac.core.atomic import atomic_write_text
    from lac.data import cache
    from lac.data.names import parse, shard_files
    from lac.runtime.integrity import sha256_file

    scale = "-100m" if rows >= 100_000_000 else "-10m" if rows >= 10_000_000 else ""
    name = parse(f"puzzle-3x3-play{scale}-{TASK}")
    pairs = shard_files(name, data_dir)
    for pair in pairs:  # placeholders the manifest names: the loader needs the files to exist, never reads them
        for p in pair:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.touch()
    episodes = max(1, rows // EPISODE)
    n = episodes * EPISODE
    cdir = cache.cache_dir(pairs[0][0].parent, name.singletask_name)
    cdir.mkdir(parents=True, exist_ok=True)
    shapes = {
        "observations": (n, OBS),
        "actions": (n, ACT),
        "rewards": (n,),
        "masks": (n,),
        "valids": (n,),
        "ends": (n,),
    }
    dtypes = {"valids": np.bool_, "ends": np.int64}
    out = {k: open_memmap(cdir / f"{k}.npy", "w+", dtypes.get(k, np.float32), s) for k, s in shapes.items()}
    valid_index = open_memmap(cdir / "valid_index.npy", "w+", np.int64, (episodes * (EPISODE - 1),))
    rng = np.random.default_rng(0)
    chunk = 1000 * EPISODE  # whole episodes per chunk
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        t = np.arange(lo, hi)
        pos = t % EPISODE
        out["observations"][lo:hi] = rng.standard_normal((hi - lo, OBS), np.float32)
        out["actions"][lo:hi] = rng.uniform(-1, 1, (hi - lo, ACT)).astype(np.float32)
        out["rewards"][lo:hi] = -rng.integers(0, 10, hi - lo).astype(np.float32)
        out["masks"][lo:hi] = (rng.random(hi - lo) > 0.001).astype(np.float32)
        valid = pos < EPISODE - 1
        out["valids"][lo:hi] = valid
        out["ends"][lo:hi] = np.where(valid, t - pos + EPISODE - 2, -1)
        valid_index[lo - lo // EPISODE : hi - hi // EPISODE] = t[valid]
        print(f"\r  writing {hi / n:6.1%}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    for a in [*out.values(), valid_index]:
        a.flush()
    del out, valid_index
    from lac.data.dataset import OfflineDataset

    stats = OfflineDataset(**{k: np.load(cdir / f"{k}.npy", mmap_mode="r") for k in cache.ARRAYS}).stats()
    records = {}
    for k in cache.ARRAYS:
        a = np.load(cdir / f"{k}.npy", mmap_mode="r")
        records[k] = {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": sha256_file(cdir / f"{k}.npy")}
    manifest = {
        "version": cache.CACHE_VERSION,
        "source": cache.source_key([train for train, _ in pairs]),
        "arrays": records,
        "stats": stats,
        "synthetic": "benchmarks/data_scale.py",
    }
    atomic_write_text(cdir / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return name.singletask_name, cache.size_on_disk(cdir)


def watch(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; poll its /proc status every 20 ms; peak RssAnon and RssFile in MiB, and wall seconds."""
    t0 = time.time()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peak = {"RssAnon": 0, "RssFile": 0}
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True)
    reader.start()
    while proc.poll() is None:
        try:
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                key = line.split(":")[0]
                if key in peak:
                    peak[key] = max(peak[key], int(line.split()[1]))
        except OSError:
            pass
        time.sleep(0.02)
    reader.join()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{''.join(out)[-3000:]}")
    return {"anon_mib": peak["RssAnon"] / 1024, "file_mib": peak["RssFile"] / 1024, "seconds": time.time() - t0}


def train_cmd(name: str, data_dir: Path, run_dir: Path) -> list[str]:
    return [
        sys.executable, "-m", "lac.cli", "train", "--preset", "lac-s", "--env", name, "--data-dir", str(data_dir),
        "--steps", "500", "--eval-episodes", "0", "--checkpoint-every", "500", "--log-every", "100",
        "--no-progress", "--run-dir", str(run_dir),
    ]  # fmt: skip


def open_seconds(name: str, data_dir: Path) -> float:
    code = (
        "import time; from lac.data.loading import load_singletask; t = time.perf_counter(); "
        f"_, ds, _ = load_singletask({name!r}, {str(data_dir)!r}, make_env=False, with_val=False); "
        "print(time.perf_counter() - t, type(ds.observations).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "memmap", out
    return float(out[0])


def sampler_ms(name: str, data_dir: Path, cold: bool, batches: int) -> float:
    """ms per batch of the n-step sampler on the mapped arrays, in a fresh process."""
    code = (
        "import os, time, numpy as np, sys\n"
        "from lac.data.dataset import NStepSampler\n"
        "from lac.data.loading import load_singletask\n"
        f"_, ds, _ = load_singletask({name!r}, {str(data_dir)!r}, make_env=False, with_val=False)\n"
        "files = [getattr(ds, k).filename for k in ('observations', 'actions', 'rewards', 'masks', 'valids', 'ends', "
        "'valid_index')]\n"
        f"if {cold}:\n"
        "    for f in files:\n"
        "        fd = os.open(f, os.O_RDONLY)\n"
        "        os.fsync(fd); os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED); os.close(fd)\n"
        "else:\n"
        "    for f in files:\n"
        "        with open(f, 'rb') as fh:\n"
        "            while fh.read(1 << 24): pass\n"
        "s = NStepSampler(ds, 4, 0.99, 256, seed=0)\n"
        f"if not {cold}:\n"
        "    for _ in range(50): s.sample()\n"
        "t = time.perf_counter()\n"
        f"for _ in range({batches}): s.sample()\n"
        f"print(1000 * (time.perf_counter() - t) / {batches})\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return float(out.split()[-1])


def measure(label: str, rows: int, bytes_: int, name: str, data_dir: Path, base: dict | None, env: dict) -> dict:
    r = {"label": label, "rows": rows, "gib": bytes_ / 2**30, "open_s": open_seconds(name, data_dir)}
    r.update(watch(train_cmd(name, data_dir, data_dir / "run"), env))
    logged = [json.loads(line) for line in (data_dir / "run" / "metrics.jsonl").read_text().splitlines()]
    r["steps_per_s"] = logged[-1]["steps_per_sec"]  # the last 100 steps: sampling and updates, no compilation
    r["warm_ms"] = sampler_ms(name, data_dir, cold=False, batches=500)
    r["cold_ms"] = sampler_ms(name, data_dir, cold=True, batches=50)
    if base is not None:
        r["anon_over_base_mib"] = r["anon_mib"] - base["anon_mib"]
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1M,10M,100M")
    ap.add_argument("--dir", default="/tmp/lac-data-scale")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--real", action="store_true", help="also the real puzzle-3x3 dataset (first and cached run)")
    args = ap.parse_args()
    root = Path(args.dir)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    free = shutil.disk_usage(root.parent if not root.exists() else root).free / 2**30
    print(f"scratch {root} ({free:.0f} GiB free); the 100M dataset needs about 26 GiB", file=sys.stderr)
    rows_out = []
    d = root / "base"
    name, b = write_synthetic(d, EPISODE)
    base = measure("1K (baseline)", EPISODE - 1, b, name, d, None, env)
    rows_out.append(base)
    shutil.rmtree(d)
    for label in args.sizes.split(","):
        n = SIZES[label]
        d = root / label
        t = time.time()
        name, b = write_synthetic(d, n)
        print(f"  {label}: {b / 2**30:.2f} GiB written in {time.time() - t:.0f} s", file=sys.stderr)
        rows_out.append(measure(label, n, b, name, d, base, env))
        print(json.dumps(rows_out[-1]), file=sys.stderr)
        if not args.keep:
            shutil.rmtree(d)
    print("| dataset | rows | cache GiB | open s | peak anon MiB | over baseline MiB | peak file-backed MiB "
          "| sampler warm ms | sampler cold ms | train steps/s | run s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows_out:
        over = f"{r['anon_over_base_mib']:+.0f}" if "anon_over_base_mib" in r else "-"
        print(
            f"| {r['label']} | {r['rows']:,} | {r['gib']:.2f} | {r['open_s']:.3f} | {r['anon_mib']:.0f} | {over} "
            f"| {r['file_mib']:.0f} | {r['warm_ms']:.2f} | {r['cold_ms']:.2f} | {r['steps_per_s']:.1f} "
            f"| {r['seconds']:.0f} |"
        )
    if args.real:
        from lac.data.loading import ensure_files
        from lac.data.names import default_data_dir, parse

        name = f"puzzle-3x3-play-{TASK}"
        real_dir = Path(os.environ.get("LAC_DATA_DIR", default_data_dir()))
        scratch = root / "real"
        scratch.mkdir(parents=True, exist_ok=True)
        for p in ensure_files(parse(name), real_dir)[0]:  # a copy, so its first run builds a cache of its own
            shutil.copy2(p, scratch / p.name)
        first = watch(train_cmd(name, scratch, scratch / "run1"), env)
        second = watch(train_cmd(name, scratch, scratch / "run2"), env)
        from lac.data import cache

        cbytes = cache.size_on_disk(cache.cache_dir(scratch, name))
        print(f"\nreal {name}: its training arrays (the cache) {cbytes / 2**20:.0f} MiB")
        print(
            "| run | peak anon MiB | over baseline MiB | limit (baseline + 0.3 x arrays) | peak file-backed MiB | s |"
        )
        print("|---|---|---|---|---|---|")
        limit = base["anon_mib"] + 0.3 * cbytes / 2**20
        for label, r in (("first (builds the cache through OGBench)", first), ("second (maps the cache)", second)):
            print(
                f"| {label} | {r['anon_mib']:.0f} | {r['anon_mib'] - base['anon_mib']:+.0f} | {limit:.0f} "
                f"| {r['file_mib']:.0f} | {r['seconds']:.0f} |"
            )
        shutil.rmtree(scratch)


if __name__ == "__main__":
    main()
