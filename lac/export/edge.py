"""Build and run a generated C actor on the edge targets: the host, aarch64 Linux (QEMU user mode) and a
Cortex-M4F microcontroller (bare metal, newlib with semihosting, QEMU's mps2-an386 board).

Each target runs a harness with the observations compiled in and prints every action as the hex bits of
its float32 entries, so a caller compares them exactly with another engine's. On the Cortex-M4 the
harness also measures the stack used by ``lac_act`` (a painted region, scanned after the call) and,
under ``qemu-system-arm -icount shift=0`` (one virtual nanosecond per instruction), the instructions per
action through SysTick, calibrated against a loop of known instruction count.

The toolchains are Debian packages; `missing` names the ones a target lacks.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lac.core.errors import UserError


@dataclass(frozen=True)
class Target:
    name: str
    compiler: str
    runner: tuple  # command prefix to run the binary (empty: run it directly)
    packages: dict  # tool -> Debian package


TARGETS = {
    "host": Target("host", "cc", (), {"cc": "gcc"}),
    "aarch64": Target(
        "aarch64",
        "aarch64-linux-gnu-gcc",
        ("qemu-aarch64",),
        {"aarch64-linux-gnu-gcc": "gcc-aarch64-linux-gnu", "qemu-aarch64": "qemu-user"},
    ),
    "cortex-m4": Target(
        "cortex-m4",
        "arm-none-eabi-gcc",
        (
            "qemu-system-arm",
            "-M",
            "mps2-an386",
            "-nographic",
            "-monitor",
            "none",
            "-serial",
            "none",
            "-semihosting-config",
            "enable=on,target=native",
            "-icount",
            "shift=0",
            "-kernel",
        ),
        {"arm-none-eabi-gcc": "gcc-arm-none-eabi", "qemu-system-arm": "qemu-system-arm"},
    ),
}
M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
NEWLIB_PACKAGE = "libnewlib-arm-none-eabi"


class EdgeError(UserError):
    pass


def missing(target: str) -> list[str]:
    """The Debian packages a target needs and this machine lacks (empty: it can build and run)."""
    t = TARGETS[target]
    need = [pkg for tool, pkg in t.packages.items() if shutil.which(tool) is None]
    if target == "cortex-m4" and shutil.which("arm-none-eabi-gcc") is not None and not _has_newlib():
        need.append(NEWLIB_PACKAGE)
    return need


def _has_newlib() -> bool:
    res = subprocess.run(
        ["arm-none-eabi-gcc", *M4_FLAGS, "-print-file-name=librdimon.a"], capture_output=True, text=True
    )
    return res.returncode == 0 and Path(res.stdout.strip()).is_absolute() and Path(res.stdout.strip()).exists()


def _floats(name: str, values: np.ndarray) -> str:
    flat = np.ascontiguousarray(values, np.float32).reshape(-1).view(np.uint32)
    rows = [", ".join(f"0x{v:08x}u" for v in flat[i : i + 8]) for i in range(0, len(flat), 8)]
    return f"static const uint32_t {name}[{len(flat)}] = {{\n    " + ",\n    ".join(rows) + "\n};\n"


def harness(obs: np.ndarray, header: str, measure: bool = False) -> str:
    """C ``main``: ``lac_act`` on each observation, one line per action of hex float bits (``rc bits...``).

    With ``measure`` (the Cortex-M4 build) it also prints ``stack <bytes>``, ``calibration <instructions>
    <ticks>`` and ``ticks <per action>`` lines.
    """
    obs = np.ascontiguousarray(obs, np.float32)
    n = len(obs)
    m4 = ""
    if measure:
        m4 = """
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
static uint32_t ticks_between(uint32_t a, uint32_t b) { return (a - b) & 0x00ffffffu; }  /* SysTick counts down */
static void measure(const float *obs, float *action) {
    uint32_t a, b, n = 200000u, best = 0xffffffffu;
    int k;
    volatile uint32_t *lo;
    volatile uint32_t *p;
    uint32_t sp_mark;
    SYST_RVR = 0x00ffffffu; SYST_CVR = 0u; SYST_CSR = 5u;  /* processor clock, no interrupt */
    a = SYST_CVR;
    __asm volatile("1: subs %0, %0, #1\\n\\tbne 1b" : "+r"(n) : : "cc");  /* 2 instructions x 200000 */
    b = SYST_CVR;
    printf("calibration 400000 %lu\\n", (unsigned long)ticks_between(a, b));
    for (k = 0; k < 3; ++k) {
        uint32_t t;
        SYST_CVR = 0u;
        a = SYST_CVR;
        lac_act(obs, action);
        b = SYST_CVR;
        t = ticks_between(a, b);
        if (t < best) best = t;
    }
    printf("ticks %lu\\n", (unsigned long)best);
    /* the stack lac_act uses: paint 32 KiB below this frame, call, find the deepest word changed (so at most
       32 KiB can be seen; the actors here use 2-5 KiB) */
    lo = (volatile uint32_t *)((char *)&sp_mark - 32768);
    for (p = lo; p < (volatile uint32_t *)((char *)&sp_mark - 256); ++p) *p = 0xa5a5a5a5u;
    lac_act(obs, action);
    for (p = lo; p < (volatile uint32_t *)((char *)&sp_mark - 256) && *p == 0xa5a5a5a5u; ++p) {}
    printf("stack %lu\\n", (unsigned long)((char *)&sp_mark - (char *)p));
}
"""
    return f"""\
#include <stdio.h>
#include <stdint.h>
#include <string.h>
#include "{header}"

{_floats("OBS", obs)}
{m4}
int main(void) {{
    float obs[LAC_OBS_DIM], action[LAC_ACT_DIM];
    int r, j;
    for (r = 0; r < {n}; ++r) {{
        int rc;
        memcpy(obs, &OBS[r * LAC_OBS_DIM], sizeof obs);
        rc = lac_act(obs, action);
        printf("%d", rc);
        for (j = 0; j < LAC_ACT_DIM; ++j) {{
            uint32_t u;
            memcpy(&u, &action[j], sizeof u);
            printf(" %08lx", (unsigned long)u);
        }}
        printf("\\n");
    }}
{"    measure(&OBS[0], action);" if measure else ""}
    return 0;
}}
"""


_M4_STARTUP = r"""
/* Cortex-M4F start-up for QEMU's mps2-an386: vector table, .bss, the FPU, semihosting, main. */
#include <stdint.h>
#include <stdlib.h>
extern uint32_t __bss_start__, __bss_end__, __stack_top;
extern int main(void);
extern void initialise_monitor_handles(void);
void Reset_Handler(void);
static void Fault_Handler(void) { exit(3); }
__attribute__((section(".isr_vector"), used)) static const void *vectors[16] = {
    &__stack_top, (void *)Reset_Handler, (void *)Fault_Handler, (void *)Fault_Handler, (void *)Fault_Handler,
    (void *)Fault_Handler, (void *)Fault_Handler, 0, 0, 0, 0, (void *)Fault_Handler, 0, 0, (void *)Fault_Handler,
    (void *)Fault_Handler};
void _init(void) {}
void _fini(void) {}
void Reset_Handler(void) {
    uint32_t *p;
    for (p = &__bss_start__; p < &__bss_end__; ++p) *p = 0;
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;  /* CPACR: CP10 and CP11 full access (the FPU) */
    __asm volatile("dsb\n\tisb");
    initialise_monitor_handles();
    exit(main());
}
"""

_M4_LINKER = """
MEMORY {
  FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 4M
  RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 4M
}
ENTRY(Reset_Handler)
SECTIONS {
  .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
  .text : { *(.text*) *(.init) *(.fini) } > FLASH
  .rodata : { *(.rodata*) } > FLASH
  .ARM.exidx : { *(.ARM.exidx*) } > FLASH
  .data : { *(.data*) } > RAM
  .bss : { . = ALIGN(4); __bss_start__ = .; *(.bss*) *(COMMON) . = ALIGN(4); __bss_end__ = .; } > RAM
  . = ALIGN(8);
  end = .;
  _end = .;
  __stack_top = ORIGIN(RAM) + LENGTH(RAM);
}
"""


def build(target: str, c_path: Path, obs: np.ndarray, work: Path, opt: str = "-O2") -> Path:
    """Compile the actor ``c_path`` (its header beside it) with the harness for ``target``; the binary's path."""
    need = missing(target)
    if need:
        raise EdgeError(f"the {target} target needs {', '.join(need)}: apt-get install {' '.join(need)}")
    t = TARGETS[target]
    c_path = Path(c_path)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    header = next(ln.split('"')[1] for ln in c_path.read_text().splitlines() if ln.startswith('#include "'))
    main_c = work / "harness.c"
    main_c.write_text(harness(obs, header, measure=target == "cortex-m4"))
    exe = work / f"actor-{target}"
    common = ["-std=c99", opt, "-ffp-contract=fast", "-I", str(c_path.parent)]
    if target == "host":
        cmd = [t.compiler, *common, str(main_c), str(c_path), "-o", str(exe)]
    elif target == "aarch64":
        cmd = [t.compiler, *common, "-static", str(main_c), str(c_path), "-o", str(exe)]
    else:
        (work / "startup.c").write_text(_M4_STARTUP)
        (work / "mps2.ld").write_text(_M4_LINKER)
        cmd = [
            t.compiler,
            *M4_FLAGS,
            *common,
            "--specs=rdimon.specs",
            "-nostartfiles",
            "-T",
            str(work / "mps2.ld"),
            str(work / "startup.c"),
            str(main_c),
            str(c_path),
            "-o",
            str(exe),
        ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise EdgeError(f"building for {target} failed ({' '.join(cmd[:1])}): {res.stderr.strip()[:800]}")
    return exe


def run(target: str, exe: Path, timeout: float = 600) -> str:
    t = TARGETS[target]
    res = subprocess.run([*t.runner, str(exe)], capture_output=True, text=True, timeout=timeout)
    if res.returncode != 0:
        raise EdgeError(f"{target} run of {exe} exited {res.returncode}: {(res.stderr or res.stdout).strip()[:500]}")
    return res.stdout


def parse_actions(stdout: str, act_dim: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(return codes, actions float32, measurements)`` from a harness's output."""
    codes: list[int] = []
    rows: list[list[int]] = []
    extra: dict[str, Any] = {}  # stack, ticks: int; calibration: (instructions, ticks); derived counts: float
    for line in stdout.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] in ("stack", "ticks"):
            extra[parts[0]] = int(parts[1])
        elif parts[0] == "calibration":
            extra["calibration"] = (int(parts[1]), int(parts[2]))
        else:
            codes.append(int(parts[0]))
            rows.append([int(p, 16) for p in parts[1 : 1 + act_dim]])
    actions = np.asarray(rows, np.uint32).view(np.float32).reshape(len(rows), act_dim)
    if "ticks" in extra and "calibration" in extra:
        instructions, ticks = extra["calibration"]
        extra["instructions_per_tick"] = instructions / max(ticks, 1)
        extra["instructions"] = extra["ticks"] * extra["instructions_per_tick"]
    return np.asarray(codes), actions, extra


def sizes(c_path: Path, work: Path, opt: str = "-O2") -> dict:
    """Flash (text + rodata) and static RAM (data + bss) of the actor's object file for the Cortex-M4F."""
    need = missing("cortex-m4")
    if need:
        raise EdgeError(f"the cortex-m4 target needs {', '.join(need)}: apt-get install {' '.join(need)}")
    obj = Path(work) / "policy-m4.o"
    res = subprocess.run(
        ["arm-none-eabi-gcc", *M4_FLAGS, "-std=c99", opt, "-ffp-contract=fast", "-c", str(c_path), "-o", str(obj)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        raise EdgeError(f"compiling {c_path} for the Cortex-M4F failed: {res.stderr.strip()[:500]}")
    out = subprocess.run(["arm-none-eabi-size", "-A", str(obj)], capture_output=True, text=True, check=True).stdout
    sec: dict[str, int] = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sec[parts[0]] = sec.get(parts[0], 0) + int(parts[1])
    pick = lambda pre: sum(v for k, v in sec.items() if k.startswith(pre))  # noqa: E731
    return {
        "text": pick(".text"),
        "rodata": pick(".rodata"),
        "data": pick(".data"),
        "bss": pick(".bss"),
        "flash": pick(".text") + pick(".rodata") + pick(".data"),
        "ram": pick(".data") + pick(".bss"),
    }


__all__ = ["TARGETS", "EdgeError", "build", "harness", "missing", "parse_actions", "run", "sizes"]
