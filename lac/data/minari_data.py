"""Users' own data from Minari: a local dataset -> the compact ``OfflineDataset`` (one float32 copy).

Only datasets already on disk are read (``minari.load_dataset(id, download=False)``); getting one
is Minari's own ``minari download ID``. A Minari episode holds ``T + 1`` observations (the last is
the final state) and ``T`` actions, rewards, terminations and truncations, which is the compact
layout itself: each episode's rows are copied once into arrays allocated for the whole dataset.
"""

from __future__ import annotations

import numpy as np

from lac.core.evaluate import quiet_env_construction
from lac.data.dataset import OfflineDataset
from lac.data.trajectories import TrajectoryDataError, check_action_bounds, first_nonfinite, flat_box

PREFIX = "minari:"


class MinariError(TrajectoryDataError):
    """A Minari dataset that is missing or cannot be trained on."""


def _minari():
    try:
        import minari  # (the minari extra)
    except ImportError as e:
        raise MinariError(
            "the minari package is not installed: pip install 'lac-rl[minari]' (or train from an .npz of trajectories)"
        ) from e
    return minari


def open_dataset(dataset_id: str):
    """The local Minari dataset ``dataset_id``; a missing one is an error that lists the local ones."""
    minari = _minari()
    local = sorted(minari.list_local_datasets())
    if dataset_id not in local:
        from minari.storage import get_dataset_path  # (the minari extra)

        have = ", ".join(local) if local else "none"
        raise MinariError(
            f"no local Minari dataset {dataset_id!r} in {get_dataset_path()} (local datasets: {have}). "
            f"Nothing is downloaded here; fetch it with Minari's own `minari download {dataset_id}` "
            f"or point MINARI_DATASETS_PATH at the folder that holds it"
        )
    return minari.load_dataset(dataset_id, download=False)


def spaces(ds, dataset_id: str):
    source = f"{PREFIX}{dataset_id}"
    return flat_box(ds.observation_space, "observation", source), flat_box(ds.action_space, "action", source)


def env_ids(ds) -> tuple[str | None, str | None]:
    """The ids of the environment that collected the data and of its evaluation environment, if recorded."""
    spec = getattr(ds, "env_spec", None)
    eval_spec = getattr(ds, "_eval_env_spec", None)
    return (spec.id if spec is not None else None), (eval_spec.id if eval_spec is not None else None)


def recover_environment(dataset_id: str):
    """The environment the dataset records for evaluation (else the one that collected it), as Minari makes it."""
    try:
        with quiet_env_construction():
            return open_dataset(dataset_id).recover_environment(eval_env=True)
    except Exception as e:  # a missing package or an unregistered id
        raise MinariError(
            f"minari:{dataset_id}: its environment cannot be made ({type(e).__name__}: {e}); install "
            f"what it needs or give --eval-env ID"
        ) from e


def load(dataset_id: str, progress: bool = False) -> tuple[OfflineDataset, object, object, tuple]:
    """``(dataset, observation_space, action_space, env_ids(...))`` of a local Minari dataset, validated."""
    ds = open_dataset(dataset_id)
    obs_space, act_space = spaces(ds, dataset_id)
    source = f"minari:{dataset_id}"
    n_ep, steps = int(ds.total_episodes), int(ds.total_steps)
    if n_ep == 0 or steps == 0:
        raise MinariError(f"{source} holds no steps")
    rows = steps + n_ep
    obs = np.empty((rows, obs_space.shape[0]), np.float32)
    act = np.zeros((rows, act_space.shape[0]), np.float32)
    rew = np.zeros(rows, np.float32)
    masks = np.ones(rows, np.float32)
    valids = np.zeros(rows, bool)
    last = np.zeros(rows, bool)
    episodes = ds.iterate_episodes()
    if progress:
        from tqdm import tqdm  # (the train extra)

        episodes = tqdm(episodes, total=n_ep, desc=f"reading {source}", unit="ep", leave=False)
    row = 0
    for ep in episodes:
        t = len(ep.rewards)
        if t == 0:
            raise MinariError(f"{source}: episode {ep.id} has no steps")
        if row + t + 1 > rows:
            raise MinariError(f"{source}: its episodes hold more steps than its metadata's total_steps {steps}")
        o, a = np.asarray(ep.observations), np.asarray(ep.actions)
        if o.shape != (t + 1, obs.shape[1]) or a.shape != (t, act.shape[1]):
            raise MinariError(
                f"{source}: episode {ep.id} has observations {o.shape} and actions {a.shape}; "
                f"expected ({t + 1}, {obs.shape[1]}) and ({t}, {act.shape[1]})"
            )
        for name, x in (("observations", o), ("actions", a), ("rewards", ep.rewards)):
            bad = first_nonfinite(np.asarray(x))
            if bad is not None:
                raise MinariError(f"{source}: episode {ep.id} has a NaN or inf in its {name} at step {bad}")
        obs[row : row + t + 1] = o
        act[row : row + t] = a
        rew[row : row + t] = ep.rewards
        masks[row : row + t] = ~np.asarray(ep.terminations, bool)
        valids[row : row + t] = True
        last[row + t - 1] = True  # the episode's end: a termination zeroes the bootstrap, anything else keeps it
        row += t + 1
    if row != rows:
        raise MinariError(f"{source}: its episodes hold {row - n_ep} steps, its metadata says {steps}")
    check_action_bounds(act[valids], act_space.low, act_space.high, source)
    return (OfflineDataset.from_trajectory_flags(obs, act, rew, masks, valids, last), obs_space, act_space, env_ids(ds))
