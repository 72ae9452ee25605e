"""Users' trajectory files (D4RL-style keys) -> the compact dataset: every transition kept exactly, bad input
refused."""

import numpy as np
import pytest

from lac.data.dataset import NStepSampler
from lac.data.trajectories import TrajectoryDataError, from_arrays, load


def episodes(seed=0, count=12, obs_dim=3, act_dim=2):
    """Random episodes ending by a terminal, a time limit, or (the last) the data's end."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")}
    for e in range(count):
        length = int(rng.integers(1, 9))
        s = rng.normal(size=obs_dim)
        end = rng.choice(["terminal", "timeout"]) if e < count - 1 else "data"
        for t in range(length):
            s2 = rng.normal(size=obs_dim)
            rows["observations"].append(s)
            rows["next_observations"].append(s2)
            rows["actions"].append(rng.uniform(-1, 1, act_dim))
            rows["rewards"].append(float(rng.normal()))
            rows["terminals"].append(t == length - 1 and end == "terminal")
            rows["timeouts"].append(t == length - 1 and end == "timeout")
            s = s2
    return {k: np.asarray(v, np.float64 if k != "terminals" and k != "timeouts" else bool) for k, v in rows.items()}


def transitions(ds):
    """Every valid transition of a dataset through the sampler at n=1: (s, a, r, s', bootstrap)."""
    sampler = NStepSampler(ds, 1, 0.9, 1)
    b = sampler.gather(ds.valid_index)
    return {
        (tuple(np.round(o, 5)), tuple(np.round(a, 5)), round(float(r), 5), tuple(np.round(o2, 5)), float(d) > 0)
        for o, a, r, o2, d in zip(b["observations"], b["actions"], b["returns"], b["next_observations"], b["discounts"])
    }


def expected(d, with_next=True):
    out = set()
    n = len(d["rewards"])
    for t in range(n):
        if not with_next and (d["timeouts"][t] or t == n - 1):
            continue  # no next state in the file
        nxt = d["next_observations"][t]
        key = (
            tuple(np.round(d["observations"][t].astype(np.float32), 5)),
            tuple(np.round(d["actions"][t].astype(np.float32), 5)),
            round(float(np.float32(d["rewards"][t])), 5),
            tuple(np.round(nxt.astype(np.float32), 5)),
            not d["terminals"][t],
        )
        out.add(key)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_transition_is_kept_with_its_next_state_and_bootstrap_flag(seed):
    d = episodes(seed)
    ds = from_arrays(d)
    assert ds.size == len(d["rewards"])
    assert transitions(ds) == expected(d)
    assert ds.observations.dtype == np.float32


@pytest.mark.parametrize("seed", [0, 1])
def test_without_next_observations_time_limit_ends_are_dropped_and_the_rest_kept(seed):
    d = episodes(seed)
    nxt = d.pop("next_observations")
    ds = from_arrays(d)
    d["next_observations"] = nxt  # for the expectation only: within an episode it equals the next row
    got = transitions(ds)
    # A terminal's next state is never used (its bootstrap is 0); compare the rest exactly.
    assert {t for t in got if t[4]} == {t for t in expected(d, with_next=False) if t[4]}
    assert len(got) == len(expected(d, with_next=False))


def test_nstep_windows_stop_at_episode_ends():
    d = episodes(3)
    ds = from_arrays(d)
    b = NStepSampler(ds, 4, 0.9, 1).gather(ds.valid_index)
    # Brute force: walk each episode from each step.
    n = len(d["rewards"])
    ref = []
    for t in range(n):
        g, k = 0.0, 0
        while True:
            g += 0.9**k * np.float32(d["rewards"][t + k])
            k += 1
            if d["terminals"][t + k - 1]:
                disc = 0.0
                break
            if d["timeouts"][t + k - 1] or t + k == n or k == 4:
                disc = 0.9**k
                break
        ref.append((g, disc))
    assert np.allclose(b["returns"], [g for g, _ in ref], atol=1e-4)
    assert np.allclose(b["discounts"], [x for _, x in ref], atol=1e-6)


def test_npz_and_a_directory_of_npy_files_give_the_same_dataset(tmp_path):
    d = episodes(4)
    np.savez(tmp_path / "data.npz", **d)
    (tmp_path / "arrays").mkdir()
    for k, v in d.items():
        np.save(tmp_path / "arrays" / f"{k}.npy", v.astype(np.float32) if v.dtype == np.float64 else v)
    a, b = load(tmp_path / "data.npz"), load(tmp_path / "arrays")
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.valids, b.valids)
    assert np.array_equal(a.ends, b.ends) and np.array_equal(a.masks, b.masks)


def test_a_float32_npy_directory_is_memory_mapped_not_copied(tmp_path):
    d = episodes(5)
    d.pop("next_observations")
    for k, v in d.items():
        np.save(tmp_path / f"{k}.npy", v.astype(np.float32) if v.dtype == np.float64 else v)
    ds = load(tmp_path)
    base = ds.observations
    while getattr(base, "base", None) is not None and not isinstance(base, np.memmap):
        base = base.base
    assert isinstance(base, np.memmap)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: d.pop("timeouts"), "lacks the keys"),
        (lambda d: d["observations"].__setitem__((3, 1), np.nan), "observations has a NaN or inf at row 3"),
        (lambda d: d["rewards"].__setitem__(5, np.inf), "rewards has a NaN or inf at row 5"),
        (lambda d: d.__setitem__("observations", d["observations"].reshape(len(d["rewards"]), 3, 1)), "flat vectors"),
        (lambda d: d.__setitem__("actions", d["actions"][:-1]), "actions has"),
        (lambda d: d["actions"].__setitem__((2, 0), 1.5), "outside the action space"),
    ],
)
def test_bad_input_is_a_clear_error_before_training(tmp_path, change, match):
    d = episodes(6)
    change(d)
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(TrajectoryDataError, match=match):
        load(tmp_path / "bad.npz", action_low=-np.ones(2), action_high=np.ones(2))


def test_object_arrays_are_refused_without_unpickling(tmp_path):
    d = episodes(7)
    d["observations"] = np.array([object()] * len(d["rewards"]), dtype=object)
    np.savez(tmp_path / "pickled.npz", **d)
    with pytest.raises(TrajectoryDataError, match="without pickle"):
        load(tmp_path / "pickled.npz")


def test_a_wrong_action_dimension_against_the_env_is_named(tmp_path):
    d = episodes(8)
    np.savez(tmp_path / "d.npz", **d)
    with pytest.raises(TrajectoryDataError, match="actions have 2 dimensions"):
        load(tmp_path / "d.npz", action_low=-np.ones(3), action_high=np.ones(3))
