"""Compact offline datasets and the vectorised n-step sampler (Appendix B, eq. 6)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class OfflineDataset:
    """Transitions stored once, without duplicated next observations.

    Row ``t`` holds ``s_t``; when ``valids[t]`` it is also a transition ``(s_t, a_t, r_t, s_{t+1})``
    whose next state is row ``t + 1``. ``masks[t] == 0`` marks a terminal (task solved: no bootstrap
    after ``r_t``); ``ends[t]`` is the last valid row of ``t``'s trajectory (a time limit or the end
    of the data).
    """

    observations: np.ndarray  # [N, obs_dim] float32
    actions: np.ndarray  # [N, act_dim] float32
    rewards: np.ndarray  # [N] float32
    masks: np.ndarray  # [N] float32
    valids: np.ndarray  # [N] bool
    ends: np.ndarray = field(repr=False)  # [N] int64
    valid_index: np.ndarray = field(repr=False)  # indices of valid rows
    known_stats: dict | None = field(default=None, repr=False, compare=False)  # stats() as a cache's manifest has it

    @classmethod
    def from_compact(cls, d: dict[str, np.ndarray]) -> OfflineDataset:
        """Build from an OGBench compact dataset dict (``compact_dataset=True``: has ``valids``)."""
        valids = np.asarray(d["valids"]) > 0.5
        traj_last = (np.asarray(d["terminals"]) > 0.5) & valids
        return cls.from_trajectory_flags(d["observations"], d["actions"], d["rewards"], d["masks"], valids, traj_last)

    @classmethod
    def from_trajectory_flags(cls, observations, actions, rewards, masks, valids, traj_last) -> OfflineDataset:
        """``traj_last[t]``: row ``t`` is the last transition of its trajectory (row ``t+1`` is its final state)."""
        valids = np.asarray(valids, dtype=bool)
        traj_last = np.asarray(traj_last, dtype=bool) & valids
        n = len(valids)
        if not (len(observations) == len(actions) == len(rewards) == len(masks) == n):
            raise ValueError("observations, actions, rewards, masks and valids must have the same length")
        valid_index = np.flatnonzero(valids)
        if len(valid_index) == 0:
            raise ValueError("dataset has no valid transitions")
        if valid_index[-1] >= n - 1:
            raise ValueError("the last row cannot be a valid transition: its next state is missing")
        end_rows = np.flatnonzero(traj_last)
        # A trajectory that runs to the end of the data without a flag ends at the last valid row.
        if len(end_rows) == 0 or end_rows[-1] < valid_index[-1]:
            end_rows = np.append(end_rows, valid_index[-1])
        ends = np.full(n, -1, dtype=np.int64)
        ends[valid_index] = end_rows[np.searchsorted(end_rows, valid_index)]
        return cls(
            observations=np.ascontiguousarray(observations, dtype=np.float32),
            actions=np.ascontiguousarray(actions, dtype=np.float32),
            rewards=np.asarray(rewards, dtype=np.float32),
            masks=np.asarray(masks, dtype=np.float32),
            valids=valids,
            ends=ends,
            valid_index=valid_index,
        )

    @property
    def size(self) -> int:
        """Number of transitions."""
        return len(self.valid_index)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def stats(self) -> dict:
        """Size, episodes, reward range and success fraction: the cache's record of them, else read in chunks."""
        if self.known_stats is not None:
            return dict(self.known_stats)
        n_ep, n_success, r_sum = 0, 0, 0.0
        r_min, r_max = np.inf, -np.inf
        for lo in range(0, self.size, _CHUNK):
            vi = np.asarray(self.valid_index[lo : lo + _CHUNK])
            r = np.asarray(self.rewards[vi], dtype=np.float64)
            r_min, r_max, r_sum = min(r_min, r.min()), max(r_max, r.max()), r_sum + r.sum()
            n_ep += int(np.sum(self.ends[vi] == vi))
            n_success += int(np.sum(self.masks[vi] == 0.0))
        return {
            "transitions": int(self.size),
            "episodes": n_ep,
            "obs_dim": int(self.obs_dim),
            "act_dim": int(self.act_dim),
            "reward_min": float(r_min),
            "reward_max": float(r_max),
            "reward_mean": float(r_sum / self.size),
            "success_fraction": float(n_success / self.size),
        }


_CHUNK = 1 << 22


def nstep_indices(ends: np.ndarray, masks: np.ndarray, idx: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Which of the ``n`` window steps of each start row enter the return, and whether a terminal was hit.

    Step ``k`` is included when ``t+k`` is still in the trajectory and no terminal occurred at
    ``t..t+k-1``. Returns ``(included [B, n] bool, terminal_hit [B] bool)``.
    """
    k = np.arange(n)
    rows = idx[:, None] + k[None, :]  # [B, n]
    in_traj = rows <= ends[idx][:, None]
    safe = np.minimum(rows, len(masks) - 1)
    m = np.where(in_traj, masks[safe], 0.0)
    # alive before step k: product of masks of steps < k (exclusive cumulative product).
    alive = np.concatenate([np.ones((len(idx), 1)), np.cumprod(m, axis=1)[:, :-1]], axis=1) > 0.5
    included = in_traj & alive
    terminal_hit = np.any(included & (m < 0.5), axis=1)
    return included, terminal_hit


class NStepSampler:
    """Draws batches of n-step transitions ``(s_t, a_t, G_t^(m), s_{t+m}, gamma^m * mask)`` (eq. 6).

    ``m <= n`` is the number of rewards in the window: windows never cross a trajectory end, a
    terminal inside the window ends it and zeroes the bootstrap, and a window cut by a time limit
    bootstraps from its last state with ``gamma^m``. Cost is O(batch * n), independent of the
    dataset size.
    """

    def __init__(
        self,
        dataset: OfflineDataset,
        n: int,
        gamma: float,
        batch_size: int,
        seed: int = 0,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        action_clip: float | None = None,
        next_actions: bool = False,
    ):
        """``action_clip``: dataset actions clipped to +-action_clip (the FQL repository's 1 - 1e-5);
        ``next_actions``: batches also hold the dataset's action at s_{t+m} (ReBRAC's critic penalty)."""
        if n < 1:
            raise ValueError(f"n-step horizon must be >= 1, got {n}")
        self.ds = dataset
        self.n = int(n)
        self.gamma = float(gamma)
        self.batch_size = int(batch_size)
        self.reward_scale = float(reward_scale)
        self.reward_shift = float(reward_shift)
        self.action_clip = None if action_clip is None else float(action_clip)
        self.next_actions = bool(next_actions)
        self.rng = np.random.default_rng(seed)
        self._powers = self.gamma ** np.arange(self.n + 1)

    def get_state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def sample(self, batch_size: int | None = None) -> dict[str, np.ndarray]:
        b = self.batch_size if batch_size is None else int(batch_size)
        ds = self.ds
        idx = ds.valid_index[self.rng.integers(0, len(ds.valid_index), size=b)]
        return self.gather(idx)

    def sample_many(self, k: int) -> dict[str, np.ndarray]:
        """``k`` batches stacked on a leading axis: exactly the next ``k`` calls of `sample`, in order."""
        batches = [self.sample() for _ in range(k)]
        return {key: np.stack([b[key] for b in batches]) for key in batches[0]}

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        ds = self.ds
        included, terminal_hit = nstep_indices(ds.ends, ds.masks, idx, self.n)
        rows = np.minimum(idx[:, None] + np.arange(self.n)[None, :], len(ds.rewards) - 1)
        r = ds.rewards[rows] * self.reward_scale + self.reward_shift
        returns = np.sum(np.where(included, r * self._powers[None, : self.n], 0.0), axis=1)
        m = included.sum(axis=1)
        discounts = self._powers[m] * (~terminal_hit)
        batch = {
            "observations": ds.observations[idx],
            "actions": self._clip(ds.actions[idx]),
            "returns": returns.astype(np.float32),
            "next_observations": ds.observations[idx + m],
            "discounts": discounts.astype(np.float32),
            "steps": m.astype(np.int32),
        }
        if self.next_actions:
            batch["next_actions"] = self._clip(ds.actions[idx + m])
        return batch

    def _clip(self, a: np.ndarray) -> np.ndarray:
        return a if self.action_clip is None else np.clip(a, -self.action_clip, self.action_clip)


def random_batch(
    rng: np.random.Generator,
    size: int,
    obs_dim: int,
    act_dim: int,
    max_return: float = 3.0,
    discount: float = 0.9,
    next_actions: bool = False,
) -> dict[str, np.ndarray]:
    """A batch with the keys an update reads from ``NStepSampler.sample``, drawn at random (an update without data).

    Args:
        rng: The generator to draw from.
        size: Transitions in the batch.
        obs_dim: Observation size.
        act_dim: Action size (actions uniform in [-1, 1]).
        max_return: The n-step returns are uniform in [-max_return, 0].
        discount: Every transition's discount to its bootstrap state (gamma^n, or 0 at an episode's end).
        next_actions: Add the dataset action at s_{t+n} (ReBRAC's target penalty needs it).

    Returns:
        The batch, float32 arrays keyed as the sampler keys them.
    """
    b = {
        "observations": rng.normal(size=(size, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
        "returns": -rng.uniform(0, max_return, size).astype(np.float32),
        "next_observations": rng.normal(size=(size, obs_dim)).astype(np.float32),
        "discounts": np.full(size, discount, np.float32),
    }
    if next_actions:
        b["next_actions"] = rng.uniform(-1, 1, (size, act_dim)).astype(np.float32)
    return b
