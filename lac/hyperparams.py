"""The per-environment hyperparameters: Table 6's gamma and alpha for LAC, and each baseline's own tuned values
from its source (the FQL paper's Appendix E and the FQL repository's README), with the functions that fill a
config's unset gamma, alpha, alpha_critic and expectile from them."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lac.core.errors import ConfigError

if TYPE_CHECKING:
    from lac.config import Config


def env_family(env: str, dataset: str | None = None) -> str:
    """The key of ENV_DEFAULTS: the OGBench environment family, or ``own`` for users' own data."""
    if dataset is not None:
        return "own"
    for fam in ("antmaze", "humanoidmaze", "scene", "puzzle", "cube"):
        if env.startswith(fam):
            return fam
    raise ConfigError(f"no defaults for env {env!r}")


def env_key(env: str) -> str:
    """The environment without its dataset kind and task, as the FQL paper's tables name it: ``puzzle-3x3``,
    ``humanoidmaze-medium``, ``antmaze-giant``, ``scene``."""
    for kind in ("-play", "-navigate", "-stitch", "-explore"):
        if kind in env:
            return env.split(kind)[0].removeprefix("visual-")
    return env


OWN_ALPHA = 1.0

ENV_DEFAULTS = {
    "antmaze": dict(gamma=0.995, alpha=10.0),
    "humanoidmaze": dict(gamma=0.999, alpha=20.0),
    "scene": dict(gamma=0.99, alpha=300.0),
    "puzzle": dict(gamma=0.995, alpha=1000.0),
    "cube": dict(gamma=0.995, alpha=300.0),
    # users' own data (docs/own_data.md: chosen on Pendulum by benchmarks/own_data_defaults.py)
    "own": dict(gamma=0.99, alpha=OWN_ALPHA),
}

# The FQL paper's protocol for its baselines: gamma 0.99, except on these (its Appendix E; the FQL repository's
# README commands pass --agent.discount=0.995 for exactly these).
FQL_PAPER_GAMMA_995 = ("humanoidmaze", "antmaze-giant", "antsoccer")

# Each family's own tuned values, per environment (env_key), from its source. alpha means the family's own
# coefficient (see Config.alpha). An environment missing here falls back to Table 6's alpha for the families
# whose alpha is a BC weight on unnormalised Q (deterministic, fql); the others need an explicit --alpha.
FAMILY_ALPHA: dict[str, dict[str, float]] = {
    # FQL repository README, "exact command-line flags used to produce the main results" (the FQL paper's Table 6
    # gives the same: antmaze 10, humanoidmaze 30, cube-* and scene 300, puzzle-* 1000). The paper tuned each value
    # on one default task per environment (antmaze and humanoidmaze task 1, cube task 2, scene task 2, puzzle task
    # 4) and used it on all five tasks.
    "fql": {
        "antmaze-large": 10.0,
        "antmaze-giant": 10.0,
        "humanoidmaze-medium": 30.0,
        "humanoidmaze-large": 30.0,
        "antsoccer-arena": 10.0,
        "cube-single": 300.0,
        "cube-double": 300.0,
        "scene": 300.0,
        "puzzle-3x3": 1000.0,
        "puzzle-4x4": 1000.0,
    },
    # FQL paper (arXiv 2502.02538), Appendix E, Table 6, FAWAC's AWR inverse temperature
    "fawac": {
        "antmaze-large": 3.0,
        "antmaze-giant": 3.0,
        "humanoidmaze-medium": 3.0,
        "humanoidmaze-large": 3.0,
        "cube-single": 1.0,
        "cube-double": 0.3,
        "scene": 0.3,
        "puzzle-3x3": 0.3,
        "puzzle-4x4": 0.3,
    },
    # FQL paper, Appendix E, Table 6, CAC's Q weight eta
    "cac": {
        "antmaze-large": 1.0,
        "antmaze-giant": 1.0,
        "humanoidmaze-medium": 0.03,
        "humanoidmaze-large": 1.0,
        "cube-single": 0.003,
        "cube-double": 0.3,
        "scene": 0.3,
        "puzzle-3x3": 0.01,
        "puzzle-4x4": 0.01,
    },
    # FQL paper, Appendix E, Table 6, ReBRAC's alpha_1 (actor BC weight); its alpha_2 is REBRAC_ALPHA_CRITIC
    "rebrac": {
        "antmaze-large": 0.003,
        "antmaze-giant": 0.003,
        "humanoidmaze-medium": 0.01,
        "humanoidmaze-large": 0.01,
        "cube-single": 1.0,
        "cube-double": 0.1,
        "scene": 0.1,
        "puzzle-3x3": 0.3,
        "puzzle-4x4": 0.3,
    },
    "idql": {},  # IDQL ranks N = 32 candidates on every OGBench task (Table 6; Config.num_samples), no alpha
}
# FQL paper, Appendix E, Table 6, ReBRAC's alpha_2 (critic penalty on the next action's distance to the data's)
REBRAC_ALPHA_CRITIC = {
    "antmaze-large": 0.01,
    "antmaze-giant": 0.01,
    "humanoidmaze-medium": 0.01,
    "humanoidmaze-large": 0.01,
    "cube-single": 0.0,
    "cube-double": 0.0,
    "scene": 0.01,
    "puzzle-3x3": 0.01,
    "puzzle-4x4": 0.01,
}
# FQL repository README: FQL on antmaze-large and antmaze-giant takes --agent.q_agg=min (its own critic only)
FQL_MIN_AGG = ("antmaze-large", "antmaze-giant")
# IDQL (and IQL) expectile: 0.9 on manipulation, 0.7 on locomotion (FQL paper, Appendix E; IDQL's paper)
LOCOMOTION_PREFIXES = ("antmaze", "humanoidmaze", "antsoccer")


def default_gamma(cfg: Config) -> float:
    """An unset gamma: Table 6's per environment, or the FQL paper's protocol (``gamma_from``)."""
    fam = env_family(cfg.env, cfg.dataset)
    if cfg.gamma_from == "fql_paper" and fam != "own":
        return 0.995 if cfg.env.startswith(FQL_PAPER_GAMMA_995) else 0.99
    return ENV_DEFAULTS[fam]["gamma"]


def default_alpha(cfg: Config) -> float:
    """An unset alpha: the family's own tuned value for this environment, else Table 6's BC weight (families
    whose alpha is one), else an error naming --alpha."""
    fam, key = env_family(cfg.env, cfg.dataset), env_key(cfg.env)
    table = FAMILY_ALPHA.get(cfg.family, {})
    if cfg.dataset is None and key in table:
        return table[key]
    if cfg.family in ("deterministic", "fql"):
        return ENV_DEFAULTS[fam]["alpha"]
    if cfg.family == "idql":
        return 0.0
    meaning = {"fawac": "AWR inverse temperature", "cac": "Q weight eta", "rebrac": "actor BC weight alpha_1"}
    raise ConfigError(
        f"no tuned alpha for family {cfg.family} on {key}; give one (--alpha: {cfg.family}'s {meaning[cfg.family]})"
    )


def default_alpha_critic(cfg: Config) -> float | None:
    """ReBRAC's critic penalty alpha_2 (FQL paper); None for every other family."""
    if cfg.family != "rebrac":
        return None
    key = env_key(cfg.env)
    if cfg.dataset is None and key in REBRAC_ALPHA_CRITIC:
        return REBRAC_ALPHA_CRITIC[key]
    raise ConfigError(f"no tuned alpha_critic for rebrac on {key}; give one (--alpha-critic: ReBRAC's alpha_2)")


def default_expectile(cfg: Config) -> float:
    """IQL's expectile for IDQL: 0.7 on locomotion, 0.9 on manipulation and users' own data."""
    return 0.7 if cfg.dataset is None and cfg.env.startswith(LOCOMOTION_PREFIXES) else 0.9
