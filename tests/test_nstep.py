"""n-step windows against a brute-force loop over random trajectories with terminals and time limits."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lac.data.dataset import NStepSampler, OfflineDataset, random_batch


def build(lengths, rng, p_terminal):
    """Compact layout: each trajectory has `length` transitions then its final state (not valid)."""
    obs, rew, masks, valids, last = [], [], [], [], []
    for L in lengths:
        for t in range(L + 1):
            obs.append([len(obs)])  # observation = its own row index
            rew.append(rng.normal())
            masks.append(0.0 if rng.random() < p_terminal else 1.0)
            valids.append(t < L)
            last.append(t == L - 1)
    a = np.zeros((len(obs), 1))
    return OfflineDataset.from_trajectory_flags(
        np.array(obs, float), a, np.array(rew), np.array(masks), np.array(valids), np.array(last)
    )


def brute_force(ds, t, n, gamma):
    """Walk the window one step at a time."""
    G, k = 0.0, 0
    while True:
        G += gamma**k * ds.rewards[t + k]
        if ds.masks[t + k] == 0.0:  # terminal: no bootstrap
            return G, t + k + 1, 0.0, k + 1
        if t + k == ds.ends[t] or k + 1 == n:  # time limit / end of trajectory, or full window
            return G, t + k + 1, gamma ** (k + 1), k + 1
        k += 1


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=6),
    n=st.integers(1, 6),
    gamma=st.floats(0.5, 0.999),
    p_terminal=st.sampled_from([0.0, 0.1, 0.5]),
    seed=st.integers(0, 10_000),
)
def test_nstep_matches_brute_force(lengths, n, gamma, p_terminal, seed):
    ds = build(lengths, np.random.default_rng(seed), p_terminal)
    sampler = NStepSampler(ds, n, gamma, batch_size=4, seed=seed)
    batch = sampler.gather(ds.valid_index)
    for i, t in enumerate(ds.valid_index):
        G, nxt, disc, m = brute_force(ds, t, n, gamma)
        assert np.isclose(batch["returns"][i], G, rtol=1e-5, atol=1e-5)
        assert batch["next_observations"][i, 0] == nxt
        assert np.isclose(batch["discounts"][i], disc, rtol=1e-6)
        assert batch["steps"][i] == m
        # the window never crosses into another trajectory
        assert nxt <= ds.ends[t] + 1


def test_sampler_draws_only_valid_rows_and_is_reproducible():
    ds = build([5, 7, 3], np.random.default_rng(0), 0.2)
    a = NStepSampler(ds, 4, 0.99, 512, seed=3).sample()
    b = NStepSampler(ds, 4, 0.99, 512, seed=3).sample()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert set(a["observations"][:, 0].astype(int)) <= set(ds.valid_index.tolist())
    assert a["returns"].dtype == np.float32 and a["observations"].shape == (512, 1)


def test_reward_scale_applies_to_returns():
    ds = build([6], np.random.default_rng(1), 0.0)
    raw = NStepSampler(ds, 3, 0.9, 4).gather(ds.valid_index)["returns"]
    scaled = NStepSampler(ds, 3, 0.9, 4, reward_scale=1 / 9).gather(ds.valid_index)["returns"]
    np.testing.assert_allclose(scaled, raw / 9, rtol=1e-5)


def test_a_random_batch_has_the_sampler_s_keys_dtypes_and_row_shapes():
    """random_batch (updates without data: tests, benchmarks) stands in for a sampled batch key for key."""
    ds = build([5, 7, 3], np.random.default_rng(0), 0.2)
    sampled = NStepSampler(ds, 4, 0.99, 8, seed=0, next_actions=True).sample()
    fake = random_batch(np.random.default_rng(0), 8, obs_dim=1, act_dim=1, next_actions=True)
    assert set(fake) == set(sampled) - {"steps"}  # every key an update reads (steps: the window's length, a record)
    assert all(fake[k].dtype == sampled[k].dtype and fake[k].shape == sampled[k].shape for k in fake)
    assert (fake["returns"] <= 0).all() and (np.abs(fake["actions"]) <= 1).all()
