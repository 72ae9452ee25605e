"""Training configuration: one flat dataclass, resolved from a preset (lac.presets: Table 6's LAC and each
baseline's own critic and actor) and the per-environment defaults (lac.hyperparams: Table 6 and the baselines' own
values)."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import json
import typing
from dataclasses import dataclass, fields
from typing import Any, Literal

from lac.core.errors import ConfigError
from lac.data.names import parse
from lac.data.user_data import check_source, label
from lac.hyperparams import (
    FQL_MIN_AGG,
    LOCOMOTION_PREFIXES,
    default_alpha,
    default_alpha_critic,
    default_expectile,
    default_gamma,
    env_family,
    env_key,
)
from lac.presets import PRESETS

# What a resumed run may change: its length and its bookkeeping, never what it learns (evaluation draws
# its own seeds, so the training stream stays bit-exact).
RESUME_SETTINGS = (
    "steps",
    "eval_every",
    "eval_episodes",
    "log_every",
    "checkpoint_every",
    "keep_checkpoints",
    "progress",
    "data_dir",
    "generate_data",
    "updates_per_call",
    "eval_envs",
    "log_to",
)


# What may change between training and acting: how many candidates a ranking family draws and how many steps
# CAC's sampler takes (its consistency model maps any noise level to an action). The trained parameters do not
# depend on them; `lac eval` and `lac export` take them to evaluate and deploy another inference of one run.
# What a resumed run may also set: how it fine-tunes online after its offline steps (lac finetune). Once the online
# steps have begun only online_steps may change (the run has already explored with the others).
ONLINE_SETTINGS = ("online_steps", "online_noise", "online_buffer_size", "online_sampling")

INFERENCE_SETTINGS = ("num_samples", "consistency_sample_steps")

# The trackers a run can log to beside its own records (lac.run.tracking writes them).
TRACKERS = ("tensorboard", "wandb")


@dataclass
class Config:
    """Every ablation of the paper is a field. ``None`` means "the per-environment default". Each field's
    docstring is its help text (``lac train --help``; ``field_help``).

    Build one with [`make_config`][lac.config.make_config] (a preset and overrides, resolved and validated);
    ``Config(...)`` directly leaves the per-environment defaults unfilled until [`resolve`][lac.config.resolve].
    """

    # ---- what to train on
    env: str = "puzzle-3x3-play-singletask-task1-v0"
    """OGBench singletask dataset to train on, e.g. scene-play-singletask-task1-v0 (with --dataset: the run's name)."""
    preset: str = "lac-s"
    """The preset the other fields start from (PRESETS)."""
    data_dir: str | None = None
    """Where OGBench datasets are read and generated."""
    dataset: str | None = None
    """Users' own data instead of OGBench: minari:<id>, or a trajectory .npz / .h5 file or .npy directory."""
    eval_env: str | None = None
    """The Gymnasium id to evaluate users' own data in (a Minari dataset names its own)."""
    generate_data: bool = False
    """Generate a missing manipulation dataset with OGBench's oracles before training."""
    seed: int = 0
    """Seed of the networks' initialisation, the batch sampler and the evaluation episodes."""
    # ---- optimisation (Table 6)
    steps: int = 1_000_000
    """Gradient steps to train for."""
    batch_size: int = 256
    """Transitions per gradient step."""
    lr: float = 3e-4
    """Adam's learning rate for every network."""
    tau: float = 0.005
    """Polyak rate of the target networks, every step."""
    grad_clip: float | None = None
    """Clip every network's gradient to this global norm (CAC's code: 5); unset: no clip."""
    gamma: float | None = None
    """Discount: 0.99 scene, 0.995 ant/puzzle/cube, 0.999 humanoid (Table 6), or the FQL paper's (--gamma-from)."""
    gamma_from: Literal["table6", "fql_paper"] = "table6"
    """Where an unset gamma comes from: LAC's Table 6, or the FQL paper's protocol for its baselines (0.99; 0.995 on
    humanoidmaze, antmaze-giant, antsoccer); the own-critic presets use the latter."""
    n_step: int = 4
    """n of the n-step TD target (I2); 1 is the one-step target."""
    # ---- critic (I1, I3)
    critic: Literal["resmlp", "mlp", "mlp_ln", "mlp_mish"] = "resmlp"
    """Critic network: the residual MLP with LayerNorm (LAC), Dense-ReLU (TD3+BC), Dense-GELU-LayerNorm (the FQL
    repository's) or Dense-Mish (CAC's code)."""
    critic_width: int = 256
    """Hidden width d of the critic."""
    critic_blocks: int = 8
    """Residual blocks B of the resmlp critic."""
    critic_sublayers: int = 4
    """Sub-layers L per residual block of the resmlp critic."""
    critic_depth: int = 2
    """Hidden layers of an mlp critic."""
    critic_init: Literal["lecun", "glorot", "torch"] = "lecun"
    """Kernel initialisation of an mlp critic: lecun, glorot (the FQL and IDQL codes') or torch (PyTorch's Linear,
    CAC's code)."""
    critic_loss: Literal["categorical", "mse"] = "categorical"
    """TD loss: cross-entropy against the two-hot projected target (eq. 10), or MSE on a scalar head."""
    num_atoms: int = 51
    """Atoms I of the categorical critic's support."""
    critic_ensemble: int = 1
    """Q members (the baselines' twin critics: 2)."""
    q_agg: Literal["mean", "min"] = "mean"
    """How an ensemble's Q values combine in the target and in IDQL's ranking."""
    support: Literal["literal", "data", "scaled"] = "data"
    """Value support: data [r_min, r_max]/(1-gamma); literal [-1/(1-gamma), 0]; scaled: rewards divided by the
    number of subtasks, then the literal support."""
    v_min: float | None = None
    """Lower end of the value support, overriding --support (give --v-max with it)."""
    v_max: float | None = None
    """Upper end of the value support, overriding --support (give --v-min with it)."""
    # ---- actor
    family: Literal["deterministic", "fql", "fawac", "idql", "cac", "rebrac"] = "deterministic"
    """Actor family (lac/algo/actors/): LAC's deterministic actor, or a baseline's policy class."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the actor (LAC-S: 256 256; LAC-L: 512 512 512 512)."""
    actor_loss: Literal["fql", "rebrac", "eq5"] = "fql"
    """Form of the deterministic family's DPG + BC loss: FQL's, ReBRAC's normalised Q, or eq. 5's."""
    alpha: float | None = None
    """The family's coefficient: the BC weight (deterministic, fql: 10 ant, 20 humanoid, 300 scene/cube, 1000
    puzzle), the AWR inverse temperature (fawac), CAC's Q weight eta, ReBRAC's actor BC weight alpha_1."""
    alpha_critic: float | None = None
    """ReBRAC's critic penalty weight alpha_2 on ||a' - a'_data||^2."""
    flow_steps: int = 10
    """Euler steps of the flow policy (fql's BC flow, fawac's inference)."""
    diffusion_steps: int = 10
    """DDPM steps T of IDQL's diffusion policy (the idql presets: 5, IDQL's code)."""
    num_samples: int = 32
    """Candidates IDQL and CAC rank by Q at inference (cac preset: 50; 1: no ranking)."""
    expectile: float | None = None
    """IQL value expectile of IDQL (0.9 manipulation, 0.7 locomotion)."""
    consistency_steps: int = 150
    """CAC: noise levels at the end of its 2 -> N schedule."""
    consistency_sample_steps: int = 2
    """CAC: steps of its sampler (1: one pass)."""
    consistency_horizon: int | None = None
    """CAC: steps over which the noise levels grow 2 -> consistency_steps, restarting every so many (CAC's code: 50K
    per train() call); unset: the run's steps, fixed when it starts, so an extended run keeps its schedule."""
    # ---- how the steps run
    updates_per_call: int = 1
    """Gradient steps fused into one device call (lax.scan; batches sampled at once and uploaded once): the same
    steps, equal to one per call within float rounding (bit for bit at small sizes); meant for a GPU."""
    # ---- online fine-tuning (after the offline steps)
    online_steps: int = 0
    """Environment steps of online fine-tuning after the offline steps, one gradient step each (lac finetune)."""
    online_noise: float = 0.1
    """Std of the Gaussian noise a deterministic actor explores with online (clipped to [-1, 1]); a generative
    family explores with its own noise."""
    online_buffer_size: int = 1_000_000
    """Rows of the online buffer (4 x (obs + act) + 25 bytes each; an episode takes its length plus one); when full,
    its oldest episodes go. 1M online steps need a little more than 1M rows (1,100,000 for episodes of 10+ steps)."""
    online_sampling: Literal["union", "half"] = "union"
    """Online batches: uniform over offline and online transitions together (union, the FQL paper's), or half of
    each batch from each (half)."""
    # ---- bookkeeping
    log_every: int = 1000
    """Steps between logged diagnostics (metrics.jsonl)."""
    eval_every: int = 100_000
    """Steps between evaluations (eval.jsonl)."""
    eval_episodes: int = 50
    """Episodes per evaluation (0: none)."""
    eval_envs: int = 1
    """Environments an evaluation steps side by side, one policy call per step for all of them (1: one at a time,
    the faster on a CPU, where the simulator's step dominates: docs/benchmarks.md)."""
    checkpoint_every: int = 10_000
    """Steps between checkpoints."""
    keep_checkpoints: int = 3
    """Checkpoints kept (the newest)."""
    progress: bool = True
    """Show a progress bar."""
    log_to: str = ""
    """Trackers to log to beside metrics.jsonl and eval.jsonl, at the same steps: tensorboard (RUN_DIR/tensorboard;
    the tensorboard extra), wandb (RUN_DIR/wandb, online where logged in, else offline; the wandb extra), or both
    comma-separated. Empty: none."""

    def validate(self) -> Config:
        """Check every field and their combinations.

        Returns:
            This config, unchanged.

        Raises:
            ConfigError: A value of the wrong type or out of range, an unknown environment or dataset, or fields
                that contradict each other; the message names the field.
        """
        self._check_types()
        if self.dataset is None:
            parse(self.env)
        else:
            check_source(self.dataset)
        checks = [
            (self.steps >= 0, "steps must be >= 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.n_step >= 1, "n_step must be >= 1"),
            (self.lr > 0, "lr must be > 0"),
            (0 < self.tau <= 1, "tau must be in (0, 1]"),
            (self.gamma is None or 0 < self.gamma < 1, "gamma must be in (0, 1)"),
            (self.grad_clip is None or self.grad_clip > 0, "grad_clip must be > 0"),
            (self.critic_init == "lecun" or self.critic != "resmlp", "critic_init glorot and torch: mlp critics only"),
            (self.alpha_critic is None or self.alpha_critic >= 0, "alpha_critic must be >= 0"),
            (self.critic_ensemble >= 1, "critic_ensemble must be >= 1"),
            (
                self.flow_steps >= 1 and self.diffusion_steps >= 1 and self.num_samples >= 1,
                "flow_steps, diffusion_steps and num_samples must be >= 1",
            ),
            (
                self.consistency_steps >= 2 and self.consistency_sample_steps >= 1,
                "consistency_steps must be >= 2, consistency_sample_steps >= 1",
            ),
            (self.consistency_horizon is None or self.consistency_horizon >= 1, "consistency_horizon must be >= 1"),
            (self.expectile is None or 0 < self.expectile < 1, "expectile must be in (0, 1)"),
            (self.num_atoms >= 2, "num_atoms must be >= 2"),
            (
                self.critic_width >= 1
                and self.critic_blocks >= 1
                and self.critic_sublayers >= 1
                and self.critic_depth >= 1,
                "critic sizes must be >= 1",
            ),
            (len(self.actor_hidden) >= 1 and min(self.actor_hidden) >= 1, "actor_hidden needs >= 1 layer"),
            ((self.v_min is None) == (self.v_max is None), "give both v_min and v_max, or neither"),
            (self.v_min is None or self.v_max is None or self.v_min < self.v_max, "v_min must be < v_max"),
            (self.eval_every >= 1 and self.log_every >= 1 and self.checkpoint_every >= 1, "intervals must be >= 1"),
            (self.updates_per_call >= 1 and self.eval_envs >= 1, "updates_per_call and eval_envs must be >= 1"),
            (self.online_steps >= 0 and self.online_noise >= 0, "online_steps and online_noise must be >= 0"),
            (self.online_buffer_size >= 2, "online_buffer_size must be >= 2"),
            (self.eval_episodes >= 0 and self.keep_checkpoints >= 1, "eval_episodes >= 0, keep_checkpoints >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)
        unknown = [n.strip() for n in self.log_to.split(",") if n.strip() and n.strip() not in TRACKERS]
        if unknown:
            raise ConfigError(f"log_to: {', '.join(unknown)} is not a tracker; choose {', '.join(TRACKERS)}")
        return self

    @property
    def total_steps(self) -> int:
        """The run's last step: the offline steps, then the online ones."""
        return self.steps + self.online_steps

    def to_json(self) -> str:
        """The config as the JSON a run directory's ``config.json`` holds (read back by
        [`from_dict`][lac.config.Config.from_dict])."""
        return json.dumps(dataclasses.asdict(self), indent=2)

    def _check_types(self) -> None:
        """Each field holds its annotated type (a sweep spec or a JSON file can give 1.5 for steps), and a choice
        field one of its ``Literal``'s values (the one place the choices are written)."""
        for f in fields(self):
            v, ann = getattr(self, f.name), str(f.type)
            if v is None and "None" in ann:
                continue
            options = choices(f.name)
            if options and isinstance(v, str) and v not in options:
                raise ConfigError(f"{f.name} must be {', '.join(options[:-1])} or {options[-1]}, got {v!r}")
            if ann.startswith(("Literal", "str")):
                ok = isinstance(v, str)
            elif ann.startswith("tuple[int"):
                ok = isinstance(v, tuple) and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
            elif ann.startswith("int"):
                ok = isinstance(v, int) and not isinstance(v, bool)
            elif ann.startswith("float"):
                ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            elif ann == "bool":
                ok = isinstance(v, bool)
            else:
                raise AssertionError(f"Config.{f.name}: no type check for {ann}")
            if not ok:
                base = ann.split(" | ")[0]
                kind = (
                    base.replace("Literal[", "one of ").rstrip("]")
                    if base.startswith("Literal")
                    else {
                        "tuple[int, ...]": "a list of integers",
                        "int": "an integer",
                        "float": "a number",
                        "bool": "true or false",
                        "str": "a string",
                    }[base]
                )
                raise ConfigError(f"{f.name} must be {kind}{' (or unset)' if 'None' in ann else ''}, got {v!r}")

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        """A config from a dict of its fields (a run's ``config.json``), not yet resolved.

        Args:
            d: Field names to values; absent fields keep their defaults.

        Returns:
            The config; [`resolve`][lac.config.resolve] fills its per-environment defaults and validates it.

        Raises:
            ConfigError: A name that is not a field.
        """
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown config fields {sorted(unknown)}")
        d = dict(d)
        if "actor_hidden" in d:
            d["actor_hidden"] = tuple(d["actor_hidden"])
        return cls(**d)


def choices(name: str) -> tuple[str, ...]:
    """The values a choice field of Config may take (its ``Literal``), () for any other field."""
    hint = typing.get_type_hints(Config)[name]
    return typing.get_args(hint) if typing.get_origin(hint) is typing.Literal else ()


FAMILIES = choices("family")


def field_help() -> dict[str, str]:
    """Each Config field's help text: the docstring below it in this module's source, on one line."""
    try:
        body = ast.parse(inspect.getsource(Config)).body[0].body  # type: ignore[attr-defined]
    except (OSError, TypeError):  # an install without sources (bytecode only): no help text, nothing fails
        return {}
    out = {}
    for node, after in itertools.pairwise(body):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            out[node.target.id] = " ".join(str(after.value.value).split())  # type: ignore[union-attr]
    return out


def make_config(preset: str = "lac-s", **overrides: Any) -> Config:
    """A config from a preset, then explicit overrides; per-environment defaults fill the rest.

    Args:
        preset: One of ``PRESETS`` (``lac-s``, ``lac-l``, a baseline such as ``fql``, or a family on the LAC
            critic such as ``fql+lac``).
        **overrides: Config fields to set, e.g. ``env="scene-play-singletask-task1-v0", steps=20000``; a ``None``
            leaves the preset's value (or the per-environment default).

    Returns:
        The resolved config: ``gamma``, ``alpha`` and the other per-environment values filled (Table 6 and the
        baselines' own values, ``lac.hyperparams``), every field validated.

    Raises:
        ConfigError: An unknown preset or field, or a value [`Config.validate`][lac.config.Config.validate]
            refuses.
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    values = dict(PRESETS[preset])
    env = overrides.get("env") or Config.env
    own_critic = values.get("gamma_from") == "fql_paper"
    if values.get("family") == "fql" and own_critic and env_key(env) in FQL_MIN_AGG:
        values["q_agg"] = "min"
    if values.get("family") == "idql" and own_critic and env.startswith(LOCOMOTION_PREFIXES):
        values["critic_width"] = 512  # the FQL paper's IDQL: value networks [512, 512] on locomotion
    values.update({k: v for k, v in overrides.items() if v is not None or k in ("v_min", "v_max")})
    values["preset"] = preset
    if values.get("dataset") and not overrides.get("env"):
        values["env"] = label(values["dataset"])
    cfg = Config.from_dict(values)
    return resolve(cfg)


def resolve(cfg: Config) -> Config:
    """Fill a config's per-environment defaults and validate it.

    Args:
        cfg: A config whose ``gamma``, ``alpha``, ``alpha_critic`` or ``expectile`` may be ``None``.

    Returns:
        A copy with each ``None`` replaced by the environment's value for the config's family.

    Raises:
        ConfigError: An unknown environment, or a value [`Config.validate`][lac.config.Config.validate] refuses.
    """
    env_family(cfg.env, cfg.dataset)  # an unknown environment fails here, by name
    cfg._check_types()  # and a value of the wrong type, or not among a choice field's, before any default is read
    return dataclasses.replace(
        cfg,
        gamma=cfg.gamma if cfg.gamma is not None else default_gamma(cfg),
        alpha=cfg.alpha if cfg.alpha is not None else default_alpha(cfg),
        alpha_critic=cfg.alpha_critic if cfg.alpha_critic is not None else default_alpha_critic(cfg),
        expectile=cfg.expectile if cfg.expectile is not None else default_expectile(cfg),
    ).validate()


def value_support(cfg: Config, reward_min: float, reward_max: float, num_subtasks: int) -> tuple[float, float, float]:
    """``(v_min, v_max, reward_scale)`` for a config and the dataset's reward range.

    literal: the paper's ``[-1/(1-gamma), 0]`` on raw rewards; data: ``[r_min, r_max] / (1-gamma)``
    (with 0 inside); scaled: rewards divided by the number of subtasks, then the literal support.
    """
    assert cfg.gamma is not None, "a resolved config has its gamma (resolve() fills it)"
    h = 1.0 / (1.0 - cfg.gamma)
    scale = 1.0 / num_subtasks if cfg.support == "scaled" else 1.0
    if cfg.v_min is not None:
        assert cfg.v_max is not None, "validate() requires v_min and v_max together"
        return float(cfg.v_min), float(cfg.v_max), scale
    if cfg.support in ("literal", "scaled"):
        return -h, 0.0, scale
    lo, hi = min(reward_min, 0.0) * h, max(reward_max, 0.0) * h
    if hi - lo < 1e-6:
        hi = lo + 1.0
    return float(lo), float(hi), scale
