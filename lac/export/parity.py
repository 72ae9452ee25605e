"""The parity gate: exported model against the JAX actor on dataset and random observations."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

TOLERANCE = {"onnx": 1e-5, "tflite": 1e-4}


def parity_observations(
    dataset_obs: np.ndarray | None, low: np.ndarray, high: np.ndarray, n: int = 1000, seed: int = 0
) -> tuple[np.ndarray, str]:
    """Half dataset observations, half random ones inside the space.

    Where a bound is infinite (OGBench's observation spaces are unbounded) the random ones are
    uniform within the dataset's mean +- 3 std (or +-3 without a dataset).
    """
    rng = np.random.default_rng(seed)
    dim = low.shape[0]
    if dataset_obs is not None and len(dataset_obs):
        take = dataset_obs[rng.integers(0, len(dataset_obs), n // 2)]
        mu, sd = dataset_obs.mean(0), dataset_obs.std(0) + 1e-3
        source = f"{n // 2} dataset + {n - n // 2} random observations"
    else:
        take = np.zeros((0, dim), np.float32)
        mu, sd = np.zeros(dim), np.ones(dim)
        source = f"{n} random observations (no dataset available)"
    lo = np.where(np.isfinite(low), low, mu - 3 * sd)
    hi = np.where(np.isfinite(high), high, mu + 3 * sd)
    rand = rng.uniform(lo, hi, size=(n - len(take), dim))
    return np.concatenate([take, rand]).astype(np.float32), source


def parity_noise(n: int, shape: tuple, seed: int = 2) -> np.ndarray | None:
    """Standard-normal noise for a stochastic family's parity set (None for a deterministic actor)."""
    if not shape:
        return None
    return np.random.default_rng(seed).standard_normal((n, *shape), dtype=np.float32)


def measure(
    reference: Callable,
    exported: Callable,
    obs: np.ndarray,
    batch: int = 64,
    singles: int = 1000,
    noise: np.ndarray | None = None,
) -> dict:
    """Max and mean |exported - reference| at batch 64 over ``obs`` and at batch 1 over its first ``singles``.

    With ``noise`` (one row per observation) both functions are called as ``f(obs, noise)``.
    """
    ref, out, out1 = _outputs(reference, exported, obs, batch, singles, noise)
    diff_b = np.abs(out.astype(np.float64) - ref)
    diff_1 = np.abs(out1.astype(np.float64) - ref[: len(out1)])
    return {
        "observations": len(obs),
        "batch_64": {"max_abs": float(diff_b.max()), "mean_abs": float(diff_b.mean())},
        "batch_1": {"max_abs": float(diff_1.max()), "mean_abs": float(diff_1.mean()), "count": len(out1)},
        "max_abs": float(np.max([diff_b.max(), diff_1.max()])),  # NaN if either is (builtin max would drop it)
    }


def _outputs(
    reference: Callable, exported: Callable, obs: np.ndarray, batch: int, singles: int, noise: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference at ``batch``, the exported model at ``batch`` and at batch 1 over the first ``singles``."""

    def rows(i, j):
        return (obs[i:j],) if noise is None else (obs[i:j], noise[i:j])

    ref = np.concatenate([np.asarray(reference(*rows(i, i + batch))) for i in range(0, len(obs), batch)])
    out = np.concatenate([np.asarray(exported(*rows(i, i + batch))) for i in range(0, len(obs), batch)])
    out1 = np.stack([np.asarray(exported(*rows(i, i + 1)))[0] for i in range(min(singles, len(obs)))])
    return ref, out, out1


MAX_FLIP_FRACTION = 0.01  # of the gate's action comparisons: near-ties are rare, a flat critic's many are not


def selection_parity(
    reference: Callable,
    exported: Callable,
    scored_reference: Callable,
    scored_exported: Callable,
    obs: np.ndarray,
    noise: np.ndarray,
    act_dim: int,
    tol: float,
    batch: int = 64,
    singles: int = 1000,
) -> dict:
    """Parity of a family that picks the best of N candidates by Q (IDQL, CAC), whose action can flip at a
    near-tie of two scores however close the engines' arithmetic is.

    ``scored_*`` return the candidates and their scores, flattened to (B, N*A + N): the deployed graph
    without its final selection, converted separately. The gate holds if every output is finite, the
    exported candidates match within ``tol``, the exported scores within ``tol`` relative to the scores'
    scale, at most ``MAX_FLIP_FRACTION`` of the actions differ by more than ``tol``, and each of those is a
    near-tie: the exported action is a reference candidate (or the mean of several, as the selection returns
    at an exact tie) whose reference score is within 2e of the best, e the largest measured score error
    (with exported scores within e, picking j over the best b means s_j >= s_b - 2e). This assumes the
    deployed graph ranks with the scores the scored graph reports; a fault in its selection alone that
    stays within 2e is not seen.
    """
    ref_a, out_a, out_a1 = _outputs(reference, exported, obs, batch, singles, noise)
    ref_s, out_s, out_s1 = _outputs(scored_reference, scored_exported, obs, batch, singles, noise)
    n = ref_s.shape[1] // (act_dim + 1)
    cand = ref_s[:, : n * act_dim].reshape(len(obs), n, act_dim).astype(np.float64)
    scores = ref_s[:, n * act_dim :].astype(np.float64)
    cand_err = np.max(
        [
            np.abs(out_s[:, : n * act_dim] - ref_s[:, : n * act_dim]).max(),
            np.abs(out_s1[:, : n * act_dim] - ref_s[: len(out_s1), : n * act_dim]).max(),
        ]
    )
    score_err = np.max(
        [np.abs(out_s[:, n * act_dim :] - scores).max(), np.abs(out_s1[:, n * act_dim :] - scores[: len(out_s1)]).max()]
    )
    scale = max(1.0, float(np.abs(scores).max()))
    finite = all(np.isfinite(x).all() for x in (ref_a, out_a, out_a1, ref_s, out_s, out_s1))
    flips, unexplained, max_gap = 0, 0, 0.0
    for out in (out_a, out_a1):
        for r in np.flatnonzero(~(np.abs(out - ref_a[: len(out)]).max(axis=1) <= tol)):  # NaN rows differ too
            flips += 1
            gap = _tie_gap(cand[r], scores[r], out[r], 2 * score_err, tol)
            max_gap = max(max_gap, gap)
            unexplained += not np.isfinite(gap)  # _tie_gap is within 2e or inf
    fraction = flips / (len(out_a) + len(out_a1))
    return {
        "candidates_max_abs": float(cand_err),
        "scores_max_abs": float(score_err),
        "scores_scale": scale,
        "flips": int(flips),
        "flip_fraction": float(fraction),
        "max_flip_fraction": MAX_FLIP_FRACTION,
        "unexplained_flips": int(unexplained),
        "max_flip_gap": float(max_gap),
        "passed": bool(
            finite
            and cand_err <= tol
            and score_err <= tol * scale
            and unexplained == 0
            and fraction <= MAX_FLIP_FRACTION
        ),
    }


def _tie_gap(
    cand: np.ndarray, scores: np.ndarray, action: np.ndarray, margin: float, tol: float, most: int = 10
) -> float:
    """How far below the best score the candidates are that ``action`` was picked from: the selection returns
    the mean of the candidates tied at the top (usually one), so ``action`` is one candidate within ``margin``
    of the best or the mean of several; inf if it is neither (means are searched among ``most`` at most)."""
    near = np.flatnonzero(scores >= scores.max() - margin)
    single = near[np.abs(cand[near] - action).max(axis=1) <= tol]
    if single.size:
        return float(scores.max() - scores[single].max())
    near = near[np.argsort(-scores[near])][:most]
    for size in range(2, len(near) + 1):
        for subset in itertools.combinations(near, size):
            if np.abs(cand[list(subset)].mean(axis=0) - action).max() <= tol:
                return float(scores.max() - scores[list(subset)].min())
    return float("inf")
