"""What a run is before it trains: its config and directory (new, or resumed with only what may change), and the
Run built from them (data, agent, environment, metadata), which training, fine-tuning, evaluation and export share."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax

from lac import __version__
from lac.algo.actors import FAMILY_CLASSES
from lac.algo.agent import LAC
from lac.config import ONLINE_SETTINGS, RESUME_SETTINGS, Config, value_support
from lac.core.evaluate import make_env
from lac.data.dataset import NStepSampler, OfflineDataset
from lac.data.loading import dataset_record, load_singletask
from lac.data.names import parse
from lac.data.trajectories import box_dict
from lac.data.user_data import load_own, own_env
from lac.run.errors import RunDirError
from lac.run.records import load_config
from lac.run.rundir import RunDir


def default_run_dir(cfg: Config) -> Path:
    """A new run's directory when none is given: ``runs/<env>-<preset>-seed<seed>``."""
    return Path("runs") / f"{cfg.env}-{cfg.preset}-seed{cfg.seed}"


@dataclasses.dataclass
class Run:
    """Everything a run needs, built from a config (used by train, eval and export)."""

    cfg: Config
    agent: LAC
    env: object
    train_data: OfflineDataset
    metadata: dict

    @classmethod
    def build(cls, cfg: Config, make_env: bool = True) -> Run:
        if cfg.dataset is not None:
            env, train_ds, info = load_own(cfg.dataset, cfg.eval_env, make_env=make_env)
            env_id, num_subtasks, spaces = info["env_id"], 1, (info["observation_space"], info["action_space"])
        else:
            name = parse(cfg.env)  # once: the loader takes the parsed name
            env, train_ds, _ = load_singletask(
                name, cfg.data_dir, generate_missing=cfg.generate_data, make_env=make_env, with_val=False
            )
            env_id, num_subtasks = name.env_id, name.num_subtasks
            spaces = (box_dict(env.observation_space), box_dict(env.action_space)) if env is not None else (None, None)
        st = train_ds.stats()
        v_min, v_max, reward_scale = value_support(cfg, st["reward_min"], st["reward_max"], num_subtasks)
        agent = LAC(cfg, train_ds.obs_dim, train_ds.act_dim, v_min, v_max)
        meta = {
            "lac_version": __version__,
            "jax_version": jax.__version__,
            "device": str(jax.devices()[0]),
            "env_id": env_id,
            "dataset": cfg.dataset or cfg.env,
            "dataset_stats": st,
            **dataset_record(cfg.env, cfg.dataset, cfg.data_dir),  # which file it trained on (sha256, provenance)
            "num_subtasks": num_subtasks,
            "support": {"kind": cfg.support, "v_min": v_min, "v_max": v_max, "num_atoms": cfg.num_atoms},
            "reward_scale": reward_scale,
            "family": agent.family.describe(),
            "critic": agent.critic_side.describe(agent.family.traits.in_sample),
            "obs_dim": train_ds.obs_dim,
            "act_dim": train_ds.act_dim,
            "observation_space": spaces[0],
            "action_space": spaces[1],
        }
        if cfg.dataset is not None:
            meta["defaults"] = {"gamma": cfg.gamma, "alpha": cfg.alpha, "source": "ENV_DEFAULTS['own'] unless given"}
        return cls(cfg, agent, env, train_ds, meta)

    def new_env(self):
        """Another environment like ``env``, made the same way (the online phase's, a batched evaluation's)."""
        if self.cfg.dataset is not None:
            return own_env(self.cfg.dataset, self.cfg.eval_env)
        return make_env(self.metadata["env_id"])


def open_run(
    cfg: Config | None,
    run_dir: str | Path | None,
    resume: bool,
    steps: int | None,
    progress: bool | None,
    settings: dict | None,
) -> tuple[Config, Path]:
    """The run's config and directory: a new run's (never over an existing run), or a resumed run's saved config
    with only ``RESUME_SETTINGS`` changed; the directory exists afterwards."""
    if resume:
        if run_dir is None:
            raise RunDirError("resume needs the run directory")
        cfg = load_config(Path(run_dir))
    if cfg is None:
        raise RunDirError("train needs a config (or resume=True with a run directory)")
    settings = {**(settings or {}), **{k: v for k, v in (("steps", steps), ("progress", progress)) if v is not None}}
    cfg = resumed_config(cfg, Path(run_dir) if resume and run_dir is not None else None, settings)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg)
    if not resume and RunDir(run_dir).is_run():
        raise RunDirError(
            f"{run_dir} already holds a run; continue it with --resume {run_dir} or pick another --run-dir"
        )
    if not resume:
        cfg = FAMILY_CLASSES[cfg.family].first_plan(cfg)  # (CAC's schedule is the first plan's)
    cfg.validate()
    run_dir.mkdir(parents=True, exist_ok=True)
    return cfg, run_dir


def resumed_config(cfg: Config, run_dir: Path | None, settings: dict) -> Config:
    """``cfg`` as a resume of ``run_dir`` (or a fine-tune of it) may change it: only ``RESUME_SETTINGS`` and
    ``ONLINE_SETTINGS``, and once its online steps have begun, only their number (``run_dir`` None: a new run)."""
    not_free = sorted(set(settings) - set(RESUME_SETTINGS) - set(ONLINE_SETTINGS))
    if not_free:
        raise RunDirError(
            f"a resumed run keeps what it learns; {not_free} cannot change (only {RESUME_SETTINGS + ONLINE_SETTINGS})"
        )
    if run_dir is not None:
        check_online_settings(cfg, run_dir, settings)
    return dataclasses.replace(cfg, **settings)


def check_online_settings(cfg: Config, run_dir: str | Path, settings: dict) -> None:
    """Once a run's online steps have begun, its exploration, buffer and sampling are fixed, and its offline steps
    can no longer grow."""
    done = RunDir(run_dir).last_checkpoint_step()
    if done is None or done <= cfg.steps:
        return
    changed = sorted(k for k in (*ONLINE_SETTINGS[1:], "steps") if k in settings and settings[k] != getattr(cfg, k))
    if changed:
        raise RunDirError(
            f"{run_dir} is fine-tuning online past its {cfg.steps} offline steps: {changed} cannot change now "
            f"(only --online-steps can)"
        )


def make_sampler(run: Run) -> NStepSampler:
    """The run's n-step batch sampler (Appendix B), seeded by the run's seed."""
    cfg, family = run.cfg, run.agent.family
    return NStepSampler(
        run.train_data,
        cfg.n_step,
        cfg.gamma,
        cfg.batch_size,
        seed=cfg.seed,
        reward_scale=run.metadata["reward_scale"],
        action_clip=family.traits.data_action_clip,
        next_actions=family.traits.needs_next_actions,
    )


def previous_metadata(run_dir: Path, run: Run) -> dict:
    """A resumed run's recorded metadata ({} if none); refused when the dataset now gives another support."""
    if not RunDir(run_dir).metadata_file.exists():
        return {}
    before = json.loads(RunDir(run_dir).metadata_file.read_text())
    if before.get("support") != run.metadata["support"] or before.get("reward_scale") != run.metadata["reward_scale"]:
        raise RunDirError(
            f"{run_dir} was trained with support {before.get('support')} and reward scale "
            f"{before.get('reward_scale')}; the dataset now gives {run.metadata['support']} and "
            f"{run.metadata['reward_scale']}. Was the dataset replaced? Resume with the original."
        )
    return before
