"""n-step sampler cost per batch of 256 for two dataset sizes (it should not depend on the size).

python benchmarks/sampler.py
"""

import time

import numpy as np

from lac.data.dataset import NStepSampler, OfflineDataset


def synthetic(transitions: int, obs_dim: int = 55, act_dim: int = 5, episode: int = 1000):
    rng = np.random.default_rng(0)
    episodes = transitions // episode
    rows = episodes * (episode + 1)
    valids = np.ones(rows, bool)
    valids[episode :: episode + 1] = False  # final state of each episode
    last = np.zeros(rows, bool)
    last[episode - 1 :: episode + 1] = True
    return OfflineDataset.from_trajectory_flags(
        rng.normal(size=(rows, obs_dim)).astype(np.float32),
        rng.uniform(-1, 1, (rows, act_dim)).astype(np.float32),
        -rng.integers(0, 10, rows).astype(np.float32),
        (rng.random(rows) > 0.002).astype(np.float32),
        valids,
        last,
    )


def main():
    print(f"{'transitions':>12s} {'us/batch(256)':>14s}")
    for n in (10_000, 1_000_000):
        ds = synthetic(n)
        s = NStepSampler(ds, 4, 0.995, 256, seed=0)
        for _ in range(50):
            s.sample()
        reps = 2000
        t = time.perf_counter()
        for _ in range(reps):
            s.sample()
        print(f"{ds.size:12d} {1e6 * (time.perf_counter() - t) / reps:14.1f}")


if __name__ == "__main__":
    main()
