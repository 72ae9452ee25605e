"""The equality check of a refactor: train every preset a few steps on tiny OGBench data, resume one, train two seeds
as one stacked state, fine-tune one online, and export one run to ONNX, C and int8 C with the clock frozen and the
run at a fixed path; print a sha256 per train state and per exported file. Run it at two commits (a worktree of the
older one on PYTHONPATH) into the same WORK folder; the same lines mean the same behaviour, leaf for leaf and byte
for byte. Both export the same run, the first call's (a run's metadata records its path and start time, which an
artifact's description carries), so the exports compare the exporters alone:

    PYTHONPATH=OLD_TREE python -P tests/state_digest.py /tmp/digest before
    PYTHONPATH=NEW_TREE python -P tests/state_digest.py /tmp/digest after
    diff /tmp/digest/before.txt /tmp/digest/after.txt

``--exports-only`` skips the training (the export source must exist).
"""

from __future__ import annotations

import hashlib
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

ENV = "puzzle-3x3-play-singletask-task1-v0"


def state_digest(state) -> str:
    """sha256 over every leaf's path and bytes."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        h.update(jax.tree_util.keystr(path).encode())
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()[:16]


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def main(work: Path, label: str, train_too: bool = True) -> list[str]:
    from lac.config import PRESETS, make_config
    from lac.data.generate import generate
    from lac.run.train import restore, train

    try:
        from lac.run.multiseed import train_seeds
    except ImportError:  # (before the rename)
        from lac.run.seeds import train_seeds
    try:
        from lac.run.finetune import finetune
    except ImportError:  # (before the move)
        from lac.run.online import finetune

    data, out, source = work / "data", work / label, work / "export-source"
    if not train_too:
        lines = exports(source, work / "export-run")
        (work / f"{label}.txt").write_text("\n".join(lines) + "\n")
        return lines
    if not (data / "puzzle-3x3-play-v0.npz").exists():
        generate("puzzle-3x3-play-v0", data, progress=False, episodes=3, val_episodes=1, episode_steps=120, workers=2)
    shutil.rmtree(out, ignore_errors=True)
    quiet = lambda *_: None  # noqa: E731
    base = dict(env=ENV, data_dir=str(data), steps=12, eval_episodes=0, log_every=6, checkpoint_every=6,
                progress=False, batch_size=16, seed=3)  # fmt: skip
    lines = []
    for preset in PRESETS:
        kw = {"critic_blocks": 2} if PRESETS[preset].get("critic", "resmlp") == "resmlp" else {}
        train(make_config(preset, **base, **kw), run_dir=out / preset, log=quiet)
        lines.append(f"{preset} {state_digest(restore(out / preset, make_env=False)[1])}")
    train(run_dir=out / "tiny", resume=True, steps=18, log=quiet)
    lines.append(f"tiny resumed to 18 {state_digest(restore(out / 'tiny', make_env=False)[1])}")
    train_seeds(make_config("tiny", **base), [0, 1], run_dirs=[out / "seeds0", out / "seeds1"], log=quiet)
    lines += [f"tiny seeds-together {s} {state_digest(restore(out / f'seeds{s}', make_env=False)[1])}" for s in (0, 1)]
    finetune(out / "tiny", 8, out / "tiny-online", settings={"eval_episodes": 0}, log=quiet)
    lines.append(f"tiny fine-tuned 8 online {state_digest(restore(out / 'tiny-online', make_env=False)[1])}")
    if not source.exists():  # the first call's run is every call's export source
        shutil.copytree(out / "tiny", source)
    lines += exports(source, work / "export-run")
    (work / f"{label}.txt").write_text("\n".join(lines) + "\n")
    return lines


def exports(run: Path, fixed: Path) -> list[str]:
    """The run's artifacts, exported from a copy at a fixed path with the clock frozen (their metadata record both)."""
    from lac.export.artifact import export_policy
    from lac.export.c_export import export_c
    from lac.export.gate import ExportOptions

    shutil.rmtree(fixed, ignore_errors=True)
    shutil.copytree(run, fixed, ignore=shutil.ignore_patterns("policy*"))
    real_time, real_gmtime = time.time, time.gmtime
    time.time = lambda: 1.8e9
    time.gmtime = lambda *a: real_gmtime(*(a or (1.8e9,)))
    try:
        onnx, _ = export_policy(fixed, "onnx")
        c, _ = export_c(fixed)
        c8, _ = export_c(fixed, options=ExportOptions(quantize="int8", gate_episodes=1))
    finally:
        time.time, time.gmtime = real_time, real_gmtime
    return [f"export {p.name} {file_digest(p)}" for p in (onnx, c, c.with_suffix(".h"), c8)]


if __name__ == "__main__":
    print("\n".join(main(Path(sys.argv[1]), sys.argv[2], train_too="--exports-only" not in sys.argv[3:])))
