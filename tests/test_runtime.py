import json
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lac
from lac.export.artifact import ParityError, export_policy
from lac.run.train import restore
from lac.runtime import LoadError
from lac.runtime.backends import BackendError, read_sidecar, sidecar_path


def jax_actor(run_dir):
    run, state, _, _ = restore(run_dir, make_env=False)
    return lambda x: np.asarray(run.agent.sample_actions(state.actor_params, x))


@pytest.mark.parametrize("preset", ["lac-s", "lac-l"])
@pytest.mark.parametrize("fmt", ["onnx", "tflite"])
def test_round_trip_and_parity(exported_runs, preset, fmt):
    paths = exported_runs[preset]
    policy = lac.load(paths[fmt])
    meta = policy.metadata
    assert meta["format_version"] == 2 and meta["artifact"] == fmt and policy.integrity == "verified"
    assert meta["env_id"] == "puzzle-3x3-singletask-task1-v0" and meta["training_step"] == 30
    assert meta["actor_hidden"] == ([256, 256] if preset == "lac-s" else [512] * 4)
    assert len(meta["checkpoint_sha256"]) == 64
    tol = 1e-5 if fmt == "onnx" else 1e-4
    assert meta["parity"]["max_abs"] <= tol and meta["parity"]["observations"] == 1000
    assert policy.observation_space.shape == (55,) and policy.action_space.shape == (5,)
    # independent check against the JAX actor on fresh observations, at batch 1 and 64
    ref = jax_actor(paths["run_dir"])
    x = np.random.default_rng(7).normal(size=(64, 55)).astype(np.float32)
    np.testing.assert_allclose(policy.act(x), ref(x), atol=tol)
    np.testing.assert_allclose(policy.act(x[3]), ref(x[3:4])[0], atol=tol)


def test_a_run_directory_loads_its_exported_policy(exported_runs):
    p = lac.load(exported_runs["lac-s"]["run_dir"])
    assert p.backend == "onnxruntime"


def test_parity_gate_refuses_a_wrong_export(exported_runs, tmp_path, monkeypatch):
    import lac.export.artifact as art

    original = art.to_onnx_bytes

    def perturbed(act, obs_dim, opset, noise_shape=()):
        return original(lambda o: act(o) * 0.999, obs_dim, opset, noise_shape)

    monkeypatch.setattr(art, "to_onnx_bytes", perturbed)
    out = tmp_path / "bad.onnx"
    with pytest.raises(ParityError, match=r"failed parity: max \|exported - JAX\| = .* > 1e-05"):
        export_policy(exported_runs["lac-s"]["run_dir"], "onnx", out=out)
    assert not out.exists()


BLOCKER = textwrap.dedent("""
    import sys
    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split('.')[0] in ('jax', 'jaxlib', 'flax', 'tensorflow', 'optax'):
                raise ImportError('blocked: ' + name)
    sys.meta_path.insert(0, Block())
""")


@pytest.mark.parametrize("fmt", ["onnx", "tflite"])
def test_runtime_works_with_jax_flax_tensorflow_blocked(exported_runs, fmt):
    code = BLOCKER + textwrap.dedent(f"""
        import numpy as np, lac, lac.runtime
        p = lac.load({str(exported_runs["lac-s"][fmt])!r})
        a = p.act(np.zeros(55))
        assert a.shape == (5,) and a.dtype == np.float32
        print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'tensorflow')))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_inputs_are_converted(exported_runs):
    p = lac.load(exported_runs["lac-s"]["onnx"])
    x = np.random.default_rng(0).normal(size=55)
    a32 = p.act(x.astype(np.float32))
    np.testing.assert_array_equal(p.act(x), a32)  # float64
    np.testing.assert_array_equal(p.act(x.astype(np.float32).tolist()), a32)  # list
    np.testing.assert_array_equal(p(x), a32)
    action, state = p.predict(x, state=None, episode_start=np.array([True]))
    assert state is None and np.array_equal(action, a32)
    assert p.act(np.zeros(55, dtype=np.int64)).shape == (5,)
    assert p.act(np.zeros((55, 3), np.float32).T).shape == (3, 5)  # non-contiguous batch
    assert p.act(x) in p.action_space


@pytest.mark.parametrize(
    "bad, err, match",
    [
        (np.zeros(54), ValueError, r"shape \(54,\); expected \(55,\)"),
        (np.zeros((2, 3, 55)), ValueError, r"shape \(2, 3, 55\)"),
        (np.zeros((0, 55)), ValueError, "empty batch"),
        (np.float32(1.0), ValueError, r"shape \(\)"),
        (np.array(["a"] * 55), TypeError, "numeric"),
        (np.zeros(55, dtype=complex), TypeError, "numeric"),
        ([[0.0] * 55, [0.0] * 54], TypeError, "numeric array"),
        (np.full(55, np.nan), ValueError, "NaN or inf"),
        (np.r_[np.zeros(54), np.inf], ValueError, "NaN or inf"),
        (None, TypeError, "numeric"),
        (np.ones(55, dtype=bool), TypeError, "numeric"),
        (np.ma.array(np.zeros(55), mask=[True] + [False] * 54), TypeError, "masked"),
        (np.r_[np.zeros(54), 1e39], ValueError, "outside float32's range"),
    ],
)
def test_bad_input_is_a_clear_error(exported_runs, bad, err, match):
    p = lac.load(exported_runs["lac-s"]["onnx"])
    with pytest.raises(err, match=match):
        p.act(bad)


def test_nonfinite_can_be_allowed(exported_runs):
    p = lac.load(exported_runs["lac-s"]["onnx"], allow_nonfinite=True)
    assert p.act(np.r_[np.zeros(54), np.inf]).shape == (5,)


def _rewrite_metadata(src, dst, change):
    """A validly sealed artifact whose description was changed (as a buggy exporter might write it)."""
    from lac.runtime.integrity import ONNX_DIGEST_KEY, seal_onnx

    model = onnx.load(str(src))
    meta = json.loads(model.metadata_props[0].value)
    change(meta)
    model.metadata_props[0].value = json.dumps(meta)
    keep = [(e.key, e.value) for e in model.metadata_props if e.key != ONNX_DIGEST_KEY]
    del model.metadata_props[:]
    for k, v in keep:
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    dst.write_bytes(seal_onnx(model.SerializeToString()))


def test_bad_files_are_clear_errors(exported_runs, tmp_path):
    src = exported_runs["lac-s"]["onnx"]
    data = src.read_bytes()
    with pytest.raises(LoadError, match="does not exist"):
        lac.load(tmp_path / "missing.onnx")
    (tmp_path / "trunc.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(LoadError, match="trunc.onnx is not a loadable ONNX model"):
        lac.load(tmp_path / "trunc.onnx")
    garbage = bytearray(data)
    garbage[10:400] = bytes(np.random.default_rng(0).integers(0, 256, 390, dtype=np.uint8))
    (tmp_path / "corrupt.onnx").write_bytes(bytes(garbage))
    with pytest.raises(LoadError, match="corrupt.onnx"):
        lac.load(tmp_path / "corrupt.onnx")
    (tmp_path / "text.onnx").write_text("hello")
    with pytest.raises(LoadError, match="text.onnx"):
        lac.load(tmp_path / "text.onnx")
    # a valid ONNX model that is not a LAC policy
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [None, 55])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [None, 55])
    foreign = onnx.helper.make_model(
        onnx.helper.make_graph([onnx.helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y]),
        opset_imports=[onnx.helper.make_opsetid("", 17)],
    )
    onnx.save(foreign, str(tmp_path / "foreign.onnx"))
    with pytest.raises(LoadError, match="not a LAC policy"):
        lac.load(tmp_path / "foreign.onnx")
    _rewrite_metadata(src, tmp_path / "future.onnx", lambda m: m.update(format_version=99))
    with pytest.raises(LoadError, match="format version 99"):
        lac.load(tmp_path / "future.onnx")
    _rewrite_metadata(
        src,
        tmp_path / "lying.onnx",
        lambda m: m["observation_space"].update(shape=[40], low=[-1.0] * 40, high=[1.0] * 40),
    )
    with pytest.raises(LoadError, match="does not accept observations"):
        lac.load(tmp_path / "lying.onnx")
    with pytest.raises(LoadError, match="holds no exported policy"):
        lac.load(tmp_path)


def test_bad_tflite_files_are_clear_errors(exported_runs, tmp_path):
    src = exported_runs["lac-s"]["tflite"]
    data = src.read_bytes()
    (tmp_path / "alone.tflite").write_bytes(data)
    with pytest.raises(LoadError, match="no description alone.tflite.json"):
        lac.load(tmp_path / "alone.tflite")
    for name, content in (("trunc.tflite", data[: len(data) // 3]), ("flipped.tflite", data[:-100] + bytes(100))):
        (tmp_path / name).write_bytes(content)
        sidecar_path(tmp_path / name).write_text(sidecar_path(src).read_text())
        with pytest.raises(LoadError, match="does not match its description"):
            lac.load(tmp_path / name)
    (tmp_path / "onnx_inside.tflite").write_bytes(exported_runs["lac-s"]["onnx"].read_bytes())
    sidecar_path(tmp_path / "onnx_inside.tflite").write_text(sidecar_path(src).read_text())
    with pytest.raises(LoadError):
        lac.load(tmp_path / "onnx_inside.tflite")


def test_rollout_in_gymnasium_env(exported_runs):
    from lac.core.evaluate import evaluate, make_env

    p = lac.load(exported_runs["lac-s"]["onnx"])
    env = make_env(p.metadata["env_id"])
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(p.act(obs))
    res = evaluate(p.act, env, episodes=1)
    assert res["episodes"] == 1 and res["length_mean"] > 0


def test_eval_cli_with_exported_policy(exported_runs):
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "eval", "--policy", str(exported_runs["lac-s"]["onnx"]), "--episodes", "1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "success" in r.stdout


@settings(max_examples=60, deadline=None)
@given(
    batch=st.one_of(st.none(), st.integers(1, 9)),
    dtype=st.sampled_from([np.float32, np.float64, np.int32]),
    scale=st.floats(0.0, 100.0),
    seed=st.integers(0, 1000),
    wrong=st.integers(-3, 3),
)
def test_act_property(exported_runs, batch, dtype, scale, seed, wrong):
    p = lac.load(exported_runs["lac-s"]["onnx"]) if not hasattr(test_act_property, "p") else test_act_property.p
    test_act_property.p = p
    rng = np.random.default_rng(seed)
    dim = 55 + wrong
    shape = (dim,) if batch is None else (batch, dim)
    x = (rng.normal(size=shape) * scale).astype(dtype)
    if wrong:
        with pytest.raises(ValueError, match="expected"):
            p.act(x)
        return
    a = p.act(x)
    assert a.dtype == np.float32
    assert a.shape == ((5,) if batch is None else (batch, 5))
    assert np.all(a >= -1.0) and np.all(a <= 1.0)
    if batch is not None:  # a batch gives the same actions as one call per row
        np.testing.assert_allclose(a, np.stack([p.act(row) for row in x]), atol=1e-6)


@pytest.mark.parametrize("fmt", ["onnx", "tflite", "c"])
def test_a_policy_shared_by_threads_gives_each_call_its_own_action(exported_runs, c_exports, fmt):
    import threading

    # the C actor: its first thread acts through Policy.act's direct path, the others through their own
    p = lac.load(c_exports["float32"] if fmt == "c" else exported_runs["lac-s"][fmt])
    x = np.random.default_rng(5).normal(size=(64, 55)).astype(np.float32)
    serial_single = np.stack([p.act(row) for row in x])
    serial_batch = {b: p.act(x[:b]) for b in (3, 17)}
    errors, wrong = [], []

    def worker(k):
        try:
            for i in range(1500):
                j = (i * 13 + k * 7) % 64
                if i % 50 == 0:  # batches too, of sizes that resize this thread's interpreter
                    b = 3 if (i // 50 + k) % 2 else 17
                    if not np.array_equal(p.act(x[:b]), serial_batch[b]):
                        wrong.append(("batch", b))
                elif not np.array_equal(p.act(x[j]), serial_single[j]):
                    wrong.append(("single", j))
        except Exception as e:  # a crash in a thread must fail the test, not vanish
            errors.append(repr(e))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and wrong == []
    a = p.act(x[0])
    a[:] = 7.0  # the caller owns the returned array; the next call is unaffected
    np.testing.assert_array_equal(p.act(x[0]), serial_single[0])


KINDS = ["onnx", "tflite", "int8-onnx", "int8-tflite", "fql-onnx", "fql-tflite", "c", "int8-c"]


@pytest.mark.parametrize("kind", KINDS)
def test_nonfinite_input_is_refused_on_every_backend(artifact_kinds, kind, tmp_path, monkeypatch):
    """Every artifact kind (float/int8 x ONNX/TFLite/C, deterministic and generative), one observation and a
    batch, float32 and float64."""
    monkeypatch.setenv("LAC_NATIVE_CACHE", str(tmp_path))
    p = lac.load(artifact_kinds[kind], seed=0)
    for value in (np.nan, np.inf, -np.inf):
        for pos in (0, 27, 54):
            x = np.zeros(55, np.float32)
            x[pos] = value
            with pytest.raises(ValueError, match=rf"NaN or inf \(first at index \[{pos}\]\)"):
                p.act(x)
            batch = np.zeros((4, 55), np.float32)
            batch[2, pos] = value
            with pytest.raises(ValueError, match="NaN or inf"):
                p.act(batch)
    big = np.full(55, 3e38, np.float32)  # finite, though x.x overflows: served
    assert p.act(big).shape == (5,)
    assert p.act(np.zeros(55, np.float32)[::1]).shape == (5,)
    strided = np.zeros((55, 2), np.float32)[:, 0]  # a non-contiguous view
    p.reseed(1)
    a = p.act(strided)
    p.reseed(1)
    np.testing.assert_array_equal(a, p.act(np.zeros(55, np.float32)))
    x64 = np.random.default_rng(4).normal(size=55)  # MuJoCo's float64 observations
    for bad in (np.nan, np.inf, 1e39):  # 1e39 is finite in float64, inf in float32
        y = x64.copy()
        y[9] = bad
        with pytest.raises(ValueError, match="NaN or inf|outside float32's range"):
            p.act(y)
    p.reseed(2)
    a = p.act(x64)
    p.reseed(2)
    np.testing.assert_array_equal(a, p.act(x64.astype(np.float32)))


def test_onnx_runtime_execution_providers_pass_through_and_a_missing_one_is_named(exported_runs):
    import onnxruntime as ort

    import lac

    path = exported_runs["lac-s"]["onnx"]
    assert lac.load(path)._backend.providers == ["CPUExecutionProvider"]  # the default
    assert lac.load(path, providers=["CPUExecutionProvider"])._backend.providers == ["CPUExecutionProvider"]
    absent = next(p for p in ("CUDAExecutionProvider", "TensorrtExecutionProvider", "OpenVINOExecutionProvider")
                  if p not in ort.get_available_providers())  # fmt: skip
    with pytest.raises(lac.LoadError, match=f"{absent} not available") as e:
        lac.load(path, providers=[absent])
    assert "CPUExecutionProvider" in str(e.value)  # the ones that are there, named
    with pytest.raises(lac.LoadError, match="providers are ONNX Runtime's"):
        lac.load(exported_runs["lac-s"]["tflite"], providers=["CPUExecutionProvider"])


def test_a_sidecar_is_read_as_one_json_object_or_refused_by_name(tmp_path):
    """The JSON beside a .tflite or a native library: missing, not JSON, or not an object, each error names it."""
    lib = tmp_path / "policy.so"
    with pytest.raises(BackendError, match=r"policy.so has no record policy.so.json beside it"):
        read_sidecar(lib, missing="record {name} beside it", what="a record")
    side = sidecar_path(lib)
    side.write_text("{not json")
    with pytest.raises(BackendError, match=r"policy.so.json is not valid JSON"):
        read_sidecar(lib, missing="", what="a record")
    side.write_text("[1, 2]")
    with pytest.raises(BackendError, match=r"policy.so.json is not a record$"):
        read_sidecar(lib, missing="", what="a record")
    side.write_text('{"format": "x"}')
    assert read_sidecar(lib, missing="", what="a record") == {"format": "x"}
