"""Actor families (Table 5) as their sources ran them: each preset's own values, Table 6's per-environment values
(the FQL paper, Appendix E) and IDQL's candidates."""

import jax.numpy as jnp
import numpy as np
import pytest


def test_the_own_critic_presets_take_the_fql_papers_values_and_the_lac_ones_table_6s():
    from lac.config import ConfigError, make_config

    p3 = "puzzle-3x3-play-singletask-task1-v0"
    for fam in ("fql", "fawac", "idql", "cac", "rebrac"):
        own, lac_ = make_config(fam, env=p3), make_config(f"{fam}+lac", env=p3)
        assert (own.gamma, lac_.gamma) == (0.99, 0.995), fam  # the FQL paper's protocol vs Table 6
        assert own.alpha == lac_.alpha and own.family == lac_.family  # the actor's objective is the family's
        assert make_config(fam, env=p3, gamma=0.995).gamma == 0.995  # the controlled variant: --gamma
    assert make_config("td3bc", env=p3).gamma == 0.995  # the paper re-ran TD3+BC under its own setup
    hm = "humanoidmaze-medium-navigate-singletask-v0"
    assert make_config("fql", env=hm).gamma == 0.995 and make_config("fql", env=hm).alpha == 30.0
    assert make_config("fql", env="antmaze-giant-navigate-singletask-v0").gamma == 0.995
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0").gamma == 0.99
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0").q_agg == "min"  # FQL's README
    assert make_config("fql+lac", env="antmaze-large-navigate-singletask-v0").q_agg == "mean"
    assert make_config("fql", env="antmaze-large-navigate-singletask-v0", q_agg="mean").q_agg == "mean"
    assert make_config("fawac", env=p3).alpha == 0.3 and make_config("fawac", env=hm).alpha == 3.0
    assert make_config("fawac", env="cube-single-play-singletask-v0").alpha == 1.0
    assert make_config("cac", env=p3).alpha == 0.01 and make_config("cac", env=hm).alpha == 0.03
    assert (make_config("rebrac", env=p3).alpha, make_config("rebrac", env=p3).alpha_critic) == (0.3, 0.01)
    assert make_config("rebrac", env=hm).alpha_critic == 0.01
    assert make_config("idql", env=p3).expectile == 0.9 and make_config("idql", env=hm).expectile == 0.7
    assert make_config("lac-s", env=p3).alpha_critic is None
    cac_cfg, idql_cfg = make_config("cac", env=p3), make_config("idql", env=p3)
    assert (cac_cfg.critic, cac_cfg.critic_init, cac_cfg.grad_clip) == ("mlp_mish", "torch", 5.0)
    assert cac_cfg.consistency_horizon == 50_000 and cac_cfg.actor_hidden == (256, 256, 256)
    assert make_config("cac+lac", env=p3).grad_clip == 5.0 and make_config("cac+lac", env=p3).critic == "resmlp"
    assert (idql_cfg.diffusion_steps, idql_cfg.num_samples, idql_cfg.critic_init) == (5, 32, "glorot")
    assert idql_cfg.critic_width == 256 and make_config("idql", env=hm).critic_width == 512
    assert make_config("idql+lac", env=hm).critic_width == 256  # the LAC critic stays LAC's
    # the clip reaches the optimiser: a gradient of norm 1e6 moves SGD exactly as the same direction at norm 5
    from lac.algo.actors.base import clipped

    opt = clipped(cac_cfg, __import__("optax").sgd(1.0))
    g = {"w": jnp.array([6e5, 8e5])}
    step, _ = opt.update(g, opt.init(g))
    assert np.allclose(step["w"], [-3.0, -4.0])
    with pytest.raises(ConfigError, match="--alpha"):  # no published value: the user gives one
        make_config("cac", env="cube-triple-play-singletask-v0")
    with pytest.raises(ConfigError, match="--alpha-critic"):  # Table 6 has no ReBRAC value for cube-triple
        make_config("rebrac", env="cube-triple-play-singletask-v0", alpha=1.0)


# The FQL paper's per-environment values (arXiv 2502.02538, Appendix E, Table 6), each family on each OGBench
# environment of the paper; FQL's alpha agrees with the FQL repository's README. ReBRAC: (alpha_1, alpha_2).
_T6_ENVS = ("antmaze-large", "antmaze-giant", "humanoidmaze-medium", "humanoidmaze-large", "cube-single",
            "cube-double", "scene", "puzzle-3x3", "puzzle-4x4")  # fmt: skip


_T6_VALUES = {
    "fql": (10, 10, 30, 30, 300, 300, 300, 1000, 1000),
    "fawac": (3, 3, 3, 3, 1, 0.3, 0.3, 0.3, 0.3),
    "cac": (1, 1, 0.03, 1, 0.003, 0.3, 0.3, 0.01, 0.01),
    "rebrac": (
        (0.003, 0.01),
        (0.003, 0.01),
        (0.01, 0.01),
        (0.01, 0.01),
        (1, 0),
        (0.1, 0),
        (0.1, 0.01),
        (0.3, 0.01),
        (0.3, 0.01),
    ),
}


TABLE6 = {(fam, env): v for fam, values in _T6_VALUES.items() for env, v in zip(_T6_ENVS, values)}


@pytest.mark.parametrize(("family", "env"), sorted(TABLE6))
def test_each_environment_takes_the_fql_papers_table_6_value(family, env):
    from lac.config import make_config

    kind = "navigate" if "maze" in env else "play"
    cfg = make_config(family, env=f"{env}-{kind}-singletask-task1-v0")
    want = TABLE6[(family, env)]
    assert ((cfg.alpha, cfg.alpha_critic) if family == "rebrac" else cfg.alpha) == want
    # the FQL paper's discount: 0.99, 0.995 on humanoidmaze and antmaze-giant
    assert cfg.gamma == (0.995 if env.startswith(("humanoidmaze", "antmaze-giant")) else 0.99)
    if family == "idql":
        assert cfg.num_samples == 32


def test_idql_ranks_32_candidates_on_every_ogbench_environment():
    from lac.config import make_config

    for env in _T6_ENVS:
        kind = "navigate" if "maze" in env else "play"
        assert make_config("idql", env=f"{env}-{kind}-singletask-task1-v0").num_samples == 32
