"""Batch-1 latency of the C actor, in a C loop and through ``Policy.act``, beside ONNX Runtime and LiteRT, one run.

    python benchmarks/native_latency.py [RUN_DIR] [--iters 20000]

RUN_DIR: a run whose ``policy.onnx``, ``policy.tflite``, ``policy.c`` and ``policy.int8.c`` exist (made by
``lac export``); without it, a LAC-S-shaped run is trained 30 steps on a few generated episodes in a
temporary directory and exported to all four (latency depends on shape, not on the weights' values).

Rows, all on the same observation and machine, medians over blocks of calls taken in turn:

- ``C loop``: ``lac_act`` called from C (the native backend's flags, no Python), float32 and int8, with
  the native backend's compiler and then with each of gcc and clang on the PATH;
- ``FMA throughput``: the multiply-adds of one action at this CPU's float32 FMA rate (a loop of 128 independent
  chains, the best compiler's), the arithmetic floor;
- ``weights streamed``: one multiply-add pass over as many floats as the weights, from cache, in C (the
  memory floor of a call: every weight is read once);
- ``native: ...`` / ``onnxruntime: ...`` / ``litert: ...``: each engine's call with no checks, as ``lac bench
  latency`` times it (``lac.runtime.latency``'s runners; ONNX Runtime's is the public ``session.run``, slower
  than the IO binding ``Policy.act`` uses);
- ``act ...``: ``Policy.act`` with every input check, on each backend; ``(alone)``: the native backend's calls
  interleaved only with each other, so no other engine evicts the actor's weights between blocks.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from runtime_overhead import interleaved  # the script beside this one

C_LOOP = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "%(header)s"
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static float weights_like[%(floats)d];
static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}
#include <stdlib.h>
int main(void) {
    float obs[LAC_OBS_DIM], act[LAC_ACT_DIM], acc[64] = {0};
    double t[%(rounds)d], r[%(rounds)d];
    int i, k, n;
    for (i = 0; i < LAC_OBS_DIM; ++i) obs[i] = 0.01f * (float)(i %% 17) - 0.05f;
    for (i = 0; i < %(floats)d; ++i) weights_like[i] = 1e-6f * (float)(i %% 1000);
    for (i = 0; i < 2000; ++i) lac_act(obs, act);
    for (n = 0; n < %(rounds)d; ++n) {
        double t0 = now();
        for (i = 0; i < 50; ++i) { obs[0] = act[0] * 1e-3f; lac_act(obs, act); }
        t[n] = (now() - t0) / 50;
        t0 = now();
        for (i = 0; i < 50; ++i) for (k = 0; k + 64 <= %(floats)d; k += 64) {
            int j;
            for (j = 0; j < 64; ++j) acc[j] += weights_like[k + j] * 1.0001f;
        }
        r[n] = (now() - t0) / 50;
    }
    qsort(t, %(rounds)d, sizeof t[0], cmp);
    qsort(r, %(rounds)d, sizeof r[0], cmp);
    /* every accumulator is printed: with one of them, the compiler drops the loads the others need (a pass that
     * reads an eighth of the weights) */
    for (k = 1; k < 64; ++k) acc[0] += acc[k];
    printf("%%.4f %%.4f %%.4f %%g\n", t[%(rounds)d / 2] * 1e6, t[0] * 1e6, r[%(rounds)d / 2] * 1e6, (double)acc[0]);
    return 0;
}
"""


FMA_LOOP = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
int main(int argc, char **argv) {
    /* 128 independent multiply-add chains (16 AVX2 or 8 AVX-512 registers' worth), in a loop compilers vectorise */
    static float a[128];
    const float m = 1.0f - 1e-7f * (float)argc, c = 1e-9f * (float)argc;
    double best = 1e9;
    int i, j, k;
    (void)argv;
    for (j = 0; j < 128; ++j) a[j] = 1e-3f * (float)j;
    for (k = 0; k < 40; ++k) {
        double t0 = now();
        for (i = 0; i < 20000; ++i)
            for (j = 0; j < 128; ++j) a[j] = a[j] * m + c;
        t0 = now() - t0;
        if (t0 < best) best = t0;
    }
    printf("%%.4f %%g\n", 20000.0 * 128 / best * 1e-9, (double)a[7]);
    return 0;
}
"""


def compilers() -> list[str]:
    """The C compilers on the PATH among gcc and clang (and $CC), each once."""
    import shutil

    names = [os.environ["CC"]] if os.environ.get("CC") else []
    found = {}
    for name in [*names, "gcc", "clang"]:
        path = shutil.which(name)
        if path and os.path.realpath(path) not in found.values():
            found[name] = os.path.realpath(path)
    return list(found)


def fma_gmacs(cc: str) -> float:
    """This CPU's float32 multiply-add throughput (GMAC/s) as ``cc -O3`` with the native flags reaches it."""
    from lac.runtime.native import native_flags

    with tempfile.TemporaryDirectory(prefix="lac-fma-") as d:
        src, exe = Path(d) / "fma.c", Path(d) / "fma"
        src.write_text(FMA_LOOP % {})
        subprocess.run([cc, "-std=c99", "-O3", "-ffp-contract=fast", *native_flags(cc), str(src), "-o", str(exe)],
                       check=True)  # fmt: skip
        return float(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()[0])


def c_loop(c_path: Path, floats: int, rounds: int = 400, cc: str | None = None) -> tuple[float, float, float]:
    """(median us per lac_act call, min, median us to read ``floats`` floats) from a C program built by ``cc``
    (default: the native backend's compiler) with the native backend's flags."""
    from lac.runtime.native import find_compiler, native_flags

    cc = cc or find_compiler()
    with tempfile.TemporaryDirectory(prefix="lac-cloop-") as d:
        main = Path(d) / "loop.c"
        main.write_text(C_LOOP % {"header": c_path.with_suffix(".h").name, "floats": floats, "rounds": rounds})
        exe = Path(d) / "loop"
        # the native backend's flags (lac.runtime.native), as an executable
        subprocess.run(
            [
                cc,
                "-std=c99",
                "-O3",
                "-ffp-contract=fast",
                *native_flags(cc),
                "-I",
                str(c_path.parent),
                str(main),
                str(c_path),
                "-o",
                str(exe),
            ],
            check=True,
        )
        med, best, read = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()[:3]
    return float(med), float(best), float(read)


def tiny_run(root: Path) -> Path:
    from lac.config import make_config
    from lac.data.generate import generate
    from lac.export.artifact import export_policy
    from lac.export.c_export import export_c
    from lac.export.gate import ExportOptions
    from lac.run.train import train

    data = root / "data"
    generate("puzzle-3x3-play-v0", data, progress=False, episodes=3, val_episodes=1, episode_steps=120, workers=1)
    cfg = make_config(
        "tiny",
        env="puzzle-3x3-play-singletask-task1-v0",
        data_dir=str(data),
        steps=30,
        eval_episodes=0,
        log_every=10,
        checkpoint_every=30,
        progress=False,
        batch_size=32,
        actor_hidden=(256, 256),
    )
    run_dir = root / "lac-s"
    train(cfg, run_dir=run_dir, log=lambda *_: None)
    export_policy(run_dir, "onnx")
    export_policy(run_dir, "tflite")
    export_c(run_dir)
    export_c(run_dir, options=ExportOptions(quantize="int8", gate_episodes=1))
    return run_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", default=None)
    ap.add_argument("--iters", type=int, default=20000)
    args = ap.parse_args()
    import lac
    from lac.runtime.latency import machine_info, native_runner, onnx_runner, tflite_runner

    tmp = None
    if args.run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="lac-native-bench-")
        os.environ.setdefault("LAC_NATIVE_CACHE", str(Path(tmp.name) / "cache"))
        run_dir = tiny_run(Path(tmp.name))
        print(f"a LAC-S-shaped run trained 30 steps in {run_dir} (latency depends on shape, not weights)")
    else:
        run_dir = Path(args.run_dir)
    c_float, c_int8 = run_dir / "policy.c", run_dir / "policy.int8.c"
    c_meta = lac.load(c_float).metadata["c"]
    params, macs = c_meta["parameters"], c_meta["multiply_adds"]
    med, best, read = c_loop(c_float, params)
    med8, best8, _ = c_loop(c_int8, params)
    per_cc = {cc: (c_loop(c_float, params, cc=cc)[0], c_loop(c_int8, params, cc=cc)[0]) for cc in compilers()}
    gmacs = max(fma_gmacs(cc) for cc in per_cc)
    arith = macs / (gmacs * 1e3)  # us: the multiply-adds at this CPU's FMA throughput

    obs = np.random.default_rng(0).normal(size=(1, 55)).astype(np.float32)
    native = lac.load(c_float)
    ort = lac.load(run_dir / "policy.onnx")
    lite = lac.load(run_dir / "policy.tflite")
    native8 = lac.load(c_int8)
    raw_native = native_runner(c_float, (obs,))
    raw_ort = onnx_runner((run_dir / "policy.onnx").read_bytes(), (obs,))
    raw_lite = tflite_runner((run_dir / "policy.tflite").read_bytes(), (obs,))
    x = obs[0]
    x64 = x.astype(np.float64)
    names = [
        "native: lac_act through ctypes on bound buffers",
        "onnxruntime: session.run",
        "litert: set_tensor, invoke, get_tensor",
        "act native",
        "act native int8",
        "act onnxruntime",
        "act litert",
        "act native f64",
        "act onnxruntime f64",
        "act litert f64",
    ]
    calls = [
        raw_native,
        raw_ort,
        raw_lite,
        lambda: native.act(x),
        lambda: native8.act(x),
        lambda: ort.act(x),
        lambda: lite.act(x),
        lambda: native.act(x64),
        lambda: ort.act(x64),
        lambda: lite.act(x64),
    ]
    us = dict(zip(names, interleaved(calls, args.iters)))
    # the native backend's calls by themselves (no other engine between blocks to evict the weights): the Python
    # work around one lac_act call, against the C loop's call alone
    alone = dict(
        zip(
            ["act native (alone)", "act native int8 (alone)", "native: lac_act through ctypes (alone)"],
            interleaved([lambda: native.act(x), lambda: native8.act(x), raw_native], args.iters),
        )
    )
    us.update(alone)
    names += list(alone)
    m = machine_info()
    print(
        f"\n{m['cpu']} ({m['cores']} cores), batch 1, one thread; LAC-S ({params} parameters, "
        f"{4 * params / 1024:.0f} KiB float32)\n"
    )
    floor = max(read, arith)
    print(
        f"floors: memory {read:.2f} us (every weight read once from the cache that holds them between calls, "
        f"{4 * params / read / 1e3:.0f} GB/s); arithmetic {arith:.2f} us ({macs} "
        f"multiply-adds at {gmacs:.1f} GMAC/s, the best FMA loop here); the higher is the floor\n"
    )
    print("| path | us per action | vs C loop (float32) | vs the floor |")
    print("| --- | --- | --- | --- |")
    rows = [
        ("C loop, float32 (median; min %.2f)" % best, med),
        ("C loop, int8 (median; min %.2f)" % best8, med8),
        ("weights streamed once from cache, in C (the memory floor)", read),
        ("FMA throughput over the multiply-adds (the arithmetic floor)", arith),
    ]
    for cc, (f32, i8) in per_cc.items():
        rows += [(f"C loop, float32, {cc} -O3", f32), (f"C loop, int8, {cc} -O3", i8)]
    rows += [(n, us[n]) for n in names]
    for name, v in rows:
        print(f"| {name} | {v:.2f} | {v / med:.2f}x | {v / floor:.2f}x |")
    worst = max(f32 for f32, _ in per_cc.values())
    print(
        f"\nfloat32 C loop, slowest compiler: {worst / floor:.2f}x the floor ({worst / read:.2f}x memory, "
        f"{worst / arith:.2f}x arithmetic); int8 against float32: "
        + ", ".join(f"{cc} {i8 / f32:.2f}x" for cc, (f32, i8) in per_cc.items())
        + f"; Policy.act native minus its C loop: {us['act native'] - med:+.2f} us "
        f"(int8 {us['act native int8'] - med8:+.2f} us), timed alone {us['act native (alone)'] - med:+.2f} us "
        f"(int8 {us['act native int8 (alone)'] - med8:+.2f} us)"
    )
    print(
        f"Policy.act on native vs LiteRT's act: {us['act native'] / us['act litert']:.2f}x; "
        f"float64 costs native {us['act native f64'] - us['act native']:+.2f} us, onnxruntime "
        f"{us['act onnxruntime f64'] - us['act onnxruntime']:+.2f} us, "
        f"litert {us['act litert f64'] - us['act litert']:+.2f} us"
    )
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
