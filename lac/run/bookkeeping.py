"""A run's bookkeeping around its gradient steps: resume, its records (config, metadata with one entry per
training segment, logs, evaluations, summary), checkpoints and the divergence guard."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from pathlib import Path

import jax

from lac import __version__
from lac.algo.agent import TrainState
from lac.core.atomic import atomic_write_text
from lac.core.evaluate import evaluate
from lac.core.procs import source_commit
from lac.data.dataset import NStepSampler
from lac.data.user_data import to_env_action
from lac.run import checkpoint, online
from lac.run.build import Run
from lac.run.errors import DivergenceError, OnlineError, RunDirError
from lac.run.records import final_return, final_score, plot_curves, truncate_jsonl
from lac.run.rundir import RunDir, list_checkpoints
from lac.run.tracking import Trackers
from lac.runtime.compilers import cpu_identity


def training_segment(run_dir: Path, start: int) -> dict:
    """Where and how one start or resume of a run trained: a run's metadata keeps one entry per segment
    (``engine`` and ``sweep_id``: the sweep engine and sweep directory that launched it, as ``lac sweep`` sets
    ``LAC_SWEEP_ENGINE`` and ``LAC_SWEEP_ID``; None otherwise)."""
    return {
        "from_step": int(start),
        "run_dir": str(Path(run_dir).resolve()),
        "host": socket.gethostname(),
        "engine": os.environ.get("LAC_SWEEP_ENGINE") or None,
        "sweep_id": os.environ.get("LAC_SWEEP_ID") or None,
        "lac_version": __version__,
        "device": str(jax.devices()[0]),
        "cpu": cpu_identity(),  # a step's cost (steps_per_sec) is this CPU's
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source_commit": source_commit(),
    }


class Bookkeeping:
    """Everything around the gradient steps of one run: resume, the run's records, logs, evaluations,
    checkpoints, the divergence guard and the summary."""

    def __init__(self, run: Run, run_dir: Path, sampler: NStepSampler, log) -> None:
        self.run, self.cfg, self.run_dir, self.sampler, self.log = run, run.cfg, run_dir, sampler, log
        self.dir = RunDir(run_dir)  # its files' names
        self.ckpt_dir = self.dir.checkpoints_dir
        self.evals: list[dict] = []
        self.wall_before = 0.0
        self.host_policy = run.agent.host_policy()
        self.batched_policy = lambda: run.agent.host_policy(batched=True)  # (eval_envs > 1)
        self.eval_envs = [run.env] if run.env is not None else []
        self.eval_episodes = self.cfg.eval_episodes if run.env is not None else 0
        self.space = run.metadata["action_space"] or {"low": -1.0, "high": 1.0}
        self.saver = checkpoint.BackgroundSaver()  # offline checkpoints are written while training goes on
        self.online, self.online_saved = None, None  # the online collector (from the first online step) and its save
        self.batches = sampler  # what the online phase draws from (offline and online together)
        self.trackers = Trackers("", run_dir, 0)  # (opened at record_start, when the start step is known)

    def online_phase(self):
        """The online collector (built at the first online step): its environment, buffer and batches."""
        if self.online is None:
            if self.run.env is None:
                raise OnlineError(
                    f"fine-tuning online needs an environment; {self.cfg.dataset} names none (give --eval-env ID)"
                )
            data = self.run.train_data
            buffer = online.OnlineBuffer(self.cfg.online_buffer_size, data.obs_dim, data.act_dim)
            self.online = online.OnlineCollector(self.run.agent, self.cfg, self.run.new_env(), buffer, self.space)
            self.batches = online.MixedSampler(self.sampler, buffer, half=self.cfg.online_sampling == "half")
            if self.online_saved is not None:
                online.load_buffer(self.ckpt_dir, self.online_saved["buffer"], buffer)
                self.online.set_state(self.online_saved["collector"])
        return self.online

    def resume(self, state: TrainState, checkpoint_file: str | Path | None) -> tuple[TrainState, int]:
        """The state and step to continue from (the named checkpoint, else the latest; none: step 0); the logs
        are cut back to that step."""
        if checkpoint_file is not None:
            found = _from_checkpoint(Path(checkpoint_file), self.ckpt_dir, state)
        else:
            found = checkpoint.latest(self.ckpt_dir, state)
        start, self.online_saved = 0, None
        if found is not None:
            state, extra, start, path = found
            self.online_saved = extra.get("online")
            self.sampler.set_state(extra["sampler"])
            self.evals = extra["evals"]
            self.wall_before = extra.get("wall_seconds", 0.0)
            self.log(f"resuming {self.run_dir} from {path.name} (step {start})")
        else:
            self.log(f"no checkpoint in {self.ckpt_dir}: starting {self.run_dir} from step 0")
        truncate_jsonl(self.dir.metrics_file, start)
        # the evaluations are the checkpoint's: one made at its step after it was written (the offline policy's,
        # before the first online step) is made again, and must not be there twice
        atomic_write_text(self.dir.eval_file, "".join(json.dumps(e) + "\n" for e in self.evals))
        return state, start

    def record_start(self, before: dict, start: int) -> None:
        """config.json and metadata.json (with this segment in its history), and the run's one-line summary."""
        cfg, run, agent = self.cfg, self.run, self.run.agent
        data = run.metadata.get("dataset_sha256")
        if before.get("dataset_sha256") not in (None, data):
            self.log(
                f"note: {self.run_dir} trained before on a dataset file with sha256 {before['dataset_sha256'][:12]}... "
                f"and goes on with {f'{data[:12]}...' if data else 'a file without a digest'} (each segment of its "
                "metadata's history names its file)"
            )
        segment = {**training_segment(self.run_dir, start), "dataset_sha256": data}
        run.metadata["history"] = [*before.get("history", []), segment]
        if "finetuned_from" in before:  # (lac finetune): the offline run it continues
            run.metadata["finetuned_from"] = before["finetuned_from"]
        self.trackers = Trackers(cfg.log_to, self.run_dir, start, dataclasses.asdict(cfg), self.log)
        atomic_write_text(self.dir.config_file, cfg.to_json() + "\n")
        atomic_write_text(self.dir.metadata_file, json.dumps(run.metadata, indent=2) + "\n")
        counts = run.metadata["param_counts"]
        self.log(
            f"run {self.run_dir}: critic {counts['critic']:,} params ({cfg.critic}, {cfg.critic_loss}, "
            f"x{cfg.critic_ensemble}), {cfg.family} actor {counts['actor']:,} params {list(cfg.actor_hidden)}; "
            f"support [{agent.v_min:g}, {agent.v_max:g}] x {cfg.num_atoms}, reward scale "
            f"{run.metadata['reward_scale']:g}, gamma {cfg.gamma}, n {cfg.n_step}, alpha {cfg.alpha} "
            f"({cfg.actor_loss}); device {jax.devices()[0]}"
        )
        if cfg.eval_episodes and run.env is None:
            self.log(
                f"no evaluation environment for {cfg.dataset}: training without evaluation (give --eval-env ID, "
                f"a registered Gymnasium id, to evaluate)"
            )

    def clock(self, start: int) -> None:
        self.t0 = time.time()
        self.t_log, self.s_log = self.t0, start

    def log_metrics(self, state: TrainState, info: dict, step: int, bar) -> None:
        """One row of metrics.jsonl: the step's diagnostics (one transfer from the device) and the rate."""
        self.check_finite(state)
        now = time.time()
        rec = {
            "step": step,
            **{k: float(v) for k, v in jax.device_get(info).items()},
            **(self.online.summary() if self.online is not None else {}),
            "steps_per_sec": (step - self.s_log) / max(now - self.t_log, 1e-9),
            "wall_seconds": self.wall_before + now - self.t0,
        }
        self.t_log, self.s_log = now, step
        with open(self.dir.metrics_file, "a") as f:
            f.write(json.dumps(rec) + "\n")
        self.trackers.metrics(step, rec)
        if bar is not None:
            bar.set_postfix(
                critic=f"{rec['critic_loss']:.4g}", actor=f"{rec['actor_loss']:.4g}", q=f"{rec['q_mean']:.4g}",
                refresh=False,
            )  # fmt: skip

    def evaluate(self, state: TrainState, step: int, bar) -> dict:
        """Appendix B: ``eval_episodes`` seeded episodes; their seeds (and a family's noise) depend on the step
        only, not on how the run got there."""
        self.check_finite(state)
        seed = self.cfg.seed * 1_000_003 + step
        n = min(self.cfg.eval_envs, self.eval_episodes)
        act = (self.host_policy if n == 1 else self.batched_policy())(state, seed)
        if n > 1 and len(self.eval_envs) < n:  # built once, kept for the run's later evaluations
            self.eval_envs += [self.run.new_env() for _ in range(n - len(self.eval_envs))]
        low, high = self.space["low"], self.space["high"]
        envs = self.run.env if n == 1 else self.eval_envs
        res = evaluate(lambda o: to_env_action(act(o), low, high), envs, self.eval_episodes, seed=seed, envs=n)
        rec = {"step": step, **res}
        self.evals.append(rec)
        with open(self.dir.eval_file, "a") as f:
            f.write(json.dumps(rec) + "\n")
        self.trackers.evaluation(step, rec)
        plot_curves(self.run_dir)
        msg = (
            f"step {step}: "
            + (f"success {100 * rec['success']:.1f}%, " if rec["success"] is not None else "")
            + f"return {rec['return_mean']:.1f} +- {rec['return_std']:.1f} over {rec['episodes']} episodes"
        )
        (bar.write if bar is not None else self.log)(msg)
        return rec

    def check_finite(self, state: TrainState) -> None:
        bad = int(state.first_bad_step)
        if bad >= 0:
            self.saver.wait()
            last = self.dir.checkpoints()
            where = f"the last good checkpoint is {last[-1]}" if last else "no checkpoint was written yet"
            agent = self.run.agent
            raise DivergenceError(
                f"non-finite loss at step {bad}; training stopped and {where}. Try a lower --lr, "
                f"a categorical critic, or check the support [{agent.v_min:g}, {agent.v_max:g}]."
            )

    def save(self, state: TrainState, step: int, wall: float | None = None) -> None:
        self.check_finite(state)
        self.trackers.flush()
        wall = self.wall_before + time.time() - self.t0 if wall is None else wall
        extra = {"sampler": self.sampler.get_state(), "evals": self.evals, "wall_seconds": wall}
        if self.online is not None:  # the buffer first, so a checkpoint never names a file not yet written
            extra["online"] = {
                "buffer": online.save_buffer(self.ckpt_dir, step, self.online.buffer),
                "collector": self.online.get_state(),
            }
        if self.online is None:
            self.saver.save(self.ckpt_dir, state, step, extra, keep=self.cfg.keep_checkpoints)
        else:  # (at once: the buffer files are pruned against the checkpoints on disk)
            self.saver.wait()
            checkpoint.save(self.ckpt_dir, state, step, extra, keep=self.cfg.keep_checkpoints)
            online.prune_buffers(self.ckpt_dir)

    def finish(self, state: TrainState, start: int) -> dict:
        """summary.json (the score: Appendix B's mean of the last three evaluations) and the learning curve."""
        cfg = self.cfg
        if self.online is None and self.online_saved is not None:  # a finished run resumed: its online record
            self.online_phase()
        self.saver.wait()
        if start >= cfg.total_steps and not self.dir.checkpoints():
            self.save(state, start, self.wall_before)
            self.saver.wait()
        summary = {
            "run_dir": str(self.run_dir),
            "env": cfg.env,
            "preset": cfg.preset,
            "seed": cfg.seed,
            "steps": cfg.total_steps,
            **({"offline_steps": cfg.steps, "online_steps": cfg.online_steps} if cfg.online_steps else {}),
            **(self.online.summary() if self.online is not None else {}),
            "score": final_score(self.evals),
            "return": final_return(self.evals),
            "evals": self.evals,
            "param_counts": self.run.metadata["param_counts"],
            "wall_seconds": self.wall_before + time.time() - self.t0,
        }
        atomic_write_text(self.dir.summary_file, json.dumps(summary, indent=2) + "\n")
        plot_curves(self.run_dir)
        self.trackers.close()
        return summary


def _from_checkpoint(path: Path, ckpt_dir: Path, template):
    """Load a named checkpoint of this run; drop the run's later ones (they would shadow it on the next resume)."""
    if path.resolve().parent != ckpt_dir.resolve():
        raise RunDirError(f"{path} is not a checkpoint of this run (its checkpoints are in {ckpt_dir})")
    state, extra, step = checkpoint.load(path, template)
    for later in list_checkpoints(ckpt_dir):
        if later.name > path.name:
            later.rename(later.with_name(f".{later.name}.superseded"))
    return state, extra, step, path
