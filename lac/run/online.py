"""Offline-to-online fine-tuning (the FQL paper's protocol): after the offline steps, each gradient step follows one
environment step, whose transition joins the data the batches are drawn from.

The online transitions live in an `OnlineBuffer`, laid out as `lac.data.dataset.OfflineDataset`
rows (an episode's states, then its final state, which is not a transition), so the n-step windows of
`lac.data.dataset.nstep_indices` stop at an episode's end there as in the dataset. The buffer is bounded:
when it is full its oldest whole episodes go. `MixedSampler` draws each batch uniformly from the offline and
online transitions together (or half from each). `OnlineCollector` steps one environment with the current
actor and its exploration noise and resets it on termination and truncation. `lac.run.finetune` starts a
fine-tune of a finished run; the bookkeeping (`lac.run.bookkeeping`) builds these at its first online step.

Resume is exact: a checkpoint of the online phase saves the buffer (an ``.npz`` beside it, its sha256 in the
checkpoint), the exploration generator and the episode counter; the environment's state is rebuilt by re-seeding
the current episode's reset and replaying its actions from the buffer, checked against the stored observations.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from lac.core.atomic import atomic_savez
from lac.data.dataset import NStepSampler
from lac.data.user_data import to_env_action
from lac.run.checkpoint import CheckpointError
from lac.run.errors import OnlineError
from lac.run.rundir import BUFFER_GLOB, buffer_name, list_checkpoints, step_of

_ARRAYS = ("observations", "actions", "rewards", "masks", "valids", "ends")


class OnlineBuffer:
    """Online transitions as dataset rows, at most ``capacity`` rows (each episode takes its length plus one)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.observations = np.zeros((self.capacity, obs_dim), np.float32)
        self.actions = np.zeros((self.capacity, act_dim), np.float32)
        self.rewards = np.zeros(self.capacity, np.float32)
        self.masks = np.ones(self.capacity, np.float32)
        self.valids = np.zeros(self.capacity, bool)
        self.ends = np.full(self.capacity, -1, np.int64)
        self._valid = np.zeros(self.capacity, np.int64)
        self.size = 0  # rows in use, the current state's included
        self.n_valid = 0  # transitions
        self.episode_start = 0  # the current episode's first row
        self.dropped_episodes = 0

    @property
    def valid_index(self) -> np.ndarray:
        return self._valid[: self.n_valid]

    def begin(self, obs: np.ndarray) -> None:
        """Start an episode at its reset observation."""
        self._make_room(current_from=self.size)
        self.episode_start = self.size
        self._state_row(self.size, obs)
        self.size += 1

    def add(self, action: np.ndarray, reward: float, mask: float, next_obs: np.ndarray) -> None:
        """The transition from the current state (the last row) by ``action``; ``next_obs`` becomes the current
        state (an episode's final state when it ends there). ``mask`` 0: a terminal, no bootstrap after it."""
        self._make_room(current_from=self.episode_start)
        t = self.size - 1
        self.actions[t], self.rewards[t], self.masks[t], self.valids[t] = action, reward, mask, True
        self._valid[self.n_valid] = t
        self.n_valid += 1
        self.ends[self.episode_start : t + 1] = t  # an unfinished episode's windows end at its latest transition
        self._state_row(t + 1, next_obs)
        self.size += 1

    def _state_row(self, i: int, obs: np.ndarray) -> None:
        """Row ``i`` becomes a state with no action taken yet: whatever a dropped episode left there is cleared
        (a window that ends at this state reads its action as the next one, and a resumed buffer has zeros)."""
        self.observations[i] = obs
        self.actions[i], self.rewards[i], self.masks[i] = 0.0, 0.0, 1.0

    def _make_room(self, current_from: int) -> None:
        """Free at least one row, dropping the oldest whole episodes (an eighth of the buffer at a time) if full."""
        if self.size < self.capacity:
            return
        cut = 0
        while cut < current_from and (cut == 0 or cut < self.capacity // 8):
            end = int(self.ends[cut])
            if end < 0:  # a reset observation whose episode never took a step (it ended at once)
                cut += 1
                continue
            nxt = end + 2  # past the episode's final state
            if nxt > current_from:
                break
            cut = nxt
            self.dropped_episodes += 1
        if cut == 0:
            raise OnlineError(
                f"the online buffer ({self.capacity} rows) cannot hold one episode: raise --online-buffer-size"
            )
        keep = slice(cut, self.size)
        for name in _ARRAYS:
            a = getattr(self, name)
            a[: self.size - cut] = a[keep]
        self.ends[: self.size - cut] -= np.where(self.ends[: self.size - cut] >= 0, cut, 0)
        self.valids[self.size - cut : self.size] = False
        self.ends[self.size - cut : self.size] = -1
        first = int(np.searchsorted(self._valid[: self.n_valid], cut))
        self._valid[: self.n_valid - first] = self._valid[first : self.n_valid] - cut
        self.n_valid -= first
        self.size -= cut
        self.episode_start -= cut

    def current_actions(self) -> np.ndarray:
        """The actions the current episode has taken so far (what a resume replays)."""
        return self.actions[self.episode_start : self.size - 1]

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {name: getattr(self, name)[: self.size] for name in _ARRAYS}
        out["counters"] = np.array([self.size, self.episode_start, self.dropped_episodes], np.int64)
        return out

    def load_arrays(self, d: dict[str, np.ndarray]) -> None:
        size, start, dropped = (int(x) for x in d["counters"])
        if size > self.capacity:
            raise OnlineError(f"the saved online buffer has {size} rows, over --online-buffer-size {self.capacity}")
        for name in _ARRAYS:
            getattr(self, name)[:size] = d[name]
        self.size, self.episode_start, self.dropped_episodes = size, start, dropped
        valid = np.flatnonzero(self.valids[:size])
        self._valid[: len(valid)] = valid
        self.n_valid = len(valid)


class MixedSampler:
    """n-step batches from the offline dataset and the online buffer: uniform over their transitions together
    (``half`` False), or half of each batch from each once the buffer has any. The offline sampler's generator
    draws everything, so a checkpoint's sampler state covers both."""

    def __init__(self, offline: NStepSampler, buffer: OnlineBuffer, half: bool = False):
        self.offline, self.buffer, self.half = offline, buffer, bool(half)
        self.online = NStepSampler(
            buffer,  # type: ignore[arg-type]  (the buffer has the dataset's arrays)
            offline.n,
            offline.gamma,
            offline.batch_size,
            reward_scale=offline.reward_scale,
            reward_shift=offline.reward_shift,
            action_clip=offline.action_clip,
            next_actions=offline.next_actions,
        )

    def get_state(self) -> dict:
        return self.offline.get_state()

    def set_state(self, state: dict) -> None:
        self.offline.set_state(state)

    def sample(self) -> dict[str, np.ndarray]:
        rng, b = self.offline.rng, self.offline.batch_size
        off_index, n_on = self.offline.ds.valid_index, self.buffer.n_valid
        if self.half and n_on:
            k = b // 2
            u_on = rng.integers(0, n_on, size=k)
            u_off = rng.integers(0, len(off_index), size=b - k)
        else:
            u = rng.integers(0, len(off_index) + n_on, size=b)
            u_off, u_on = u[u < len(off_index)], u[u >= len(off_index)] - len(off_index)
        parts = [self.offline.gather(off_index[u_off])]
        if len(u_on):
            parts.append(self.online.gather(self.buffer.valid_index[u_on]))
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def online_episode_seed(seed: int, episode: int) -> int:
    """The reset seed of the ``episode``-th online episode of a run seeded ``seed`` (apart from evaluation's)."""
    return 7_000_000_007 + seed * 1_000_003 + episode


class OnlineCollector:
    """One environment stepped by the current actor: exploration, resets, the buffer, episode statistics."""

    def __init__(self, agent, cfg, env, buffer: OnlineBuffer, space: dict):
        self.agent, self.cfg, self.env, self.buffer = agent, cfg, env, buffer
        self.low, self.high = space["low"], space["high"]
        self.rng = np.random.default_rng([cfg.seed, 43])
        self.fn = agent.jit_act()
        self.noise_shape = agent.family.noise_shape()
        self.episode, self.t = 0, 0
        self.finished: list[dict] = []  # each online episode's return, length and success
        self.ret = 0.0
        self.obs: np.ndarray | None = None

    def start(self) -> None:
        obs, _ = self.env.reset(seed=online_episode_seed(self.cfg.seed, self.episode))
        self.obs = np.asarray(obs, np.float32)
        self.buffer.begin(self.obs)
        self.t, self.ret = 0, 0.0

    def action(self, state) -> np.ndarray:
        """The actor's action at the current state with exploration, in [-1, 1]."""
        ap, cp = self.agent.deployed(state)
        z = self.rng.standard_normal((1, *self.noise_shape), dtype=np.float32) if self.noise_shape else None
        a = np.asarray(self.fn(ap, cp, self.obs, z), np.float32)
        if not self.noise_shape and self.cfg.online_noise > 0:
            a = a + self.cfg.online_noise * self.rng.standard_normal(a.shape, dtype=np.float32)
        return np.clip(a, -1.0, 1.0)

    def step(self, state) -> None:
        """One environment step and its transition; an episode that ends is recorded and the next begins."""
        if self.obs is None:
            self.start()
        a = self.action(state)
        obs, reward, terminated, truncated, info = self.env.step(to_env_action(a, self.low, self.high))
        obs = np.asarray(obs, np.float32)
        self.buffer.add(a, float(reward), 0.0 if terminated else 1.0, obs)
        self.t += 1
        self.ret += float(reward)
        self.obs = obs
        if terminated or truncated:
            s = info.get("success", info.get("is_success"))
            success = None if s is None else float(s)
            self.finished.append({"episode": self.episode, "return": self.ret, "length": self.t, "success": success})
            self.episode += 1
            self.start()

    def get_state(self) -> dict:
        return {
            "rng": self.rng.bit_generator.state,
            "episode": self.episode,
            "t": self.t,
            "ret": self.ret,
            "finished": self.finished,
        }

    def set_state(self, saved: dict) -> None:
        """Restore the collector and rebuild the environment's state: the episode's seeded reset, then its actions
        replayed from the buffer; each replayed observation must be the stored one (else the env is not
        deterministic and the run cannot resume exactly)."""
        self.rng.bit_generator.state = saved["rng"]
        self.episode, self.t, self.ret, self.finished = saved["episode"], saved["t"], saved["ret"], saved["finished"]
        obs, _ = self.env.reset(seed=online_episode_seed(self.cfg.seed, self.episode))
        start = self.buffer.episode_start
        rows = self.buffer.observations
        same = np.array_equal(np.asarray(obs, np.float32), rows[start])
        for i, a in enumerate(self.buffer.current_actions()):
            if not same:
                break
            obs, *_ = self.env.step(to_env_action(a, self.low, self.high))
            same = np.array_equal(np.asarray(obs, np.float32), rows[start + i + 1])
        if not same:
            raise OnlineError(
                "replaying the online episode in progress did not reproduce its stored observations: the "
                "environment is not deterministic, so this run cannot resume exactly"
            )
        self.obs = rows[self.buffer.size - 1].copy()

    def summary(self, last: int = 10) -> dict:
        """The online episodes so far and the success of the last ``last`` of them."""
        done = self.finished[-last:]
        ok = [e["success"] for e in done if e["success"] is not None]
        return {"online_episodes": len(self.finished), "online_success_recent": float(np.mean(ok)) if ok else None}


def buffer_path(ckpt_dir: Path, step: int) -> Path:
    """Where the online buffer of the checkpoint at ``step`` lives (beside it, named as lac.run.rundir names it)."""
    return Path(ckpt_dir) / buffer_name(step)


def save_buffer(ckpt_dir: Path, step: int, buffer: OnlineBuffer) -> dict:
    """Write the buffer beside the step's checkpoint; what the checkpoint records of it (its file and sha256)."""
    path = buffer_path(ckpt_dir, step)
    Path(ckpt_dir).mkdir(parents=True, exist_ok=True)
    atomic_savez(path, buffer.to_arrays(), compressed=False)
    return {"file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def load_buffer(ckpt_dir: Path, record: dict, buffer: OnlineBuffer) -> None:
    """Fill ``buffer`` from the file a checkpoint names, after checking its sha256."""
    path = Path(ckpt_dir) / record["file"]
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"the online buffer {path} of this checkpoint cannot be read ({e.strerror or e})") from e
    if hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise CheckpointError(f"the online buffer {path} failed its integrity check: the file is corrupted")
    with np.load(path, allow_pickle=False) as d:
        buffer.load_arrays({k: d[k] for k in d.files})


def prune_buffers(ckpt_dir: Path) -> None:
    """Remove the buffer files whose checkpoint is gone."""
    ckpt_dir = Path(ckpt_dir)
    kept = {buffer_path(ckpt_dir, step_of(c)).name for c in list_checkpoints(ckpt_dir)}
    for p in ckpt_dir.glob(BUFFER_GLOB):
        if p.name not in kept:
            p.unlink(missing_ok=True)
