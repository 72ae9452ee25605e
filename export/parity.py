"""The parity gate: exported model against the JAX actor on dataset and random observations."""

from __future__ import annotations

import itertools
from typing import Callable

import numpy as np

TOLERANCE = {"onnx": 1e-5, "tflite": 1e-4}


def parity_observations(dataset_obs: np.ndarray | None, low: np.ndarray, high: np.ndarray, n: int = 1000,
                        seed: int = 0) -> tuple[np.ndarray, str]:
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


def measure(reference: Callable, exported: Callable, obs: np.ndarray, batch: int = 64, singles: int = 1000,
            noise: np.ndarray | None = None) -> dict:
    """Max and mean |exported - reference| at batch 64 over ``obs`` and at batch 1 over its first ``singles``.

    With ``noise`` (one row per observation) both functions are called as ``f(obs, noise)``.
    """
    ref, out, out1 = _outputs(reference, exported, obs, batch, singles, noise)
    diff_b = np.abs(out.astype(np.float64) - ref)
    diff_1 = np.abs(out1.astype(np.float64) - ref[: len(out1)])
    return {
        "observations": int(len(obs)),
        "batch_64": {"max_abs": float(diff_b.max()), "mean_abs": float(diff_b.mean())},
        "batch_1": {"max_abs": float(diff_1.max()), "mean_abs": float(diff_1.mean()), "count": int(len(out1))},
        "max_abs": float(max(diff_b.max(), diff_1.max())),
    }


def _outputs(reference: Callable, exported: Callable, obs: np.ndarray, batch: int, singles: int,
             noise: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference at ``batch``, the exported model at ``batch`` and at batch 1 over the first ``singles``."""
    def rows(i, j):
        return (obs[i:j],) if noise is None else (obs[i:j], noise[i:j])

    ref = np.concatenate([np.asarray(reference(*rows(i, i + batch))) for i in range(0, len(obs), batch)])
    out = np.concatenate([np.asarray(exported(*rows(i, i + batch))) for i in range(0, len(obs), batch)])
    out1 = np.stack([np.asarray(exported(*rows(i, i + 1)))[0] for i in range(min(singles, len(obs)))])
    return ref, out, out1


def selection_parity(reference: Callable, exported: Callable, scored_reference: Callable, scored_exported: Callable,
                     obs: np.ndarray, noise: np.ndarray, act_dim: int, tol: float, batch: int = 64,
                     singles: int = 1000) -> dict:
    """Parity of a family that picks the best of N candidates by Q (IDQL, CAC), whose action can flip at a
    near-tie of two scores however close the engines' arithmetic is.

    ``scored_*`` return the candidates and their scores, flattened to (B, N*A + N). The gate holds if the
    exported candidates match within ``tol``, the exported scores within ``tol`` relative to the scores'
    scale, and every row whose action differs by more than ``tol`` is a near-tie: the exported action is one
    of the reference's candidates (within ``tol``) whose reference score is within twice the measured score
    error of the best one (the exported graph ranked them the other way round within its error).
    """
    ref_a, out_a, out_a1 = _outputs(reference, exported, obs, batch, singles, noise)
    ref_s, out_s, out_s1 = _outputs(scored_reference, scored_exported, obs, batch, singles, noise)
    n = ref_s.shape[1] // (act_dim + 1)
    cand = ref_s[:, : n * act_dim].reshape(len(obs), n, act_dim).astype(np.float64)
    scores = ref_s[:, n * act_dim:].astype(np.float64)
    cand_err = max(np.abs(out_s[:, : n * act_dim] - ref_s[:, : n * act_dim]).max(),
                   np.abs(out_s1[:, : n * act_dim] - ref_s[: len(out_s1), : n * act_dim]).max())
    score_err = max(np.abs(out_s[:, n * act_dim:] - scores).max(),
                    np.abs(out_s1[:, n * act_dim:] - scores[: len(out_s1)]).max())
    scale = max(1.0, float(np.abs(scores).max()))
    flips, unexplained, max_gap = 0, 0, 0.0
    for out in (out_a, out_a1):
        for r in np.flatnonzero(np.abs(out - ref_a[: len(out)]).max(axis=1) > tol):
            flips += 1
            gap = _tie_gap(cand[r], scores[r], out[r], 2 * score_err, tol)
            max_gap = max(max_gap, gap)
            unexplained += not gap <= 2 * score_err
    return {"candidates_max_abs": float(cand_err), "scores_max_abs": float(score_err), "scores_scale": scale,
            "flips": int(flips), "unexplained_flips": int(unexplained), "max_flip_gap": float(max_gap),
            "passed": bool(cand_err <= tol and score_err <= tol * scale and unexplained == 0)}


def _tie_gap(cand: np.ndarray, scores: np.ndarray, action: np.ndarray, margin: float, tol: float,
             most: int = 10) -> float:
    """How far below the best score the candidates are that ``action`` was picked from: the selection returns
    the mean of the candidates tied at the top (usually one), so ``action`` is the mean of some subset of the
    candidates within ``margin`` of the best; inf if it is none (or the near-tie set exceeds ``most``)."""
    near = np.flatnonzero(scores >= scores.max() - margin)
    if len(near) > most:
        return float("inf")
    for size in range(1, len(near) + 1):
        for subset in itertools.combinations(near, size):
            if np.abs(cand[list(subset)].mean(axis=0) - action).max() <= tol:
                return float(scores.max() - scores[list(subset)].min())
    return float("inf")
