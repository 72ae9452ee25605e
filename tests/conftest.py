import atexit
import fcntl
import json
import os
import shutil
import tempfile
import warnings

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (videos): chosen when MuJoCo is first imported
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# One persistent XLA compilation cache for the session, inherited by the sweeps' run processes and Ray's
# workers: the many tiny runs compile the same update functions, and each compiles once. The cache holds
# only compiled programs (no results), so every test computes what it asserts.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="lac-tests-xla-")
    atexit.register(shutil.rmtree, _cache, True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# Compiled C actors (lac.load("policy.c")) go to a cache of the session's own, not the user's.
if "LAC_NATIVE_CACHE" not in os.environ:
    _native = tempfile.mkdtemp(prefix="lac-tests-native-")
    atexit.register(shutil.rmtree, _native, True)
    os.environ["LAC_NATIVE_CACHE"] = _native
warnings.filterwarnings("ignore")

# The fast tier: `pytest -m "not slow"` runs the unit tests (the maths, the plumbing on synthetic data), a couple
# of minutes on 2 cores. A test is slow when it generates OGBench data, trains, exports or runs episodes: every
# such test takes the session's tiny dataset (tiny_data_dir, directly or through the runs built on it) or is marked
# @pytest.mark.slow (or its module's pytestmark). CI runs every tier.
SLOW_FIXTURES = {"tiny_data_dir"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


TINY_DATASET = "puzzle-3x3-play-v0"
TINY = dict(episodes=3, val_episodes=1, episode_steps=120, workers=2, seed=0)


def config_from_command(cmd: str):
    """The Config a printed ``lac train ...`` command asks for, parsed as the CLI parses it."""
    import shlex

    from lac.cli.main import build_parser, config_from_args

    return config_from_args(build_parser().parse_args(shlex.split(cmd)[1:]))


def _encode(value):
    if isinstance(value, os.PathLike):
        return {"__path__": os.fspath(value)}
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    return value


def _decode(value):
    from pathlib import Path

    if isinstance(value, dict):
        return Path(value["__path__"]) if set(value) == {"__path__"} else {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def built_once(tmp_path_factory, name, build):
    """A session fixture's value built once for the whole test session, not once per xdist worker: the first
    worker to ask builds it (``build(directory)``, in a directory of the session's) under a lock, the others wait
    for it and read its record (JSON; paths come back as Paths, tuples as lists, on every worker alike). Tests
    only read what such a fixture built."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the workers' common directory
    record = base / f"shared-{name}.json"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if this worker dies
        if not record.exists():
            directory = base / f"shared-{name}"
            if directory.exists():  # a build that failed part-way: start again
                shutil.rmtree(directory)
            directory.mkdir()
            record.write_text(json.dumps(_encode(build(directory))))
        return _decode(json.loads(record.read_text()))


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory):
    """A few short puzzle-3x3 episodes generated with OGBench's oracles (shared by the session)."""
    from lac.data.generate import generate

    def build(d):
        generate(TINY_DATASET, d, progress=False, **TINY)
        return d

    return built_once(tmp_path_factory, "ogbench-data", build)


@pytest.fixture(scope="session")
def exported_runs(tiny_data_dir, tmp_path_factory):
    """Two runs trained a few steps on tiny data, with LAC-S- and LAC-L-shaped actors, exported to both formats."""
    return built_once(tmp_path_factory, "runs", lambda root: _exported_runs(tiny_data_dir, root))


def _exported_runs(tiny_data_dir, root):
    from lac.config import make_config
    from lac.export.artifact import export_policy
    from lac.run.train import train

    out = {}
    for name, hidden in (("lac-s", (256, 256)), ("lac-l", (512, 512, 512, 512))):
        cfg = make_config(
            "tiny",
            env="puzzle-3x3-play-singletask-task1-v0",
            data_dir=str(tiny_data_dir),
            steps=30,
            eval_episodes=0,
            log_every=10,
            checkpoint_every=30,
            progress=False,
            batch_size=32,
            actor_hidden=hidden,
        )
        run_dir = root / name
        train(cfg, run_dir=run_dir, log=lambda *_: None)
        onnx_path, _ = export_policy(run_dir, "onnx")
        tflite_path, _ = export_policy(run_dir, "tflite")
        out[name] = {"run_dir": run_dir, "onnx": onnx_path, "tflite": tflite_path}
    return out


@pytest.fixture(scope="session")
def c_exports(exported_runs, tmp_path_factory):
    """The LAC-S run's actor as C: float32 and int8 (gate of one episode), in a directory of their own."""
    return built_once(tmp_path_factory, "c-actor", lambda d: _c_exports(exported_runs, d))


def _c_exports(exported_runs, d):
    from lac.export.c_export import export_c
    from lac.export.gate import ExportOptions

    run_dir = exported_runs["lac-s"]["run_dir"]
    f, fmeta = export_c(run_dir, out=d / "policy.c")
    q, qmeta = export_c(run_dir, out=d / "policy.int8.c", options=ExportOptions(quantize="int8", gate_episodes=1))
    return {"float32": f, "int8": q, "meta": {"float32": fmeta, "int8": qmeta}, "run_dir": run_dir}


@pytest.fixture(scope="session")
def artifact_kinds(exported_runs, c_exports, tiny_data_dir, tmp_path_factory):
    """Every kind of artifact the runtime serves: float/int8 x ONNX/TFLite (LAC-S), a generative family's
    ONNX and TFLite (FQL), and the C actor (float32 and int8) on the native backend."""
    return built_once(tmp_path_factory, "kinds", lambda d: _artifact_kinds(exported_runs, c_exports, tiny_data_dir, d))


def _artifact_kinds(exported_runs, c_exports, tiny_data_dir, d):
    from lac.config import make_config
    from lac.export.artifact import export_policy
    from lac.export.gate import ExportOptions
    from lac.run.train import train

    run_dir = exported_runs["lac-s"]["run_dir"]
    out = {"onnx": exported_runs["lac-s"]["onnx"], "tflite": exported_runs["lac-s"]["tflite"]}
    for fmt in ("onnx", "tflite"):
        out[f"int8-{fmt}"], _ = export_policy(
            run_dir, fmt, out=d / f"policy.int8.{fmt}", options=ExportOptions(quantize="int8", gate_episodes=1)
        )
    cfg = make_config(
        "tiny",
        family="fql",
        flow_steps=2,
        env="puzzle-3x3-play-singletask-task1-v0",
        data_dir=str(tiny_data_dir),
        steps=4,
        eval_episodes=0,
        actor_hidden=(32, 32),
        log_every=2,
        checkpoint_every=4,
        progress=False,
        batch_size=16,
    )
    fql = d / "fql"
    train(cfg, run_dir=fql, log=lambda *_: None)
    for fmt in ("onnx", "tflite"):
        out[f"fql-{fmt}"], _ = export_policy(fql, fmt)
    out["c"], out["int8-c"] = c_exports["float32"], c_exports["int8"]
    return out
