"""The zoo: trained LAC artifacts shipped with the package, each with a card (``zoo:<env-task>/<preset>``).

A zoo entry is a folder ``<zoo>/<env-task>/<preset>/`` holding ``policy.onnx`` and ``card.json`` (what
trained it, how to reproduce it, its success over seeded episodes, its latency, size and parity) with the
same card as ``card.md``. ``lac zoo add RUN_DIR`` writes one from a run directory; ``lac zoo list`` prints
them; ``lac.load("zoo:puzzle-3x3-task1/lac-s")`` loads one with the base install. The zoo's folder is
``lac/runtime/zoo_entries/`` in the package, or ``$LAC_ZOO_DIR``.
"""

from __future__ import annotations

import json
import os
import platform
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from lac.runtime.compilers import cpu_identity, cpu_model_and_flags
from lac.runtime.errors import LoadError

PREFIX = "zoo:"


class ZooError(LoadError):
    """A zoo name that names no entry."""


def zoo_dir() -> Path:
    """Where the zoo lives: ``$LAC_ZOO_DIR``, else the package's own ``lac/runtime/zoo_entries``."""
    return Path(os.environ.get("LAC_ZOO_DIR") or Path(__file__).with_name("zoo_entries"))


def entries(root: Path | None = None) -> list[dict[str, Any]]:
    """Every entry's card, sorted by name (an entry is a folder with a card.json and a policy.onnx)."""
    root = zoo_dir() if root is None else Path(root)
    out = []
    for card in sorted(root.glob("*/*/card.json")):
        if (card.parent / "policy.onnx").exists():
            out.append(json.loads(card.read_text()))
    return out


def replay_platform() -> dict[str, str | None]:
    """Where a card's per-episode returns replay exactly: the CPU (its vendor, family and model: ONNX Runtime and
    MuJoCo pick their kernels by what it has: the puzzle card's first episode, made on one EPYC with AVX-512, parts on
    another, of family 26), its widest vector extension and the inference engine's and
    simulator's versions. Elsewhere an action can differ by a rounding (1e-7), and a closed-loop episode can part
    from the card's from there on."""

    flags = set(cpu_model_and_flags()[1].split())
    simd = next((v for v in ("avx512f", "avx2", "avx", "asimd", "neon") if v in flags), None)
    out: dict[str, str | None] = {"machine": platform.machine(), "cpu": cpu_identity(), "simd": simd}
    for pkg in ("onnxruntime", "mujoco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def resolve(name: str, root: Path | None = None) -> Path:
    """``zoo:<env-task>/<preset>`` (or without the prefix) -> the entry's ``policy.onnx``."""
    root = zoo_dir() if root is None else Path(root)
    key = name[len(PREFIX) :] if name.startswith(PREFIX) else name
    path = root / key / "policy.onnx"
    if "/" not in key or not path.exists():
        known = ", ".join(f"{PREFIX}{e['name']}" for e in entries(root)) or "none yet"
        raise ZooError(f"no zoo entry {name!r} in {root} (entries: {known})")
    return path
