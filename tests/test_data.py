import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY, TINY_DATASET

from lac.data.generate import GenerationError, generate, provenance_path
from lac.data.loading import DatasetError, check_file, load_singletask
from lac.data.names import UnknownDatasetError, dataset_files, parse
from lac.data.simd import avx512_targets, cpu_tables


def test_generated_dataset_loads_as_singletask_with_ogbench_rewards(tiny_data_dir):
    env, train, val = load_singletask("puzzle-3x3-play-singletask-task2-v0", tiny_data_dir, make_env=True)
    assert env.observation_space.shape == (train.obs_dim,)
    steps = TINY["episode_steps"]
    assert train.size == TINY["episodes"] * (steps - 1)  # the last state of an episode has no next state
    assert val.size == TINY["val_episodes"] * (steps - 1)
    st = train.stats()
    assert st["episodes"] == TINY["episodes"]
    assert -9.0 <= st["reward_min"] <= st["reward_max"] <= 0.0  # (#solved) - 9 on puzzle-3x3
    assert np.all((train.masks == 0) == (train.rewards == 0))  # terminal <=> all 9 buttons solved
    prov = json.loads(provenance_path(dataset_files(parse(TINY_DATASET), tiny_data_dir)[0]).read_text())
    assert prov["recipe"]["noise"] == 0.1 and prov["recipe"]["noise_smoothing"] == 0.5
    assert prov["recipe"]["train_episodes"] == TINY["episodes"] and prov["seed"] == 0
    assert prov["ogbench_version"]


def test_generation_is_deterministic_and_independent_of_workers(tmp_path, tiny_data_dir):
    generate(TINY_DATASET, tmp_path, **{**TINY, "workers": 1}, progress=False)
    a = np.load(dataset_files(parse(TINY_DATASET), tmp_path)[0], allow_pickle=False)
    b = np.load(dataset_files(parse(TINY_DATASET), tiny_data_dir)[0], allow_pickle=False)
    for k in ("observations", "actions", "qpos", "button_states"):
        np.testing.assert_array_equal(a[k], b[k])


def test_avx512_targets_are_numpys_kernels_past_avx2_that_this_cpu_uses():
    numpy2 = ["X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR"]
    assert avx512_targets(numpy2, {"X86_V3": True, "X86_V4": True, "AVX512_ICL": True}) == ["X86_V4", "AVX512_ICL"]
    assert avx512_targets(numpy2, {"X86_V3": True, "X86_V4": False}) == []  # a CPU without AVX-512
    numpy1 = ["SSE41", "AVX2", "FMA3", "AVX512F", "AVX512_SKX"]
    assert avx512_targets(numpy1, dict.fromkeys(numpy1, True)) == ["AVX512F", "AVX512_SKX"]


def test_the_workers_numpy_hold_goes_through_either_feature_variable_and_is_undone(monkeypatch):
    from lac.data.simd import numpy_without

    monkeypatch.delenv("NPY_ENABLE_CPU_FEATURES", raising=False)
    monkeypatch.setenv("NPY_DISABLE_CPU_FEATURES", "AVX512_SPR")
    with numpy_without(["X86_V4", "AVX512_ICL"]):
        assert os.environ["NPY_DISABLE_CPU_FEATURES"] == "AVX512_SPR X86_V4 AVX512_ICL"
    assert os.environ["NPY_DISABLE_CPU_FEATURES"] == "AVX512_SPR" and "NPY_ENABLE_CPU_FEATURES" not in os.environ
    monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES")
    monkeypatch.setenv("NPY_ENABLE_CPU_FEATURES", "X86_V3,X86_V4 AVX512_ICL")  # numpy refuses both variables at once
    with pytest.raises(KeyError), numpy_without(["X86_V4", "AVX512_ICL"]):
        assert os.environ["NPY_ENABLE_CPU_FEATURES"] == "X86_V3" and "NPY_DISABLE_CPU_FEATURES" not in os.environ
        raise KeyError("restored on the way out too")
    assert os.environ["NPY_ENABLE_CPU_FEATURES"] == "X86_V3,X86_V4 AVX512_ICL"
    assert "NPY_DISABLE_CPU_FEATURES" not in os.environ
    with numpy_without([]):  # a CPU without AVX-512: nothing changes
        assert os.environ["NPY_ENABLE_CPU_FEATURES"] == "X86_V3,X86_V4 AVX512_ICL"


def test_generation_writes_the_same_bytes_with_and_without_avx512(tmp_path, tiny_data_dir):
    """A generator whose numpy has no AVX-512 kernels (NPY_DISABLE_CPU_FEATURES set before its import) writes what
    this one wrote, whose numpy may have them: the workers hold numpy at AVX2 either way. On a CPU with AVX-512 the
    oracles' data differs without that hold (puzzle-3x3's tiny dataset did, on an AMD EPYC of family 26)."""
    off = " ".join(avx512_targets(*cpu_tables()))
    call = f"generate({TINY_DATASET!r}, {str(tmp_path)!r}, **{TINY!r}, progress=False)"
    code = f"from lac.data.generate import generate; {call}"
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": off}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, timeout=600)
    for d in (tmp_path, tiny_data_dir):
        prov = json.loads(provenance_path(dataset_files(parse(TINY_DATASET), d)[0]).read_text())
        assert prov["numpy_simd_in_workers"], "the workers' SIMD targets are recorded"
        for targets in prov["numpy_simd_in_workers"]:
            assert not [t for t in targets if t == "X86_V4" or t.startswith("AVX512")], targets
    a = np.load(dataset_files(parse(TINY_DATASET), tmp_path)[0], allow_pickle=False)
    b = np.load(dataset_files(parse(TINY_DATASET), tiny_data_dir)[0], allow_pickle=False)
    for k in ("observations", "actions", "qpos", "button_states"):
        np.testing.assert_array_equal(a[k], b[k])


def test_a_script_without_the_main_guard_gets_an_error_not_a_hang(tmp_path):
    """Spawned workers (after JAX, or on a CPU with AVX-512) run the calling script again: a top-level generate()
    there would wait on its parent's lock for ever; it stops instead, and the parent says what to do."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        "import jax  # spawned workers on any CPU\n"
        "from lac.data.generate import generate\n"
        f"generate({TINY_DATASET!r}, {str(tmp_path / 'data')!r}, episodes=1, val_episodes=1, episode_steps=20,"
        " workers=1, progress=False)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "LAC_GENERATE_NO_WAIT"}  # (that one would not wait either)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode != 0
    assert 'if __name__ == "__main__":' in r.stderr.strip().splitlines()[-1]


def test_generation_resumes_after_kill_9(tmp_path, tiny_data_dir):
    """Kill the generator while it writes shards; the rerun finishes and equals an uninterrupted run."""
    code = (
        f"from lac.data.generate import generate; generate({TINY_DATASET!r}, {str(tmp_path)!r}, "
        f"episodes={TINY['episodes']}, val_episodes={TINY['val_episodes']}, "
        f"episode_steps={TINY['episode_steps']}, workers=1, seed=0, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    deadline = time.time() + 120
    shards = []
    while time.time() < deadline and proc.poll() is None:
        shards = list(tmp_path.glob(".*shards*/episode_*.npz"))
        if shards:
            break
        time.sleep(0.05)
    assert shards, "no shard appeared before the generator finished"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    train, _ = dataset_files(parse(TINY_DATASET), tmp_path)
    assert not train.exists()  # an interrupted run never leaves a dataset file
    generate(TINY_DATASET, tmp_path, **{**TINY, "workers": 1}, progress=False)
    ref = np.load(dataset_files(parse(TINY_DATASET), tiny_data_dir)[0], allow_pickle=False)
    got = np.load(train, allow_pickle=False)
    np.testing.assert_array_equal(ref["observations"], got["observations"])
    assert not list(tmp_path.glob(".*shards*"))  # shards cleaned up after assembly
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_second_generator_waits_for_the_first_and_does_not_generate_again(tmp_path, tiny_data_dir, capfd):
    """Two processes asked for one dataset (two runs of a sweep): the second waits on the first's lock, then
    takes the files the first wrote, generating nothing itself."""
    import fcntl
    import threading

    base = parse(TINY_DATASET).base
    lock = open(tmp_path / f".{base}.generate.lock", "w")  # noqa: SIM115 - held across the threads below
    fcntl.flock(lock, fcntl.LOCK_EX)  # the first generator, busy
    got = {}
    waiter = threading.Thread(
        target=lambda: got.setdefault(
            "paths", generate(TINY_DATASET, tmp_path, **{**TINY, "workers": 1}, progress=False)
        )
    )
    waiter.start()
    deadline = time.time() + 30
    while "waiting for another process" not in capfd.readouterr().err and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    assert waiter.is_alive() and not list(tmp_path.glob(".*shards*"))  # it waits, and generates nothing
    copies = _copy_dataset(tiny_data_dir, tmp_path)  # what the first generator wrote
    before = [p.read_bytes() for p in copies]
    fcntl.flock(lock, fcntl.LOCK_UN)
    waiter.join(timeout=60)
    assert not waiter.is_alive()
    assert tuple(got["paths"]) == tuple(copies)
    assert [p.read_bytes() for p in copies] == before and not list(tmp_path.glob(".*shards*"))
    lock.close()


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signals are Linux's")
def test_generation_workers_die_with_the_generator(tmp_path):
    """A generator killed with SIGKILL (a sweep's run stopped by its driver) leaves no worker generating on."""
    code = (
        f"from lac.data.generate import generate; generate({TINY_DATASET!r}, {str(tmp_path)!r}, "
        f"episodes=20, val_episodes=1, episode_steps=3000, workers=2, seed=0, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.time() + 120
        workers = []
        while time.time() < deadline and len(workers) < 2 and proc.poll() is None:
            workers = _children(proc.pid)
            time.sleep(0.05)
        assert len(workers) >= 2, "the generator's workers did not start"
        time.sleep(1.0)  # the workers are inside their first episodes
        os.kill(proc.pid, signal.SIGKILL)  # the generator alone, not its process group
        proc.wait()
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def test_unknown_dataset_name():
    with pytest.raises(UnknownDatasetError, match="Expected"):
        load_singletask("puzzle-3x3-playy-singletask-v0")


def test_missing_dataset_names_the_command(tmp_path):
    with pytest.raises(DatasetError, match="lac data generate puzzle-4x4-play-v0"):
        load_singletask("puzzle-4x4-play-singletask-v0", tmp_path)


def test_locomotion_dataset_names_files_and_place(tmp_path):
    with pytest.raises(DatasetError) as e:
        load_singletask("antmaze-large-navigate-singletask-task1-v0", tmp_path)
    msg = str(e.value)
    assert str(tmp_path / "antmaze-large-navigate-v0.npz") in msg
    assert str(tmp_path / "antmaze-large-navigate-v0-val.npz") in msg
    with pytest.raises(GenerationError, match="expert"):
        generate("humanoidmaze-medium-navigate-v0", tmp_path)


def _copy_dataset(src, dst):
    for p in dataset_files(parse(TINY_DATASET), src):
        (dst / p.name).write_bytes(p.read_bytes())
    return dataset_files(parse(TINY_DATASET), dst)


def test_truncated_npz_is_a_clear_error(tmp_path, tiny_data_dir):
    train, _ = _copy_dataset(tiny_data_dir, tmp_path)
    data = train.read_bytes()
    train.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="corrupt or truncated"):
        load_singletask("puzzle-3x3-play-singletask-v0", tmp_path)


def test_corrupt_npz_is_a_clear_error(tmp_path, tiny_data_dir):
    train, _ = _copy_dataset(tiny_data_dir, tmp_path)
    clean = train.read_bytes()
    # Flip bytes inside the compressed streams in many patterns: depending on where they land, zipfile raises
    # BadZipFile (a CRC), or zlib raises zlib.error mid-stream ("invalid distance too far back"), which once
    # escaped as itself. Each must be the one clear error.
    for stride in (97, 61, 131, 211, 307, 401, 503, 641):
        for start in (200, 233, 1000):
            data = bytearray(clean)
            for i in range(start, len(data) - 200, stride):
                data[i] ^= 0xFF
            train.write_bytes(bytes(data))
            with pytest.raises(DatasetError, match="corrupt or truncated"):
                check_file(train)
    # and random damage anywhere, headers included (zipfile's NotImplementedError for a garbled version or
    # compression method, numpy's header parser), or a cut: never anything but the one clear error
    rng = np.random.default_rng(7)
    for trial in range(600):
        data = bytearray(clean)
        if trial % 2:
            for i in rng.integers(0, len(data), rng.integers(1, 20)):
                data[i] ^= int(rng.integers(1, 256))
        else:
            data = data[: int(rng.integers(0, len(data)))]
        train.write_bytes(bytes(data))
        try:
            check_file(train)  # a flip in padding or an unread field can leave the file readable
        except DatasetError as e:
            assert "corrupt or truncated" in str(e) or "is not an OGBench dataset" in str(e) or "disagree" in str(e)


def test_pickled_npz_is_refused(tmp_path, tiny_data_dir):
    train, _ = _copy_dataset(tiny_data_dir, tmp_path)
    with np.load(train, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["observations"] = np.array([object()] * len(arrays["observations"]), dtype=object)
    np.savez(train, **arrays)
    with pytest.raises(DatasetError):
        load_singletask("puzzle-3x3-play-singletask-v0", tmp_path)


def test_dataset_for_another_env_is_a_clear_error(tmp_path, tiny_data_dir):
    train, val = _copy_dataset(tiny_data_dir, tmp_path)
    for p in (train, val):
        with np.load(p, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        arrays["observations"] = arrays["observations"][:, :40]
        np.savez(p, **arrays)
    with pytest.raises(DatasetError, match="does not match env"):
        load_singletask("puzzle-3x3-play-singletask-v0", tmp_path)


def test_existing_unwritable_directory_is_a_clear_error():
    # /proc/self exists and accepts no new files, even for root (chmod would not stop root).
    with pytest.raises(GenerationError, match="cannot write to data directory /proc/self"):
        generate(TINY_DATASET, "/proc/self", **TINY)


def test_directory_that_cannot_be_created_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(GenerationError, match="cannot write to data directory"):
        generate(TINY_DATASET, blocker / "sub", **TINY)


def test_data_info_cli(tiny_data_dir):
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "data", "info", TINY_DATASET, "--dir", str(tiny_data_dir)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "transitions" in r.stdout and "reward" in r.stdout and "provenance" in r.stdout


def test_cli_error_is_one_line_without_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lac.cli", "data", "info", "nope-v0"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "unknown dataset" in r.stderr


def test_training_arrays_are_memory_mapped_from_a_cache_and_train_bit_identically(tmp_path, tiny_data_dir):
    """The first load builds the cache and every load maps it read-only; its arrays are OGBench's, bit for bit;
    a run trains bit for bit the same on it as on OGBench's arrays in memory; a replaced source or a damaged
    array rebuilds it."""
    import shutil

    import jax
    import ogbench

    from lac.config import make_config
    from lac.data import cache
    from lac.data.dataset import NStepSampler, OfflineDataset
    from lac.data.loading import dataset_info
    from lac.run.build import Run

    for p in tiny_data_dir.glob("puzzle-3x3-play-v0*"):
        shutil.copy(p, tmp_path / p.name)
    name = "puzzle-3x3-play-singletask-task1-v0"
    source = tmp_path / "puzzle-3x3-play-v0.npz"
    _, mapped, val = load_singletask(name, tmp_path, make_env=False, with_val=False)  # builds the cache
    assert val is None and isinstance(mapped.observations, np.memmap) and not mapped.observations.flags.writeable
    _, train, _ = ogbench.make_env_and_datasets(name, dataset_path=str(source), compact_dataset=True)
    in_memory = OfflineDataset.from_compact(train)  # what training read before the cache
    for k in cache.ARRAYS:
        np.testing.assert_array_equal(getattr(in_memory, k), getattr(mapped, k))

    def states(ds):  # 5 updates from the same seed on a dataset
        cfg = make_config("tiny", env=name, data_dir=str(tmp_path), batch_size=16)
        run = Run.build(cfg, make_env=False)
        sampler = NStepSampler(ds, cfg.n_step, cfg.gamma, cfg.batch_size, seed=0)
        state, update = run.agent.init(0), run.agent.jit_update()
        for _ in range(5):
            state, _ = update(state, sampler.sample())
        return jax.tree_util.tree_leaves(state)

    run = Run.build(make_config("tiny", env=name, data_dir=str(tmp_path)), make_env=False)
    assert isinstance(run.train_data.observations, np.memmap)  # training maps the cache
    assert all(np.array_equal(a, b) for a, b in zip(states(run.train_data), states(in_memory)))

    cdir = cache.cache_dir(tmp_path, name)
    info = dataset_info(name, tmp_path)
    assert info["cache"]["intact"] and info["cache"]["bytes"] > 0
    with open(cdir / "rewards.npy", "r+b") as f:  # damage one array in place: info finds it, the next load rebuilds
        f.seek(-4, 2)
        f.write(b"\x00\x00\x80\x7f")
    assert dataset_info(name, tmp_path)["cache"]["damaged"] == ["rewards"]
    assert dataset_info(name, tmp_path)["cache"]["intact"]  # that load rebuilt it
    _, again, _ = load_singletask(name, tmp_path, make_env=False, with_val=False)
    np.testing.assert_array_equal(again.rewards, in_memory.rewards)
    source.touch()  # a replaced source (its mtime) is never served from the cache
    assert cache.read(cdir, [source]) is None


@pytest.mark.slow
def test_a_sharded_release_loads_as_one_mapped_dataset_and_its_cache_build_resumes(tmp_path, monkeypatch):
    """``<env>-play-10m-v0/`` (shards named, never globbed) loads as the shards one after the other, global row
    numbers, no n-step window across a shard; a build killed after a shard resumes there; missing shards are named."""
    import ogbench

    from lac.data import cache, names
    from lac.data.dataset import NStepSampler, OfflineDataset
    from lac.data.generate import generate
    from lac.data.names import parse, shard_files

    name = parse("puzzle-3x3-play-10m-singletask-task1-v0")
    assert (name.base, name.num_shards, name.env_id) == ("puzzle-3x3-play-10m-v0", 10, "puzzle-3x3-singletask-task1-v0")
    monkeypatch.setitem(names.SHARDS, "10m", 3)  # a release of three shards: each is generated with its own pool
    with pytest.raises(DatasetError, match=r"3 shards .* 6 of its 6 files are missing .*puzzle-3x3-play-v0-000.npz"):
        load_singletask(name.singletask_name, tmp_path, make_env=False, with_val=False)
    generate(name, tmp_path, episodes=1, val_episodes=1, episode_steps=40, workers=2, progress=False)
    pairs = shard_files(name, tmp_path)
    assert all(p.exists() for pair in pairs for p in pair) and pairs[2][0].name == "puzzle-3x3-play-v0-002.npz"
    np.savez(pairs[0][0].parent / "puzzle-3x3-play-v0-stray.npz", observations=np.zeros((5, 55)))  # never read
    parts = []
    for train, _ in pairs:
        _, d, _ = ogbench.make_env_and_datasets(
            name.ogbench_singletask_name, dataset_path=str(train), compact_dataset=True
        )
        parts.append(OfflineDataset.from_compact(d))
    assert not np.array_equal(parts[0].observations, parts[1].observations)  # each shard has its own seed

    calls = []
    real_build = cache._build_locked

    def crash_after_two(cdir, sources, load, shape, extra, progress):
        def counting(p):
            if len(calls) == 2:
                raise KeyboardInterrupt  # killed while building the third shard
            calls.append(p)
            return load(p)

        real_build(cdir, sources, counting, shape, extra, progress)

    cache._build_locked = crash_after_two
    try:
        with pytest.raises(KeyboardInterrupt):
            load_singletask(name.singletask_name, tmp_path, make_env=False, with_val=False)
    finally:
        cache._build_locked = real_build
    cdir = cache.cache_dir(pairs[0][0].parent, name.singletask_name)
    assert not cdir.exists() and len(calls) == 2
    resumed = []
    real_load = OfflineDataset.from_compact
    OfflineDataset.from_compact = classmethod(lambda cls, d: resumed.append(1) or real_load(d))  # count loads
    try:
        _, ds, _ = load_singletask(name.singletask_name, tmp_path, make_env=False, with_val=False)
    finally:
        OfflineDataset.from_compact = real_load
    assert len(resumed) == 1  # the two shards built before the crash were not read again
    assert isinstance(ds.observations, np.memmap)
    from lac.data.loading import dataset_info

    info = dataset_info(name.singletask_name, tmp_path)  # lac data info: the shards and the cache
    assert info["shards"]["count"] == 3 and info["cache"]["intact"] and info["train"] == ds.stats()

    offsets = np.cumsum([0] + [len(p.valids) for p in parts])
    for i, p in enumerate(parts):
        lo, hi = offsets[i], offsets[i + 1]
        np.testing.assert_array_equal(ds.observations[lo:hi], p.observations)
        np.testing.assert_array_equal(ds.rewards[lo:hi], p.rewards)
        np.testing.assert_array_equal(ds.ends[lo:hi], np.where(p.ends >= 0, p.ends + lo, -1))
    np.testing.assert_array_equal(ds.valid_index, np.concatenate([p.valid_index + o for p, o in zip(parts, offsets)]))
    assert ds.stats()["episodes"] == 3
    batch = NStepSampler(ds, 25, 0.99, 4096, seed=0).sample()  # n = 25 with 40-step shards: windows reach the ends
    obs_to_row = {ds.observations[r].tobytes(): r for r in range(len(ds.valids))}
    first = np.array([obs_to_row[o.tobytes()] for o in batch["observations"]])
    nxt = np.array([obs_to_row[o.tobytes()] for o in batch["next_observations"]])
    assert np.array_equal(np.searchsorted(offsets, first, side="right"), np.searchsorted(offsets, nxt, side="right"))
    assert np.all(nxt - first == batch["steps"]) and batch["steps"].max() == 25 and batch["steps"].min() < 25
