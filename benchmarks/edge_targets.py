"""The C actor on a Cortex-M4F: flash, RAM, stack and instructions per action, under QEMU's mps2-an386.

    python benchmarks/edge_targets.py [--clock-mhz 168]

For LAC-S and LAC-L (float32 in weight blocks of 64 and 16 outputs; the full int8 actor, whose dot products use the
DSP extension's smlad) and, for comparison,
the networks of FQL's one-step actor and of a 10-step flow actor ([512]x4 GELU MLPs over the observation
and the action-sized noise, plus the time for the flow's velocity field), each generated from an ONNX
graph of the shape (untrained: sizes and instruction counts depend on shape, not on the weights' values):

- flash: text + rodata of the actor's object file (arm-none-eabi-gcc -O3, Cortex-M4F hard float);
- RAM: its data + bss (none: the C actor has no global mutable state) and the stack ``lac_act`` used
  (measured: a painted region scanned after a call);
- instructions per action: counted under ``qemu-system-arm -icount shift=0`` (one virtual nanosecond per
  instruction) through SysTick, calibrated by a loop of known length; the 10-step flow is ten passes of
  its velocity network (the Euler update's few hundred instructions aside);
- time at ``--clock-mhz``, at one instruction per cycle: an estimate (a Cortex-M4's loads and
  floating-point multiply-adds take 1-3 cycles each, so real parts are slower by up to about 2x).

Fits an STM32F405 (1 MB flash, 192 KB RAM) when flash <= 1 MiB and stack + static RAM <= 192 KiB.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FLASH, RAM = 1024 * 1024, 192 * 1024
ACT = 5
OBS = 55  # puzzle-3x3


def reference_onnx(inputs: int, hidden: tuple) -> bytes:
    from lac.export.reference_actors import ReferenceSpec, build, to_onnx_bytes

    fn, example = build(ReferenceSpec("x", "x", "deterministic", hidden=hidden), inputs, ACT)
    return to_onnx_bytes(fn, example)


def measure(model: bytes, precision: str, block: int, work: Path) -> dict:
    from lac.export.c_actor import generate
    from lac.export.edge import build, parse_actions, run, sizes
    from lac.export.onnx_graph import read_graph

    work.mkdir(parents=True, exist_ok=True)
    # the int8 actor is calibrated on observations (untrained weights, normal draws: counts depend on shape)
    graph = read_graph(model)
    width = graph["width"][graph["inputs"][0]]
    cal = np.random.default_rng(1).normal(size=(1024, width)).astype(np.float32) if precision == "int8" else None
    src, hdr, info = generate(model, "policy.h", {}, precision=precision, block=block, calibration=cal)
    (work / "policy.c").write_text(src)
    (work / "policy.h").write_text(hdr)
    size = sizes(work / "policy.c", work, opt="-O3")
    obs = np.random.default_rng(0).normal(size=(1, info["obs_dim"])).astype(np.float32)
    exe = build("cortex-m4", work / "policy.c", obs, work / "m4", opt="-O3")
    _, _, extra = parse_actions(run("cortex-m4", exe), info["act_dim"])
    return {
        **size,
        "stack": extra["stack"],
        "instructions": extra["instructions"],
        "macs": info["multiply_adds"],
        "params": info["parameters"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clock-mhz", type=float, default=168.0)
    args = ap.parse_args()
    from lac.export.edge import missing

    need = missing("cortex-m4")
    if need:
        sys.exit(f"the Cortex-M4 target needs: apt-get install {' '.join(need)}")
    graphs = {
        "LAC-S [256]x2": reference_onnx(OBS, (256, 256)),
        "LAC-L [512]x4": reference_onnx(OBS, (512,) * 4),
        "FQL one-step actor [512]x4 (obs + noise)": reference_onnx(OBS + ACT, (512,) * 4),
        "flow velocity [512]x4 (obs + x + t)": reference_onnx(OBS + ACT + 1, (512,) * 4),
    }
    rows = []
    with tempfile.TemporaryDirectory(prefix="lac-edge-") as d:
        for name, model in graphs.items():
            for precision in ("float32", "int8"):
                for block in (64, 16):
                    if name.startswith(("FQL", "flow")) and block == 64:
                        continue  # the comparison runs at the Cortex-M's best block
                    if precision == "int8" and block == 64:
                        continue  # the int8 actor has no weight blocks (one row per output channel)
                    r = measure(model, precision, block, Path(d) / f"{len(rows)}")
                    rows.append((name, precision, block, r))
                    print(
                        f"measured {name} {precision} block {block}: {r['instructions']:.0f} instructions",
                        file=sys.stderr,
                        flush=True,
                    )
    lac_s = next(r for n, p, b, r in rows if n.startswith("LAC-S") and p == "float32" and b == 16)
    print(
        f"Cortex-M4F (mps2-an386 under QEMU), arm-none-eabi-gcc -O3; time at {args.clock_mhz:g} MHz and one "
        f"instruction per cycle (an estimate)\n"
    )
    print(
        "| actor | weights | block | parameters | flash KiB | static RAM | stack B | fits STM32F405 | "
        "instructions / action | per multiply-add | ms at %g MHz | vs LAC-S |" % args.clock_mhz
    )
    print("|" + " --- |" * 12)
    for name, precision, block, r in rows:
        fits = r["flash"] <= FLASH and r["ram"] + r["stack"] <= RAM
        ms = r["instructions"] / (args.clock_mhz * 1e3)
        blk = block if precision == "float32" else "-"
        print(
            f"| {name} | {precision} | {blk} | {r['params']:,} | {r['flash'] / 1024:.1f} | {r['ram']} | "
            f"{r['stack']} | {'yes' if fits else 'no (flash)'} | {r['instructions']:,.0f} | "
            f"{r['instructions'] / r['macs']:.2f} | {ms:.2f} | {r['instructions'] / lac_s['instructions']:.1f}x |"
        )
        if name.startswith("flow") and precision == "float32":
            ten = 10 * r["instructions"]
            print(
                f"| 10-step flow actor (10 x the velocity network) | {precision} | {block} | {r['params']:,} | "
                f"{r['flash'] / 1024:.1f} | {r['ram']} | {r['stack']} | {'yes' if fits else 'no (flash)'} | "
                f"{ten:,.0f} | {ten / (10 * r['macs']):.2f} | {ten / (args.clock_mhz * 1e3):.2f} | "
                f"{ten / lac_s['instructions']:.1f}x |"
            )


if __name__ == "__main__":
    main()
