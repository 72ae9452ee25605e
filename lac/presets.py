"""The presets ``make_config`` starts from: Table 6's LAC (``lac-s``, ``lac-l``), the paper's TD3+BC baseline, each
Table-5 family on its source's own critic and (``+lac``) on the LAC critic, and ``tiny`` for tests and the demo.

Each preset is a dict of Config fields over Config's defaults (which are Table 6's LAC); the per-environment values
(gamma, alpha and the rest) are filled later by lac.hyperparams. docs/families.md lists every source and deviation.
"""

from __future__ import annotations


# The baselines' own critics (docs/families.md): the FQL repository's value MLP for FQL, FAWAC (which the FQL
# paper runs on FQL's implementation) and ReBRAC; the official IDQL and CAC codes' twin critics for those two;
# 1-step targets, MSE. Every own-critic preset takes an unset gamma from the FQL paper's protocol.
def _twin_mse(critic: str, width: int, depth: int, init: str, agg: str) -> dict:
    """A source's own critic: twin MLPs with 1-step targets and an MSE loss."""
    return dict(
        critic=critic,
        critic_width=width,
        critic_depth=depth,
        critic_init=init,
        critic_ensemble=2,
        q_agg=agg,
        critic_loss="mse",
        n_step=1,
    )


_FQL_CRITIC = _twin_mse("mlp_ln", 512, 4, "glorot", "mean")
_IDQL_CRITIC = _twin_mse("mlp", 256, 2, "glorot", "min")
_CAC_CRITIC = _twin_mse("mlp_mish", 256, 3, "torch", "min")
_OWN_CRITICS = {
    "fql": _FQL_CRITIC,
    "fawac": _FQL_CRITIC,
    "rebrac": {**_FQL_CRITIC, "q_agg": "min"},  # the FQL repository's ReBRAC: min of the twins, target and actor
    "idql": _IDQL_CRITIC,
    "cac": _CAC_CRITIC,
}

# The actors whose source differs from the FQL repository's [512]x4 MLPs: IDQL's LN-ResNet (3 blocks of width
# 256), T = 5 (its code's default), N = 32 (the FQL paper); CAC's Mish MLP [256]x3, 50 candidates, gradient
# clipping at 5 (the FQL paper) and the noise-level ramp its code restarts every 50K steps.
_FAMILY_ACTORS: dict[str, dict] = {
    "idql": {"actor_hidden": (256, 256, 256), "diffusion_steps": 5, "num_samples": 32},
    "cac": {"actor_hidden": (256,) * 3, "num_samples": 50, "grad_clip": 5.0, "consistency_horizon": 50_000},
}

PRESETS: dict[str, dict] = {
    # Table 6: 32-layer ResMLP categorical critic, n=4, small actor.
    "lac-s": dict(actor_hidden=(256, 256)),
    "lac-l": dict(actor_hidden=(512, 512, 512, 512)),
    # The paper's baseline: plain MLP critic, 1-step targets, MSE loss, TD3+BC-style actor (the paper re-ran
    # TD3+BC "under our setup": LAC's gamma and data, so this preset keeps Table 6's gamma).
    "td3bc": dict(critic="mlp", critic_depth=2, critic_loss="mse", n_step=1, actor_hidden=(256, 256)),
    # Table 5's baseline families, each on its original critic as the FQL paper ran it (its gamma included)
    # and with "+lac", the LAC critic above; the actor and its objective are the same in both.
    # See docs/families.md for the sources and every deviation.
    **{
        name: dict(family=fam, **_FAMILY_ACTORS.get(fam, {"actor_hidden": (512,) * 4}), **critic)
        for fam, own in _OWN_CRITICS.items()
        for name, critic in ((fam, {**own, "gamma_from": "fql_paper"}), (f"{fam}+lac", {}))
    },
    # A tiny configuration for tests and the demo (minutes on 2 CPU cores).
    "tiny": dict(
        critic_width=64, critic_blocks=2, critic_sublayers=2, num_atoms=51, actor_hidden=(64, 64), batch_size=64
    ),
}
