"""The C actor: generated from the ONNX graph, parity-gated, built and run on the host, aarch64 (QEMU user
mode) and a Cortex-M4F (QEMU system mode), and served by ``lac.load`` through the native backend.

The cross targets are never skipped: without a toolchain the test fails naming the Debian package.
"""

import json
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

import lac
from lac.export import c_actor, c_float
from lac.export.c_actor import CExportError, generate
from lac.export.edge import build, missing, parse_actions, run, sizes
from lac.run.train import restore
from lac.runtime.integrity import seal_c
from lac.runtime.policy import LoadError


def jax_actor(run_dir):
    run, state, _, _ = restore(run_dir, make_env=False)
    return lambda x: np.asarray(run.agent.sample_actions(state.actor_params, x))


def _graph(nodes, inputs, outputs, inits):
    """A small ONNX model of row operations (batch axis 'B')."""
    from onnx import TensorProto, helper, numpy_helper

    g = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["B", w]) for n, w in inputs],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["B", w]) for n, w in outputs],
        [numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in inits.items()],
    )
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 20)]).SerializeToString()


def _native(model, tmp_path, name="g"):
    """``call(x) -> (y, refused)`` on the generated C of ``model``, compiled as the native backend compiles it."""
    import ctypes

    from lac.runtime.native import build as build_lib

    src, hdr, info = generate(model, f"{name}.h", {})
    (tmp_path / f"{name}.c").write_text(src)
    (tmp_path / f"{name}.h").write_text(hdr)
    lib = ctypes.CDLL(str(build_lib(tmp_path / f"{name}.c", out=tmp_path / f"{name}.so")))
    lib.lac_act_batch.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
    lib.lac_act_batch.restype = ctypes.c_long

    def call(x):
        x = np.ascontiguousarray(x, np.float32)
        y = np.empty((len(x), info["act_dim"]), np.float32)
        return y, lib.lac_act_batch(x.ctypes.data, y.ctypes.data, len(x))

    return call, info


def test_tanh_and_gelu_approximations_are_within_their_measured_bound(tmp_path):
    from onnx import helper

    n = 1000
    model = _graph(
        [
            helper.make_node("Tanh", ["x"], ["t"]),
            helper.make_node("Gelu", ["x"], ["g"], approximate="tanh"),
            helper.make_node("Concat", ["t", "g"], ["y"], axis=1),
        ],
        [("x", n)],
        [("y", 2 * n)],
        {},
    )
    call, _ = _native(model, tmp_path)
    x = np.concatenate([np.linspace(-20, 20, 400 * n), np.linspace(-3, 3, 100 * n)]).astype(np.float32)
    y, refused = call(x.reshape(-1, n))
    assert refused == 0
    xs = x.reshape(-1, n).astype(np.float64)
    t, g = y[:, :n].astype(np.float64), y[:, n:].astype(np.float64)
    tanh_err = np.abs(t - np.tanh(xs)).max()
    exact_gelu = 0.5 * xs * (1 + np.tanh(c_float.GELU_K * (xs + 0.044715 * xs**3)))
    gelu_err = (np.abs(g - exact_gelu) / np.maximum(1.0, np.abs(xs))).max()
    assert tanh_err <= c_float.TANH_MAX_ABS_ERROR, tanh_err
    assert gelu_err <= 2 * c_float.TANH_MAX_ABS_ERROR, gelu_err  # 0.5 |x| times tanh's error, plus rounding
    assert np.all(np.abs(t) <= 1.0) and np.all(np.diff(t[0]) >= 0)  # bounded and monotone on a row


def test_every_supported_operator_matches_onnx_runtime(tmp_path):
    import onnxruntime as ort
    from onnx import helper

    rng = np.random.default_rng(0)
    # weights of scale 1/sqrt(fan-in), as trained layers have: values stay O(1), so 2e-6 is float32 rounding
    inits = {
        "W1": rng.normal(size=(7, 12)) / 7**0.5,
        "B1": rng.normal(size=12),
        "W2t": rng.normal(size=(9, 15)) / 15**0.5,
        "B2": rng.normal(size=9),
        "M": rng.normal(size=(9, 6)) / 3,
        "C": rng.normal(size=6),
        "two": 2.0,
        "lo": -0.5,
        "hi": 0.75,
        "D": rng.uniform(1, 2, size=6),
    }
    nodes = [
        helper.make_node("Gemm", ["x", "W1", "B1"], ["h1"], alpha=0.5, beta=2.0),
        helper.make_node("Relu", ["h1"], ["r1"]),
        helper.make_node("Concat", ["r1", "z"], ["cat"], axis=1),
        helper.make_node("Gemm", ["cat", "W2t", "B2"], ["h2"], transB=1),
        helper.make_node("Gelu", ["h2"], ["g2"], approximate="tanh"),
        helper.make_node("MatMul", ["g2", "M"], ["m"]),
        helper.make_node("Add", ["m", "C"], ["a"]),
        helper.make_node("Sub", ["two", "a"], ["s"]),
        helper.make_node("Div", ["s", "D"], ["d"]),
        helper.make_node("Mul", ["d", "two"], ["mu"]),
        helper.make_node("Tanh", ["mu"], ["t"]),
        helper.make_node("Identity", ["t"], ["i"]),
        helper.make_node("Clip", ["i", "lo", "hi"], ["y"]),
    ]
    model = _graph(nodes, [("x", 7), ("z", 3)], [("y", 6)], inits)
    x = rng.normal(size=(50, 7)).astype(np.float32)
    z = rng.normal(size=(50, 3)).astype(np.float32)
    ref = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).run(["y"], {"x": x, "z": z})[0]
    src, hdr, info = generate(model, "g.h", {})
    assert info["extra_inputs"] == {"z": 3} and info["multiply_adds"] == 7 * 12 + 15 * 9 + 9 * 6
    (tmp_path / "g.c").write_text(src)
    (tmp_path / "g.h").write_text(hdr)
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "g.h"\nint main(void) { float x[7], z[3], y[6]; int r, j;\n'
        "  while (fread(x, sizeof x, 1, stdin) == 1 && fread(z, sizeof z, 1, stdin) == 1) {\n"
        "    r = lac_act(x, y, z); if (r) return 2; fwrite(y, sizeof y, 1, stdout); } (void)j; return 0; }\n"
    )
    subprocess.run(
        ["cc", "-std=c99", "-O2", "-o", str(tmp_path / "g"), str(tmp_path / "main.c"), str(tmp_path / "g.c")],
        check=True,
    )
    feed = np.concatenate([x, z], axis=1).astype(np.float32).tobytes()
    out = subprocess.run([str(tmp_path / "g")], input=feed, capture_output=True, check=True).stdout
    got = np.frombuffer(out, np.float32).reshape(50, 6)
    np.testing.assert_allclose(got, ref, atol=2e-6)


def test_an_unknown_operator_is_refused_by_name():
    from onnx import helper

    model = _graph([helper.make_node("Sin", ["x"], ["y"])], [("x", 4)], [("y", 4)], {})
    with pytest.raises(CExportError, match="operator Sin .*not one the C generator knows"):
        generate(model, "g.h", {})
    erf = _graph([helper.make_node("Gelu", ["x"], ["y"])], [("x", 4)], [("y", 4)], {})
    with pytest.raises(CExportError, match="approximate='none'"):
        generate(erf, "g.h", {})


@pytest.mark.parametrize("precision", ["float32", "int8"])
def test_the_c_export_of_a_run_passes_its_gate_and_compiles_clean(c_exports, tmp_path, precision):
    c_path = c_exports[precision]
    meta = c_exports["meta"][precision]
    assert meta["parity"]["reference"] == "jax"
    assert meta["parity"]["max_abs"] <= (1e-5 if precision == "float32" else 0.5)
    assert meta["artifact"] == "c" and meta["c"]["generator_version"] == c_actor.GENERATOR_VERSION
    header = c_path.with_suffix(".h").read_text()
    for needle in (
        "#define LAC_OBS_DIM 55",
        "#define LAC_ACT_DIM 5",
        f'LAC_GENERATOR_VERSION "{c_actor.GENERATOR_VERSION}"',
        f'LAC_SOURCE_SHA256 "{meta["source_sha256"]}"',
        "Observation space:",
        "Action space:",
    ):
        assert needle in header, needle
    source = c_path.read_text()
    assert "malloc" not in source and "#include <math.h>" not in source
    for cc in ("gcc", "clang"):
        assert shutil.which(cc), f"{cc} is missing: apt-get install {cc}"
        r = subprocess.run(
            [
                cc,
                "-std=c99",
                "-Wall",
                "-Wextra",
                "-Werror",
                "-pedantic",
                "-O2",
                "-c",
                str(c_path),
                "-o",
                str(tmp_path / f"{cc}.o"),
            ],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr[-2000:]
        nm = subprocess.run(["nm", str(tmp_path / f"{cc}.o")], capture_output=True, text=True, check=True).stdout
        undefined = [ln.split()[-1] for ln in nm.splitlines() if ln.split()[0] == "U"]
        # no library call; a compiler may turn a copy loop into memcpy/memset, which every C runtime has
        assert set(undefined) <= {"memcpy", "memset"}, undefined
        writable = [ln for ln in nm.splitlines() if ln.split()[-2] in ("B", "b", "D", "d", "C")]
        assert writable == [], writable  # no global mutable state


def test_the_c_export_from_an_onnx_file_and_a_wrong_one_is_refused(exported_runs, tmp_path, monkeypatch):
    from lac.export import c_export
    from lac.export.artifact import ParityError

    onnx = exported_runs["lac-s"]["onnx"]
    _, meta = c_export.export_c(onnx, out=tmp_path / "from_onnx.c")
    assert meta["parity"]["reference"].startswith("onnxruntime") and meta["parity"]["max_abs"] <= 1e-5
    real = c_export.generate

    def perturbed(model, header, desc, precision="float32", block=64, calibration=None):
        src, hdr, info = real(model, header, desc, precision=precision, block=block, calibration=calibration)
        body = src[: src.rindex("/* lac_sha256: ")]
        wrong = body.replace("[j] = 0.5f * ", "[j] = 0.5001f * ")  # GELU's last pass: 0.5 x (1 + tanh(...))
        assert wrong != body, "the GELU pass was not found to perturb"
        return seal_c(wrong), hdr, info  # a wrong GELU, validly sealed (as a buggy generator would write it)

    monkeypatch.setattr(c_export, "generate", perturbed)
    out = tmp_path / "wrong.c"
    with pytest.raises(ParityError, match="failed parity.*no file was written"):
        c_export.export_c(onnx, out=out)
    assert not out.exists() and not out.with_suffix(".h").exists()


def test_the_int8_c_actor_records_its_error_and_gate(c_exports):
    meta = c_exports["meta"]["int8"]
    q = meta["quantization"]
    assert meta["precision"] == "int8" and q["gate"]["episodes"] == 1
    assert q["gate"]["success_drop"] <= q["gate"]["max_success_drop"]
    assert 0.0 < q["action_error"]["max_abs"] < 0.5 and q["float_parity"]["max_abs"] <= 1e-5
    assert q["action_error"]["batch_64"]["mean_abs"] < 0.05
    assert c_exports["int8"].stat().st_size < 0.5 * c_exports["float32"].stat().st_size
    layers = meta["c"]["int8"]["layers"]
    assert [tuple(la["shape"]) for la in layers] == [(55, 256), (256, 256), (256, 5)]


def _chain_model(rng, sizes=(9, 24, 16, 3), prefix=True):
    """dense/GELU/dense/Relu.../dense/Tanh/Clip with an observation map in front: the int8 path's graph shape."""
    from onnx import helper

    nodes, inits, x = [], {}, "x"
    if prefix:
        inits.update(C=rng.normal(size=sizes[0]), D=rng.uniform(0.5, 2.0, size=sizes[0]))
        nodes += [helper.make_node("Sub", ["x", "C"], ["xc"]), helper.make_node("Div", ["xc", "D"], ["xn"])]
        x = "xn"
    for k in range(len(sizes) - 1):
        inits[f"W{k}"] = rng.normal(size=(sizes[k], sizes[k + 1])) / sizes[k] ** 0.5
        inits[f"B{k}"] = rng.normal(size=sizes[k + 1]) * 0.1
        nodes.append(helper.make_node("Gemm", [x, f"W{k}", f"B{k}"], [f"h{k}"]))
        x = f"h{k}"
        if k < len(sizes) - 2:
            act = helper.make_node("Gelu", [x], [f"g{k}"], approximate="tanh") if k % 2 == 0 else None
            act = act or helper.make_node("Relu", [x], [f"g{k}"])
            nodes.append(act)
            x = f"g{k}"
    inits.update(lo=-0.9, hi=0.9)
    nodes += [helper.make_node("Tanh", [x], ["t"]), helper.make_node("Clip", ["t", "lo", "hi"], ["y"])]
    return _graph(nodes, [("x", sizes[0])], [("y", sizes[-1])], inits)


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("flags", [("-O2",), ("-O3", "-march=native")])
def test_the_int8_c_actor_computes_exactly_the_integers_of_its_numpy_emulation(tmp_path, cc, flags):
    """Its integer dot products, requantisation and tables are the emulation's to the bit, with the portable loop
    (-O2, no -march) and with the host's SIMD path (AVX2 here); only tanh's float approximation differs."""
    import ctypes

    from lac.export import c_int8
    from lac.export.onnx_graph import read_graph

    rng = np.random.default_rng(3)
    model = _chain_model(rng)
    cal = rng.normal(size=(512, 9)).astype(np.float32) * 2
    src, hdr, info = generate(model, "q.h", {}, precision="int8", calibration=cal)
    assert info["multiply_adds"] == 9 * 24 + 24 * 16 + 16 * 3
    (tmp_path / "q.c").write_text(src)
    (tmp_path / "q.h").write_text(hdr)
    lib = tmp_path / "q.so"
    subprocess.run([cc, "-std=c99", "-shared", "-fPIC", *flags, str(tmp_path / "q.c"), "-o", str(lib)], check=True)
    dll = ctypes.CDLL(str(lib))
    dll.lac_act_batch.restype = ctypes.c_long
    x = rng.normal(size=(400, 9)).astype(np.float32) * 2.5  # some beyond the calibrated range: codes saturate
    y = np.empty((400, 3), np.float32)
    refused = dll.lac_act_batch(ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(y.ctypes.data), ctypes.c_long(400))
    plan = c_int8.plan(read_graph(model), cal)
    emulated = c_int8.emulate(plan, x)
    assert refused == 0
    # one code of the last layer moves an action by ~1e-2; tanh's approximation by < 5e-7
    assert np.abs(y - emulated).max() <= 2e-6
    # and the quantised actor is near the float graph it came from
    import onnxruntime as ort

    ref = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).run(["y"], {"x": x})[0]
    assert 0.0 < np.abs(y - ref).mean() < 0.03


def test_the_int8_c_actor_refuses_what_is_not_a_chain_of_layers():
    from onnx import helper

    rng = np.random.default_rng(0)
    inits = {"W": rng.normal(size=(7, 4)), "B": rng.normal(size=4)}
    nodes = [helper.make_node("Concat", ["x", "z"], ["c"], axis=1), helper.make_node("Gemm", ["c", "W", "B"], ["y"])]
    two_inputs = _graph(nodes, [("x", 4), ("z", 3)], [("y", 4)], inits)
    cal = rng.normal(size=(64, 4)).astype(np.float32)
    with pytest.raises(CExportError, match="int8 C actor takes one input"):
        generate(two_inputs, "g.h", {}, precision="int8", calibration=cal)
    with pytest.raises(CExportError, match="calibrated on observations"):
        generate(_chain_model(rng), "g.h", {}, precision="int8")
    per_channel = _graph(
        [
            helper.make_node("Gemm", ["x", "W1", "B1"], ["h"]),
            helper.make_node("Mul", ["h", "S"], ["hs"]),
            helper.make_node("Gemm", ["hs", "W2", "B2"], ["y"]),
        ],
        [("x", 4)],
        [("y", 2)],
        {"W1": rng.normal(size=(4, 6)), "B1": np.zeros(6), "S": rng.normal(size=6), "W2": rng.normal(size=(6, 2)),
         "B2": np.zeros(2)},
    )  # fmt: skip
    with pytest.raises(CExportError, match="one per channel"):
        generate(per_channel, "g.h", {}, precision="int8", calibration=cal)


@pytest.mark.parametrize("target", ["host", "aarch64", "cortex-m4"])
def test_the_c_actor_runs_on_each_target_and_matches_jax(c_exports, tmp_path, target):
    need = missing(target)
    assert not need, f"the {target} target needs: apt-get install {' '.join(need)}"
    run_dir = c_exports["run_dir"]
    obs = np.random.default_rng(5).normal(size=(24, 55)).astype(np.float32)
    obs[7, 3] = np.nan
    obs[9, 54] = -np.inf
    exe = build(target, c_exports["float32"], obs, tmp_path)
    codes, actions, extra = parse_actions(run(target, exe), 5)
    assert len(codes) == 24
    bad = np.zeros(24, bool)
    bad[[7, 9]] = True
    assert np.array_equal(codes != 0, bad) and np.isnan(actions[bad]).all()
    ref = jax_actor(run_dir)(obs[~bad])
    assert np.abs(actions[~bad] - ref).max() <= 1e-5
    if target == "cortex-m4":
        assert 0 < extra["stack"] < 8192  # two 256-float buffers and the accumulators
        # the actor's 81K multiply-adds take 1-12 instructions each (loads, conversions, loop overhead)
        assert 80_000 < extra["instructions"] < 1_000_000, extra
        assert extra["instructions_per_tick"] == pytest.approx(40.0, rel=0.05)  # 1 ns/instruction, 25 MHz SysTick


@pytest.mark.parametrize("target", ["aarch64", "cortex-m4"])
def test_the_int8_c_actor_computes_the_same_actions_on_each_target(c_exports, tmp_path, monkeypatch, target):
    """The integers are the same on every target (the Cortex-M4's smlad, the host's AVX2, aarch64's loop), so the
    actions agree to float rounding after the last layer; on the Cortex-M4 int8 takes fewer instructions."""
    need = missing(target)
    assert not need, f"the {target} target needs: apt-get install {' '.join(need)}"
    monkeypatch.setenv("LAC_NATIVE_CACHE", str(tmp_path / "cache"))
    obs = np.random.default_rng(6).normal(size=(16, 55)).astype(np.float32)
    host = lac.load(c_exports["int8"]).act(obs)
    codes, actions, extra = parse_actions(run(target, build(target, c_exports["int8"], obs, tmp_path)), 5)
    assert (codes == 0).all() and np.abs(actions - host).max() <= 2e-6
    if target == "cortex-m4":
        _, _, f_extra = parse_actions(run(target, build(target, c_exports["float32"], obs, tmp_path / "f")), 5)
        assert extra["instructions"] < 0.8 * f_extra["instructions"], (extra, f_extra)


def test_the_cortex_m4_sizes_of_lac_s_fit_an_stm32f405(c_exports, tmp_path):
    f = sizes(c_exports["float32"], tmp_path)
    q = sizes(c_exports["int8"], tmp_path)
    params = c_exports["meta"]["float32"]["c"]["parameters"]
    assert 4 * params <= f["rodata"] < 4 * params + 16384  # the weights, padded to blocks
    assert params <= q["rodata"] < 0.4 * f["rodata"]  # int8 weights plus float scales and biases
    for s in (f, q):
        assert s["ram"] == 0 and s["flash"] < 1024 * 1024  # no static RAM; fits 1 MB of flash


def test_lac_load_serves_the_c_actor_like_any_artifact(c_exports, exported_runs, tmp_path, monkeypatch):
    monkeypatch.setenv("LAC_NATIVE_CACHE", str(tmp_path / "cache"))
    p = lac.load(c_exports["float32"])
    onnx = lac.load(exported_runs["lac-s"]["onnx"])
    assert p.backend == "native" and p.integrity == "verified"
    assert p.observation_space == onnx.observation_space and p.action_space == onnx.action_space
    x = np.random.default_rng(2).normal(size=(64, 55)).astype(np.float32)
    assert np.abs(p.act(x) - onnx.act(x)).max() <= 2e-6
    np.testing.assert_array_equal(p.act(x[3]), p.act(x[3:4])[0])
    np.testing.assert_array_equal(p.act(x[3].astype(np.float64)), p.act(x[3]))
    assert p.predict(x[0])[0].shape == (5,)
    # the cache: a second load compiles nothing
    libs = sorted((tmp_path / "cache").glob("*.so"))
    assert len(libs) == 1
    # the compiler: with gcc and clang both at hand, the faster build on this CPU, both timings in the record
    from lac.runtime.native import compilers

    record = json.loads(libs[0].with_name(libs[0].name + ".json").read_text())
    if len(compilers()) >= 2:
        timed = record["compiler_choice_us"]
        assert len(timed) >= 2 and record["compiler"] == min(timed, key=timed.get)
        assert len(list((tmp_path / "cache").glob("choice-*.json"))) == 1
    else:
        assert record["compiler_choice_us"] is None
    again = lac.load(c_exports["float32"])
    assert sorted((tmp_path / "cache").glob("*.so")) == libs
    # the built library loads by itself, with its record
    lib = lac.load(libs[0])
    np.testing.assert_array_equal(lib.act(x), p.act(x))
    del again
    # threads: each call its own action
    serial = p.act(x)
    errors = []

    def worker(k):
        for i in range(200):
            j = (k * 7 + i) % 64
            if not np.array_equal(p.act(x[j]), serial[j]):
                errors.append((k, i))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_a_tampered_c_actor_or_library_is_refused(c_exports, tmp_path, monkeypatch):
    monkeypatch.setenv("LAC_NATIVE_CACHE", str(tmp_path / "cache"))
    src = c_exports["float32"]
    d = tmp_path / "copy"
    d.mkdir()
    text = src.read_text()
    (d / "policy.h").write_text(src.with_suffix(".h").read_text())
    (d / "policy.c").write_text(text.replace("e-01f", "e-02f", 1))  # one weight changed
    with pytest.raises(LoadError, match="failed its integrity check"):
        lac.load(d / "policy.c")
    (d / "policy.c").write_text(text)
    (d / "policy.h").write_text(
        src.with_suffix(".h").read_text().replace("#define LAC_ACT_DIM 5", "#define LAC_ACT_DIM 4")
    )
    with pytest.raises(LoadError, match="does not match the digest"):
        lac.load(d / "policy.c")
    # a source without its seal (cut, or the seal stripped) is refused before anything is compiled
    (d / "policy.h").write_text(src.with_suffix(".h").read_text())
    (d / "policy.c").write_text(text[: text.rindex("/* lac_sha256: ")])
    builds = len(list((tmp_path / "cache").glob("*.so")))
    with pytest.raises(LoadError, match="carries no lac_sha256 seal"):
        lac.load(d / "policy.c")
    assert len(list((tmp_path / "cache").glob("*.so"))) == builds
    with pytest.warns(RuntimeWarning, match="integrity check skipped"):
        unchecked = lac.load(d / "policy.c", verify=False)  # the user's call: built as it is, said so
    assert unchecked.integrity == "unverified"
    (d / "policy.c").write_text(text)
    (d / "policy.h").write_text(src.with_suffix(".h").read_text())
    assert lac.load(d).backend == "native"  # a directory with policy.c
    lib = lac.load(d / "policy.c")._backend.library  # the checked build (the cache holds an unchecked one too)
    damaged = lib.read_bytes()[:-16] + b"\0" * 16
    lib.unlink()  # a new file: the loaded library's pages stay as they were
    lib.write_bytes(damaged)
    with pytest.raises(LoadError, match="does not match its record"):
        lac.load(lib)
    assert lac.load(d / "policy.c").backend == "native"  # a damaged cache entry is rebuilt
    record = json.loads((lib.parent / (lib.name + ".json")).read_text())
    assert record["format"] == "lac-native" and record["source_sha256"] and record["source_verified"]
    # a -march=native library from another CPU is refused (it could stop on an illegal instruction)
    from lac.runtime.integrity import seal_json

    other = {k: v for k, v in record.items() if k != "description_sha256"}
    other["cpu"] = "0" * 16
    (lib.parent / (lib.name + ".json")).write_text(json.dumps(seal_json(other)))
    with pytest.raises(LoadError, match="built for another machine"):
        lac.load(lib)


def test_the_cli_exports_c_and_evaluates_it(exported_runs, tmp_path, monkeypatch):
    import os
    import sys

    out = tmp_path / "cli" / "policy.c"
    monkeypatch.setenv("LAC_NATIVE_CACHE", str(tmp_path / "cache"))
    env = dict(os.environ)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lac.cli.main",
            "export",
            str(exported_runs["lac-s"]["run_dir"]),
            "--format",
            "c",
            "--out",
            str(out),
            "--target",
            "cortex-m",
        ],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "parity vs jax" in r.stdout and "(tolerance 1e-05)" in r.stdout and out.with_suffix(".h").exists()
    assert lac.load(out).metadata["c"]["block"] == 16  # --target cortex-m's block
    r = subprocess.run(
        [sys.executable, "-m", "lac.cli", "eval", "--policy", str(out), "--episodes", "1"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "success" in r.stdout


def test_the_c_export_builds_its_final_file_with_the_compiler_that_gated_it(exported_runs, tmp_path, monkeypatch):
    # gcc and clang may round an actor's sums differently in the last bit, and the compiler chosen by timing can
    # change between two builds of the same actor: the final build must use the compiler of the build it gated.
    import lac.runtime.native as native
    from lac.export import c_export

    found = native.compilers()
    if len(found) < 2:
        found = found * 2  # one compiler: the alternation below still shows one choice per precision
    calls = {"choose": 0}
    used: list[tuple[str, str]] = []
    real_build = native.build

    def alternate(source, header, is_native):
        calls["choose"] += 1
        return found[calls["choose"] % 2], {}

    def recording_build(c_path, out=None, cc=None, **kw):
        text = Path(c_path).read_text()
        used.append(("int8" if "lac_dots" in text else "float32", cc))
        return real_build(c_path, out=out, cc=cc, **kw)

    monkeypatch.setattr(native, "choose_compiler", alternate)
    monkeypatch.setattr(native, "build", recording_build)
    c_export.export_c(exported_runs["lac-s"]["onnx"], out=tmp_path / "p.c")
    assert [p for p, _ in used] == ["float32", "float32"] and calls["choose"] == 1
    assert used[0][1] == used[1][1] and used[0][1] in found


def test_the_fastcall_path_acts_as_the_ctypes_path_and_its_build_is_checked(c_exports, tmp_path, monkeypatch):
    import lac.runtime.native as native
    from lac.runtime import fastcall

    cc = native.find_compiler()
    monkeypatch.setattr(fastcall, "_LOADED", {})
    mod = fastcall.binding(cc, native.compiler_id(cc), tmp_path)
    assert mod is not None, "the fastcall extension did not build (Python's headers or a compiler missing)"
    p = lac.load(c_exports["float32"])
    assert p._backend.act_path == "fastcall"
    monkeypatch.setenv("LAC_NATIVE_FASTCALL", "0")
    native._fastcall_module.cache_clear()
    try:
        q = lac.load(c_exports["float32"])
    finally:
        native._fastcall_module.cache_clear()
        monkeypatch.delenv("LAC_NATIVE_FASTCALL")
    assert q._backend.act_path == "ctypes"
    rng = np.random.default_rng(3)
    x = rng.normal(size=(8, 55))
    views = [x[0], x[1].astype(np.float32), np.asfortranarray(x)[2], x[5, ::-1], x[3].astype(np.int32), x[4].tolist()]
    views.append(np.full(55, 3.5e38))  # float64 beyond float32's range: inf after the cast, refused by both
    for obs in views:
        if np.isfinite(np.asarray(obs, np.float32)).all():
            np.testing.assert_array_equal(p.act(obs), q.act(obs))
        else:
            for pol in (p, q):
                with pytest.raises(ValueError, match="outside float32's range"):
                    pol.act(obs)
    z = np.zeros(55, np.float32)
    z[9] = np.nan
    for pol in (p, q):
        with pytest.raises(ValueError, match=r"NaN or inf \(first at index \[9\]\)"):
            pol.act(z)
    out = np.zeros(5, np.float32)
    assert mod.act(p._backend._target, np.zeros(54, np.float32), out) == -1  # a wrong size: the general path
    with pytest.raises(ValueError, match="act_dim"):
        mod.act(p._backend._target, np.zeros(55, np.float32), np.zeros(4, np.float32))
    # a damaged build in a cache is not loaded (its record is checked first): it is rebuilt there
    (lib,) = [f for f in tmp_path.iterdir() if f.name.startswith("fastcall-") and not f.name.endswith(".json")]
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(lib.with_name(lib.name + ".json"), other)
    (other / lib.name).write_bytes(lib.read_bytes()[:-16] + b"\0" * 16)  # a copy never loaded in this process
    assert fastcall._load(other / lib.name) is None
    monkeypatch.setattr(fastcall, "_LOADED", {})
    assert fastcall.binding(cc, native.compiler_id(cc), other) is not None
    assert (other / lib.name).read_bytes() == lib.read_bytes()


def test_the_export_target_sets_the_block_and_c_block_overrides_it():
    from lac.cli.act import TARGETS, c_block
    from lac.cli.main import build_parser
    from lac.export.c_actor import TARGET_BLOCK

    assert tuple(sorted(TARGET_BLOCK)) == TARGETS
    parse = build_parser().parse_args
    blocks = {t: c_block(parse(["export", "run", "--format", "c", "--target", t])) for t in TARGETS}
    assert blocks == {"aarch64": 64, "cortex-m": 16, "host": 64}
    assert c_block(parse(["export", "run", "--format", "c"])) == 64
    assert c_block(parse(["export", "run", "--format", "c", "--target", "cortex-m", "--c-block", "32"])) == 32
