"""What every exporter shares: its options, its refusals and the int8 success gate.

``lac export`` writes an artifact only past its gates. A float artifact must match its reference (the JAX actor,
or the ONNX artifact on ONNX Runtime for a C export from a ``.onnx``) within a tolerance on a parity set; an int8
one, whose actions differ from the float ones by design, must keep its success within ``max_success_drop`` of the
float artifact's over the same seeded episodes. `ExportOptions` holds those settings for the ONNX/TFLite
exporter (``lac.export.artifact.export_policy``) and the C exporter (``lac.export.c_export.export_c``) alike.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from lac.core.errors import UserError
from lac.core.evaluate import evaluate, make_env

QUANTIZE = (None, "int8")
DEFAULT_MAX_SUCCESS_DROP = 0.05  # 5 points of success over the gate's episodes
DEFAULT_GATE_EPISODES = 50


class ExportError(UserError):
    pass


class ParityError(ExportError):
    """The exported model disagrees with its reference beyond the tolerance; nothing was written."""


class QuantizationGateError(ExportError):
    """The int8 artifact lost more success than allowed against the float one; nothing was written."""


@dataclass(frozen=True)
class ExportOptions:
    """The gates of an export (the same for ONNX, TFLite and C)."""

    quantize: str | None = None
    """``"int8"`` for the integer artifact (behind the success gate), None for float32 (behind the parity gate)."""
    tolerance: float | None = None
    """The parity gate's largest allowed ``|exported - reference|``; None: the format's own (1e-5 ONNX and C)."""
    parity_n: int = 1000
    """Observations in the parity set (half from the run's dataset where it has one, half in-box random)."""
    max_success_drop: float = DEFAULT_MAX_SUCCESS_DROP
    """int8: how far (a fraction) the int8 artifact's success may fall below the float one's."""
    gate_episodes: int = DEFAULT_GATE_EPISODES
    """int8: the seeded episodes both artifacts play for the success gate."""
    gate_seed: int = 0
    """int8: the seed of the gate's first episode."""
    progress: bool = False
    """A progress bar over the gate's episodes."""

    def __post_init__(self) -> None:
        if self.quantize not in QUANTIZE:
            raise ExportError(f"unknown quantization {self.quantize!r}; choose int8 (or none for float32)")
        if self.quantize and self.gate_episodes < 1:
            raise ExportError("an int8 export needs at least one gate episode (--gate-episodes)")
        if self.parity_n < 1:
            raise ExportError(f"the parity set needs at least one observation, got parity_n={self.parity_n}")


def _evaluate(*args, **kwargs):
    return evaluate(*args, **kwargs)


def success_gate(float_run: Callable, int8_run: Callable, env_id: str, options: ExportOptions) -> dict:
    """Success of the float and the int8 artifact over the same ``options.gate_episodes`` seeded episodes."""
    episodes, seed = options.gate_episodes, options.gate_seed
    env = make_env(env_id)
    out = {"episodes": int(episodes), "seed": int(seed), "max_success_drop": float(options.max_success_drop)}
    for name, run in (("float", float_run), ("int8", int8_run)):
        res = _evaluate(lambda o, run=run: run(o[None])[0], env, episodes, seed=seed, progress=options.progress)
        out[f"{name}_success"] = res["success"]
        out[f"{name}_return_mean"] = res["return_mean"]
    env.close()
    if out["float_success"] is None:
        raise ExportError(
            f"{env_id} reports no success (info['success'] or info['is_success']), which the int8 "
            f"gate compares; export this run in float32"
        )
    out["success_drop"] = out["float_success"] - out["int8_success"]
    return out


def refuse_a_failed_gate(gate: dict, error: dict, what: str, nothing: str) -> None:
    """Raise `QuantizationGateError` where the int8 artifact lost more success than the gate allows."""
    if gate["success_drop"] > gate["max_success_drop"]:
        raise QuantizationGateError(
            f"{what} refused: success {100 * gate['int8_success']:.1f}% against "
            f"{100 * gate['float_success']:.1f}% for float over the same {gate['episodes']} episodes (seed "
            f"{gate['seed']}), a drop of {100 * gate['success_drop']:.1f} points > "
            f"{100 * gate['max_success_drop']:g} allowed (max action error {error['max_abs']:.3g}, mean "
            f"{error['batch_64']['mean_abs']:.3g}); {nothing}. Export float32, or allow more with "
            f"--max-success-drop"
        )


__all__ = [
    "DEFAULT_GATE_EPISODES",
    "DEFAULT_MAX_SUCCESS_DROP",
    "QUANTIZE",
    "ExportError",
    "ExportOptions",
    "ParityError",
    "QuantizationGateError",
    "refuse_a_failed_gate",
    "success_gate",
]
