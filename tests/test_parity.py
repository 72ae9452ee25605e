"""The export gate of a family that picks the best of N candidates by Q: a flip at a near-tie passes, any
other difference fails (``lac.export.parity.selection_parity``, numpy only)."""

import numpy as np

from lac.export.parity import selection_parity

N, A, R = 4, 2, 200  # candidates, action size, rows (2 flipped actions of 2R comparisons: 0.5%)


def _family(cand, scores):
    """Reference/exported pair as the export builds them: (obs, noise) -> action and -> candidates + scores."""

    def act(obs, noise):
        rows = obs[:, 0].astype(int)  # an observation is its row's index
        s = scores[rows]
        pick = (s >= s.max(axis=1, keepdims=True)).astype(np.float64)
        return (pick[..., None] * cand[rows]).sum(1) / pick.sum(1, keepdims=True)

    def scored(obs, noise):
        rows = obs[:, 0].astype(int)
        return np.concatenate([cand[rows].reshape(len(obs), -1), scores[rows]], axis=1)

    return act, scored


def _gate(ref_scores, out_scores, out_cand=None, act_scores=None, seed=0, nan_rows=()):
    """``act_scores``: the scores the exported action is chosen by, if not the ones its scored graph reports;
    ``nan_rows``: rows whose exported action is NaN."""
    rng = np.random.default_rng(seed)
    cand = rng.uniform(-1, 1, (R, ref_scores.shape[1], A))
    ref_act, ref_scored = _family(cand, ref_scores)
    out_act, out_scored = _family(cand if out_cand is None else out_cand, out_scores)
    if act_scores is not None:
        out_act, _ = _family(cand, act_scores)
    if nan_rows:
        chosen = out_act
        out_act = lambda o, z: np.where(np.isin(o[:, :1], nan_rows), np.nan, chosen(o, z))  # noqa: E731
    obs = np.arange(R, dtype=np.float64)[:, None] * np.ones((1, 3))
    return selection_parity(
        ref_act, out_act, ref_scored, out_scored, obs, np.zeros((R, 1)), A, tol=1e-5, batch=64, singles=R
    )


def test_a_flip_between_two_candidates_whose_scores_tie_within_the_engines_error_passes():
    scores = np.tile([-500.0, -500.0001, -510.0, -520.0], (R, 1))
    out = scores.copy()
    out[3, :2] = [-500.0001, -500.0]  # the exported scores differ by 1e-4 and rank the two the other way round
    sel = _gate(scores, out)
    assert sel["passed"] and sel["flips"] == 2 and sel["unexplained_flips"] == 0  # row 3 at batch 64 and batch 1
    assert abs(sel["max_flip_gap"] - 1e-4) < 1e-6 and abs(sel["scores_max_abs"] - 1e-4) < 1e-6


def test_the_bound_is_twice_the_score_error():
    """Exported scores within e of the reference's can rank two candidates 2e apart the other way round."""
    scores = np.tile([-500.0, -500.00015, -510.0, -520.0], (R, 1))
    out = scores.copy()
    out[3, :2] = [-500.00008, -500.00007]  # each within 8e-5 of the reference; the gap is 1.5e-4
    sel = _gate(scores, out)
    assert sel["passed"] and sel["scores_max_abs"] < sel["max_flip_gap"] <= 2 * sel["scores_max_abs"]


def test_nan_actions_fail_though_candidates_and_scores_match():
    scores = np.tile([-500.0, -510.0, -520.0, -530.0], (R, 1))
    sel = _gate(scores, scores, nan_rows=(2,))
    assert not sel["passed"] and sel["flips"] == 2 and sel["unexplained_flips"] == 2


def test_a_flip_among_many_near_tied_candidates_is_still_found():
    scores = np.full((R, 16), -500.0) - np.arange(16) * 1e-6  # 16 candidates within 1.5e-5 of the best
    out = scores.copy()
    out[4, 12] = -499.99999  # within 1e-5: the exported graph picks candidate 12
    sel = _gate(scores, out)
    assert sel["passed"] and sel["flips"] == 2


def test_too_many_flips_fail_even_at_near_ties():
    scores = np.tile([-500.0, -500.0001, -510.0, -520.0], (R, 1))
    out = scores.copy()
    out[:, :2] = [-500.0001, -500.0]  # every row flips: a flat critic, not a rare tie
    sel = _gate(scores, out)
    assert sel["unexplained_flips"] == 0 and sel["flip_fraction"] == 1.0 and not sel["passed"]


def test_an_exact_tie_in_the_exported_scores_averages_the_tied_candidates_and_passes():
    scores = np.tile([-500.0, -500.0001, -510.0, -520.0], (R, 1))
    out = scores.copy()
    out[5, 1] = -500.0  # exactly tied: the selection returns the mean of candidates 0 and 1
    sel = _gate(scores, out)
    assert sel["passed"] and sel["flips"] == 2


def test_scores_outside_their_tolerance_fail():
    scores = np.tile([-500.0, -500.0001, -510.0, -520.0], (R, 1))
    out = scores.copy()
    out[2, 2] = -499.0  # the exported critic scores a candidate 11 higher: not float error
    sel = _gate(scores, out)
    assert not sel["passed"] and sel["scores_max_abs"] > 1e-5 * sel["scores_scale"]


def test_picking_a_candidate_the_reference_scores_clearly_lower_fails():
    scores = np.tile([-500.0, -500.0001, -510.0, -520.0], (R, 1))
    picked = scores.copy()
    picked[2, 2] = -499.0  # the deployed graph picks candidate 2 (10 below the best) though its scores agree
    sel = _gate(scores, scores, act_scores=picked)
    assert not sel["passed"] and sel["flips"] == 2 and sel["unexplained_flips"] == 2
    assert sel["max_flip_gap"] > 2 * sel["scores_max_abs"]


def test_candidates_that_differ_fail_even_without_a_flip():
    scores = np.tile([-500.0, -510.0, -520.0, -530.0], (R, 1))
    cand = np.random.default_rng(0).uniform(-1, 1, (R, N, A))
    moved = cand.copy()
    moved[:, 3] += 1e-3  # a candidate never chosen, computed differently by the exported graph
    sel = _gate(scores, scores, out_cand=moved)
    assert sel["flips"] == 0 and sel["candidates_max_abs"] > 1e-4 and not sel["passed"]
