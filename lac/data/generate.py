"""Local generation of OGBench manipulation ``play`` datasets with OGBench's own scripted oracles.

The recipe follows OGBench's published one for ``play`` data: the non-Markovian *plan* oracles,
action noise 0.1 with noise smoothing 0.5, the data-collection mode of the goal-conditioned env with
``terminate_at_goal=False``, a new target whenever the oracle finishes one, 1000 train + 100 val
episodes of 1001 steps, and scene's health check (a cube must stay visible unless in the drawer).

Robustness: every episode is written to its own shard file through a temporary name and an atomic
``os.replace``; a rerun skips the shards that exist (resume), and the final ``.npz`` files are
assembled the same way, so no half-written file is ever taken as a dataset. Each episode is seeded
from ``(seed, episode index, attempt)``, so the result depends neither on the number of workers nor on
interruptions, nor on whether the CPU has AVX-512: the workers hold numpy's SIMD kernels at AVX2 (numpy's
AVX-512 kernels round some ufuncs differently, and an oracle's trajectory parts after one such rounding).
One process generates a dataset at a time (a lock file beside it): another that asks for it meanwhile
waits, then uses the files; the workers die with the process that started them.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from lac import __version__
from lac.core.atomic import atomic_savez, atomic_write_text
from lac.core.errors import UserError
from lac.core.procs import die_with_parent
from lac.data.names import DOWNLOAD_URL, DatasetName, parse, shard_files
from lac.data.simd import ENV_LOCK, avx512_targets, cpu_tables, numpy_simd, numpy_without

RECIPE_VERSION = 1
SIMD_HOLD = "numpy at AVX2"  # the workers' numpy kernels (part of the shards' folder name's key)
SHARD_KEYS = ("observations", "actions", "terminals", "qpos", "qvel", "button_states")


@dataclass(frozen=True)
class Recipe:
    """OGBench's ``play`` recipe (the defaults are OGBench's published values)."""

    oracle: str = "plan"
    noise: float = 0.1
    noise_smoothing: float = 0.5
    episode_steps: int = 1001
    train_episodes: int = 1000
    val_episodes: int = 100


# A spawned worker imports the script that started it (as __mp_main__); a script that calls generate() at its top
# level would call it again there, and wait on its parent's lock.
GUARD_HINT = (
    "generate() was called while one of its worker processes was starting: the script that calls it runs again in "
    "each spawned worker (workers are spawned after JAX is imported, and on a CPU with AVX-512, to hold numpy at "
    'AVX2). Put the call under `if __name__ == "__main__":`.'
)


class GenerationError(UserError, RuntimeError):
    """Generation could not run (unwritable directory, dataset not generatable, ...)."""


# --------------------------------------------------------------------------------------------
# One episode (runs inside a worker process)
# --------------------------------------------------------------------------------------------

_WORKER_CACHE: dict = {}


def _make_env_and_oracles(env_name: str, recipe: Recipe):
    import gymnasium  # (deferred: gymnasium's import cost only where an environment is made)
    import ogbench.manipspace  # noqa: F401  (registers the envs)
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle  # (the train extra)
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle  # (the train extra)
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle  # (the train extra)
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle  # (the train extra)

    env = gymnasium.make(
        f"{env_name}-v0",
        terminate_at_goal=False,
        mode="data_collection",
        max_episode_steps=recipe.episode_steps,
    )
    kw = dict(env=env, noise=recipe.noise, noise_smoothing=recipe.noise_smoothing)
    if env_name.startswith("puzzle"):
        oracles = {"button": ButtonPlanOracle(gripper_always_closed=True, **kw)}
    elif env_name == "scene":
        oracles = {
            "cube": CubePlanOracle(**kw),
            "button": ButtonPlanOracle(**kw),
            "drawer": DrawerPlanOracle(**kw),
            "window": WindowPlanOracle(**kw),
        }
    else:
        oracles = {"cube": CubePlanOracle(**kw)}
    return env, oracles


def _stack_probability(env_name: str, rng: np.random.RandomState) -> float:
    """Per-episode probability of stacking cubes, OGBench's values per cube count."""
    ranges = {
        "cube-single": (0.0, 0.0),
        "cube-double": (0.0, 0.25),
        "cube-triple": (0.05, 0.35),
        "cube-quadruple": (0.1, 0.5),
    }
    if env_name in ranges:
        lo, hi = ranges[env_name]
        return float(rng.uniform(lo, hi)) if hi > lo else lo
    return 0.5


def _scene_healthy(qpos: np.ndarray) -> bool:
    """Scene health check: the cube never leaves the table to the right, nor to the left unless in the drawer."""
    xyz = qpos[:, 14:17]
    too_far_right = (xyz[:, 1] >= 0.29).any()
    left_not_in_drawer = ((xyz[:, 1] <= -0.3) & ((xyz[:, 2] < 0.06) | (xyz[:, 2] > 0.08))).any()
    return not (too_far_right or left_not_in_drawer)


def run_episode(env_name: str, recipe: Recipe, seed: int, episode: int) -> dict[str, np.ndarray]:
    """Roll out one oracle episode; deterministic in ``(seed, episode)``."""
    key = (env_name, recipe)
    if key not in _WORKER_CACHE:
        _WORKER_CACHE.clear()
        _WORKER_CACHE[key] = _make_env_and_oracles(env_name, recipe)
    env, oracles = _WORKER_CACHE[key]
    has_buttons = hasattr(env.unwrapped, "_cur_button_states")
    for attempt in range(100):
        episode_seed = int(np.random.SeedSequence([seed, episode, attempt]).generate_state(1)[0])
        # OGBench's oracles draw from numpy's global generator; seed it per episode.
        np.random.seed(episode_seed)
        rng = np.random.RandomState(episode_seed)
        p_stack = _stack_probability(env_name, rng)
        ob, info = env.reset(seed=episode_seed)
        oracle = oracles[info["privileged/target_task"]]
        oracle.reset(ob, info)
        rows: dict[str, list] = {k: [] for k in SHARD_KEYS}
        done = False
        while not done:
            action = np.clip(np.asarray(oracle.select_action(ob, info), dtype=np.float64), -1.0, 1.0)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = bool(terminated or truncated)
            if oracle.done:
                new_ob, new_info = env.unwrapped.set_new_target(p_stack=p_stack)
                oracle = oracles[new_info["privileged/target_task"]]
                oracle.reset(new_ob, new_info)
            rows["observations"].append(ob)
            rows["actions"].append(action)
            rows["terminals"].append(done)
            rows["qpos"].append(info["prev_qpos"])
            rows["qvel"].append(info["prev_qvel"])
            if has_buttons:
                rows["button_states"].append(info["prev_button_states"])
            ob = next_ob
        out = {
            "observations": np.asarray(rows["observations"], dtype=np.float32),
            "actions": np.asarray(rows["actions"], dtype=np.float32),
            "terminals": np.asarray(rows["terminals"], dtype=bool),
            "qpos": np.asarray(rows["qpos"], dtype=np.float32),
            "qvel": np.asarray(rows["qvel"], dtype=np.float32),
        }
        if has_buttons:
            out["button_states"] = np.asarray(rows["button_states"], dtype=np.int64)
        if env_name != "scene" or _scene_healthy(out["qpos"]):
            return out
    raise GenerationError(f"episode {episode}: no healthy scene episode in 100 attempts")


def _shard_ok(path: Path) -> bool:
    try:
        with np.load(path, allow_pickle=False) as f:
            return all(k in f for k in ("observations", "actions", "terminals", "qpos")) and len(f["terminals"]) > 0
    except Exception:
        return False


def _worker(env_name: str, recipe: Recipe, seed: int, episode: int, shard_dir: str) -> list[str]:
    """One episode's shard; returns the numpy SIMD targets this worker dispatches to (the provenance records them)."""
    warnings.filterwarnings("ignore")
    data = run_episode(env_name, recipe, seed, episode)
    atomic_savez(Path(shard_dir) / f"episode_{episode:06d}.npz", data, compressed=False)
    return numpy_simd()


# --------------------------------------------------------------------------------------------
# The whole dataset
# --------------------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def provenance_path(train_path: Path) -> Path:
    return Path(str(train_path).replace(".npz", ".provenance.json"))


def generate(
    dataset: str | DatasetName,
    data_dir: str | os.PathLike | None = None,
    *,
    episodes: int | None = None,
    val_episodes: int | None = None,
    episode_steps: int | None = None,
    workers: int = 2,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Generate (or finish generating) a manipulation ``play`` dataset; return its (first) ``(train, val)`` paths.

    ``episodes`` defaults to OGBench's 1000, ``val_episodes`` to a tenth of ``episodes`` (at least 1). A sharded
    name (``puzzle-3x3-play-10m-v0``) generates each missing shard in turn, shard ``i`` with seed ``seed + i``, so
    an interrupted generation resumes at the shard (and episode) it reached.
    """
    if getattr(mp.current_process(), "_inheriting", False):  # a spawned worker running its parent's script
        raise GenerationError(GUARD_HINT)
    name = parse(dataset) if isinstance(dataset, str) else dataset
    if not name.generatable:
        raise GenerationError(unavailable_message(name, data_dir))
    base = Recipe()
    train_eps = base.train_episodes if episodes is None else int(episodes)
    val_eps = max(1, train_eps // 10) if val_episodes is None else int(val_episodes)
    recipe = Recipe(
        episode_steps=base.episode_steps if episode_steps is None else int(episode_steps),
        train_episodes=train_eps,
        val_episodes=val_eps,
    )
    if train_eps < 1 or recipe.episode_steps < 2:
        raise GenerationError("need at least one episode of at least two steps")
    pairs = shard_files(name, data_dir)
    out_dir = pairs[0][0].parent
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".lac-write-probe.", delete=True):
            pass
    except OSError as e:
        raise GenerationError(
            f"cannot write to data directory {out_dir}: {e.strerror or e}. "
            f"Pass a writable directory with --dir, or set LAC_DATA_DIR."
        ) from e
    # a sharded release is generated as OGBench generates its own: shard i is a complete dataset seeded by i
    for i, (train_path, val_path) in enumerate(pairs):
        if train_path.exists() and val_path.exists() and not overwrite:
            continue
        if name.sharded and progress:
            print(f"shard {i + 1}/{len(pairs)}: {train_path}", file=sys.stderr, flush=True)
        _generate_file(name, recipe, seed + i, workers, progress, train_path, val_path)
    return pairs[0]


def _generate_file(
    name: DatasetName, recipe: Recipe, seed: int, workers: int, progress: bool, train_path: Path, val_path: Path
) -> None:
    """One ``(train, val)`` pair under its lock."""
    out_dir = train_path.parent
    # One process generates a dataset at a time (two runs of a sweep, or two shells, would each generate
    # every episode, and the first to finish would delete the shards under the other): the others wait,
    # then find the files.
    with open(out_dir / f".{train_path.stem}.generate.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if os.environ.get("LAC_GENERATE_NO_WAIT"):  # (the experiment queue's lanes: another cell instead)
                raise GenerationError(
                    f"{train_path.stem} is being generated by another process in {out_dir} (LAC_GENERATE_NO_WAIT: "
                    "not waiting for it)"
                ) from None
            print(
                f"waiting for another process that is generating {train_path.stem} in {out_dir}",
                file=sys.stderr,
                flush=True,
            )
            fcntl.flock(lock, fcntl.LOCK_EX)
            if train_path.exists() and val_path.exists():
                return
        _generate_locked(name, recipe, seed, workers, progress, train_path, val_path)


def _generate_locked(
    name: DatasetName, recipe: Recipe, seed: int, workers: int, progress: bool, train_path: Path, val_path: Path
) -> tuple[Path, Path]:
    out_dir = train_path.parent
    train_eps, val_eps = recipe.train_episodes, recipe.val_episodes
    # Shards live in a directory keyed by the recipe, so a changed recipe never mixes with old shards.
    # (and by the numpy kernels' hold: shards an earlier version wrote with AVX-512 kernels are never mixed in)
    recipe_key = hashlib.sha256(json.dumps([asdict(recipe), seed, RECIPE_VERSION, SIMD_HOLD]).encode()).hexdigest()[:12]
    shard_dir = out_dir / f".{train_path.stem}.shards-{recipe_key}"
    shard_dir.mkdir(exist_ok=True)
    for stray in shard_dir.glob(".*.tmp"):  # left by a killed worker: never a shard
        stray.unlink(missing_ok=True)
    total = train_eps + val_eps
    todo = [e for e in range(total) if not _shard_ok(shard_dir / f"episode_{e:06d}.npz")]

    t0 = time.time()
    simd = (
        _run_workers(name, recipe, seed, workers, shard_dir, todo, total, progress, train_path.stem) if todo else None
    )
    gen_seconds = time.time() - t0

    def assemble(episode_ids: range) -> dict[str, np.ndarray]:
        parts: dict[str, list] = {}
        for e in episode_ids:
            with np.load(shard_dir / f"episode_{e:06d}.npz", allow_pickle=False) as f:
                for k in f.files:
                    parts.setdefault(k, []).append(f[k])
        return {k: np.concatenate(v) for k, v in parts.items()}

    atomic_savez(val_path, assemble(range(train_eps, total)))
    atomic_savez(train_path, assemble(range(train_eps)))
    import ogbench  # (the train extra)

    try:
        import mujoco  # (the train extra)

        mujoco_version = mujoco.__version__
    except Exception:  # pragma: no cover
        mujoco_version = None

    prov = {
        "dataset": name.base,
        **({"shard": train_path.stem} if name.sharded else {}),
        "generated_by": f"lac-rl {__version__}",
        "ogbench_version": getattr(ogbench, "__version__", None) or _dist_version("ogbench"),
        "mujoco_version": mujoco_version,
        "seed": seed,
        "recipe": asdict(recipe),
        "recipe_version": RECIPE_VERSION,
        "collection_env": name.collection_env_id,
        "workers": workers,
        "numpy_version": np.__version__,
        # the SIMD kernels this run's workers used (AVX-512 held off: the same bytes on a CPU with or without it);
        # None where this run found every episode's shard written and started no worker
        "numpy_simd_in_workers": None if simd is None else [list(t) for t in simd],
        "generation_seconds_this_run": round(gen_seconds, 1),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "files": {
            train_path.name: {"sha256": _sha256(train_path), "episodes": train_eps},
            val_path.name: {"sha256": _sha256(val_path), "episodes": val_eps},
        },
    }
    atomic_write_text(provenance_path(train_path), json.dumps(prov, indent=2) + "\n")
    shutil.rmtree(shard_dir, ignore_errors=True)
    return train_path, val_path


def _run_workers(
    name: DatasetName, recipe: Recipe, seed: int, workers: int, shard_dir: Path, todo: list[int], total: int,
    progress: bool, label: str,
) -> list[tuple[str, ...]]:  # fmt: skip
    """The episodes ``todo``, each a shard written by one of ``workers`` processes, with a bar over all ``total``;
    returns the numpy SIMD targets the workers dispatched to (one tuple per distinct set: one where all agree)."""
    bar = None
    if progress:
        from tqdm import tqdm  # (the train extra's)

        bar = tqdm(total=total, initial=total - len(todo), desc=f"generate {label}", unit="ep")
    # fork is cheap and needs no `if __name__ == "__main__"` guard in user scripts; after JAX (multithreaded) has
    # been imported, spawn is the safe choice, and where this process's numpy uses AVX-512 kernels, spawned workers
    # are the only ones that can start without them (numpy reads its CPU-feature variables once, at its import).
    off = avx512_targets(*cpu_tables())
    spawn = bool(off) or "jax" in sys.modules
    ctx = mp.get_context("spawn" if spawn else "fork")
    simd: set[tuple[str, ...]] = set()
    with ENV_LOCK, numpy_without(off):  # (one generation at a time changes the process's environment)
        try:
            with ProcessPoolExecutor(
                max_workers=max(1, workers), mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)
            ) as pool:
                futures = []
                try:
                    futures = [pool.submit(_worker, name.env, recipe, seed, e, str(shard_dir)) for e in todo]
                    for fut in as_completed(futures):
                        simd.add(tuple(fut.result()))
                        if bar is not None:
                            bar.update(1)
                except BrokenProcessPool as e:
                    for f in futures:
                        f.cancel()
                    if spawn and not simd:  # no spawned worker ever finished an episode: most often the missing guard
                        raise GenerationError(
                            f"the generation workers died before their first episode ({e}). If you called "
                            f"generate() from a script: {GUARD_HINT}"
                        ) from e
                    raise
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
        finally:
            if bar is not None:
                bar.close()
    return sorted(simd)


def _dist_version(dist: str) -> str | None:
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def unavailable_message(name: DatasetName, data_dir=None) -> str:
    if name.sharded:
        d = shard_files(name, data_dir)[0][0].parent
        return (
            f"dataset {name.base} cannot be generated here: OGBench collected it with trained expert policies that "
            f"the ogbench package does not ship. On a machine with network, fetch its {name.num_shards} shards "
            f'(wget -r -np -nH --cut-dirs=2 -A "*.npz" {DOWNLOAD_URL}/{name.base}/) and copy them to {d}/'
        )
    train, val = shard_files(name, data_dir)[0]
    return (
        f"dataset {name.base} cannot be generated here: it was collected by OGBench with trained expert "
        f"policies that the ogbench package does not ship. Place OGBench's official files\n"
        f"  {train}\n  {val}\n"
        f"(on a machine with network: python -c \"import ogbench; ogbench.download_datasets(['{name.base}'], "
        f"'{train.parent}')\" and copy them over), or point --dir / LAC_DATA_DIR at a directory that has them."
    )
