"""Fine-tuning a finished run online (``lac finetune``): its checks, and the new run directory staged whole from
the run's records and last checkpoint, then trained as a resumed run (lac.run.train; the online phase is
lac.run.online's buffer, mixed sampler and collector)."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from lac.config import Config
from lac.core.atomic import atomic_write_text, fsync_dir
from lac.run import checkpoint
from lac.run.build import resumed_config
from lac.run.errors import OnlineError, RunDirError
from lac.run.records import load_config
from lac.run.rundir import RunDir, step_of
from lac.run.train import train
from lac.runtime.zoo import resolve as zoo_resolve


def finetune(
    run_dir: str | Path,
    online_steps: int,
    out_dir: str | Path | None = None,
    settings: dict | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Fine-tune a finished run online for ``online_steps`` more steps in a new run directory (default
    ``RUN_DIR-online<N>``), which starts as a copy of the run's records and last checkpoint with the fine-tune's
    whole plan in its config (``settings``: its exploration, buffer, sampling and bookkeeping), then trains as a
    resumed run; the original run is left as it was. The new directory appears whole (`_stage`), so a kill at
    any instant leaves no directory or one that ``lac train --resume`` continues online. Returns its summary."""
    src = _finetunable(run_dir)
    cfg = load_config(src)
    if online_steps < 1:
        raise OnlineError("--online-steps must be >= 1")
    found = RunDir(src).checkpoints()
    last = step_of(found[-1]) if found else 0
    if last < cfg.total_steps:
        raise RunDirError(
            f"{src} has trained {last} of its {cfg.total_steps} steps: finish it first (lac train --resume {src})"
        )
    out = Path(out_dir) if out_dir is not None else src.parent / f"{src.name}-online{online_steps}"
    if RunDir(out).is_run():
        raise RunDirError(f"{out} already holds a run; continue it with lac train --resume {out}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RunDirError(
            f"{out} exists and is not a run directory (no config.json): remove it or pick another --run-dir"
        )
    plan = resumed_config(cfg, src, {**(settings or {}), "online_steps": cfg.online_steps + online_steps}).validate()
    meta = RunDir(src).metadata()
    meta["finetuned_from"] = {
        "run_dir": str(src.resolve()),
        "checkpoint": found[-1].name,
        "step": last,
        "sha256": checkpoint.digest(found[-1]),
    }
    _stage(src, out, found[-1], plan, meta)
    log(f"fine-tuning {src} (step {last}) online for {online_steps} steps in {out}")
    return train(run_dir=out, resume=True, log=log)


def _stage(src: Path, out: Path, ckpt: Path, plan: Config, meta: dict) -> None:
    """Build the fine-tune's run directory under a hidden name beside ``out`` (its plan, the source's records, its
    metadata, the starting checkpoint and any online buffer of that step), then rename it into place: ``out`` never
    exists half-made, and never as a finished offline run. A staging left by a kill is started again."""
    staging = out.parent / f".{out.name}.staging"
    if staging.exists():
        shutil.rmtree(staging)
    old, new = RunDir(src), RunDir(staging)
    new.checkpoints_dir.mkdir(parents=True)
    for a, b in ((old.metrics_file, new.metrics_file), (old.eval_file, new.eval_file)):
        if a.exists():
            shutil.copyfile(a, b)
    shutil.copyfile(ckpt, new.checkpoints_dir / ckpt.name)
    buffer = old.buffer(step_of(ckpt))
    if buffer.exists():  # a run fine-tuned before: its buffer goes on
        shutil.copyfile(buffer, new.checkpoints_dir / buffer.name)
    atomic_write_text(new.metadata_file, json.dumps(meta, indent=2) + "\n")
    atomic_write_text(new.config_file, plan.to_json() + "\n")
    os.replace(staging, out)  # (onto nothing, or onto an empty directory)
    fsync_dir(out.parent)


def _finetunable(run_dir: str | Path) -> Path:
    """``run_dir`` as a path, or an error that says why a zoo entry or an exported policy cannot be fine-tuned (they
    keep the actor alone; fine-tuning continues the critic too) and how to get a run that can."""
    text, path = str(run_dir), Path(run_dir)
    if text.startswith("zoo:"):
        card = zoo_resolve(text).with_name("card.json")  # (an unknown name: the zoo's error, naming its entries)
    elif path.is_file():
        card = path.with_name("card.json")
        if not card.exists():
            raise OnlineError(
                f"{text} is an exported policy: it holds the actor alone, and fine-tuning continues the critic, the "
                f"targets and the optimisers too. Fine-tune the run directory it was exported from"
            )
    elif (path / "card.json").exists():
        card = path / "card.json"
    else:
        return path
    command = json.loads(card.read_text()).get("reproduce")
    raise OnlineError(
        f"{text} is a zoo entry: it ships the actor alone (the critic was set aside after training), and fine-tuning "
        f"continues the critic, the targets and the optimisers too. Train its run again, then fine-tune that"
        + (f": {command}" if command else "")
    )
