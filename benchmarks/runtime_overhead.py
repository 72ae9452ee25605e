"""Per-call cost of ``policy.act`` at batch 1 against raw engine calls on the same model, one process.

    python benchmarks/runtime_overhead.py POLICY.onnx [POLICY.tflite ...] [--iters 20000]

For each artifact, medians (us per call) over blocks of 50 calls that alternate the variants block
by block (so drift of a shared machine hits them alike, while each block runs with its own engine's
weights in cache, as a control loop would):

- ``public``: the engine's documented call with a fresh input (ONNX Runtime ``session.run``;
  LiteRT ``set_tensor`` / ``invoke`` / ``get_tensor``);
- ``raw``: the fastest way found to run the engine on one observation and get a new action array
  back, with no checks: copy into a preallocated input, ONNX Runtime's C-level
  ``run_with_iobinding`` / LiteRT's raw ``Invoke``, copy the output out;
- ``act f32``: ``policy.act`` on a float32 observation (all input checks on);
- ``act f64``: ``policy.act`` on a float64 observation (converted);
- ``raw+lock``: the raw path behind a ``threading.Lock`` (the other way to share one engine
  between threads), against ``raw via tls`` (the raw path looked up per thread, which act uses).

The ratio printed is ``act f32 / raw``.
"""

import argparse
import threading
import time

import numpy as np

import lac


def interleaved(calls, iters, block=50):
    """Median per-call microseconds of each callable, over blocks of ``block`` calls taken in turn."""
    clock = time.perf_counter_ns
    for _ in range(500):
        for c in calls:
            c()
    rounds = max(1, iters // block)
    times = np.empty((rounds, len(calls)))
    for i in range(rounds):
        for j, c in enumerate(calls):
            t0 = clock()
            for _ in range(block):
                c()
            times[i, j] = (clock() - t0) / block
    return np.median(times, axis=0) / 1e3


def raw_paths(policy, x32):
    """(public, raw) callables on fresh engine objects of the policy's own model."""
    backend = policy._backend
    xb = x32[None]
    if backend.name == "onnxruntime":
        import onnxruntime as ort

        sess = backend.session
        public = lambda: sess.run([backend.output_name], {backend.input_name: xb})[0]  # noqa: E731
        xin, yout = np.zeros_like(xb), np.zeros((1, policy.action_space.shape[0]), np.float32)
        binding = sess.io_binding()
        binding.bind_ortvalue_input(backend.input_name, ort.OrtValue.ortvalue_from_numpy(xin))
        binding.bind_ortvalue_output(backend.output_name, ort.OrtValue.ortvalue_from_numpy(yout))
        if backend.check_name:
            binding.bind_output(backend.check_name)
        run, cb, opts, x0, y0 = sess._sess.run_with_iobinding, binding._iobinding, ort.RunOptions(), xin[0], yout[0]

        def raw():
            np.copyto(x0, x32)
            run(cb, opts)
            return y0.copy()

        raw._keep = binding
        return public, raw
    interp = backend._new()
    i = interp.get_input_details()[0]["index"]
    o = interp.get_output_details()[backend._action_pos]["index"]

    def public():
        interp.set_tensor(i, xb)
        interp.invoke()
        return interp.get_tensor(o)

    fast = backend._new()
    x0 = fast.tensor(fast.get_input_details()[0]["index"])()[0]
    y0 = fast.tensor(fast.get_output_details()[backend._action_pos]["index"])()[0]
    invoke = fast._interpreter.Invoke

    def raw():
        np.copyto(x0, x32)
        invoke()
        return y0.copy()

    raw._keep = fast
    return public, raw


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="+")
    p.add_argument("--iters", type=int, default=20_000)
    args = p.parse_args()
    cols = ["public", "raw", "act f32", "act f64", "raw via tls", "raw+lock"]
    print(f"{'artifact':32s} {'backend':12s} " + " ".join(f"{c:>11s}" for c in cols) + f" {'act/raw':>8s}")
    for path in args.policies:
        policy = lac.load(path)
        x32 = np.random.default_rng(0).normal(size=policy.observation_space.shape).astype(np.float32)
        x64 = x32.astype(np.float64)
        public, raw = raw_paths(policy, x32)
        np.testing.assert_allclose(raw(), policy.act(x32), atol=1e-6)
        tls = threading.local()
        tls.raw = raw
        lock = threading.Lock()

        def via_tls(tls=tls):
            return tls.raw()

        def with_lock(lock=lock, raw=raw):
            with lock:
                return raw()

        med = interleaved(
            [public, raw, lambda p=policy, x=x32: p.act(x), lambda p=policy, x=x64: p.act(x), via_tls, with_lock],
            args.iters,
        )
        print(
            f"{str(path)[-32:]:32s} {policy.backend:12s} "
            + " ".join(f"{m:11.2f}" for m in med)
            + f" {med[2] / med[1]:8.2f}"
        )


if __name__ == "__main__":
    main()
