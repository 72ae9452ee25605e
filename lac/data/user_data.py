"""Users' own data (``Config.dataset``): a Minari dataset or a trajectory file, and its Gymnasium env.

The actor acts in [-1, 1] per dimension (tanh); an environment's action Box ``[low, high]`` is an
affine image of it. The data's actions are mapped into [-1, 1] here, once; evaluation and the
exported graph map the actor's output back (`to_env_action`), so ``policy.act(obs)`` returns
actions in the environment's own units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lac.core.evaluate import quiet_env_construction
from lac.data import minari_data, trajectories
from lac.data.dataset import OfflineDataset
from lac.data.trajectories import TrajectoryDataError, box_dict, flat_box


def label(dataset: str) -> str:
    """A short name for run directories: the Minari id or the file's stem, without slashes."""
    if dataset.startswith(minari_data.PREFIX):
        name = dataset[len(minari_data.PREFIX) :]
    else:
        p = Path(dataset)
        name = p.stem if p.suffix else p.name
    return name.replace("/", "-").replace("\\", "-") or "dataset"


def check_source(dataset: str) -> None:
    """A dataset source must be ``minari:<id>`` or a path (checked for existence when loading)."""
    if not isinstance(dataset, str) or not dataset.strip():
        raise TrajectoryDataError("dataset must be minari:<dataset_id> or a path to an .npz / .npy directory")
    if dataset.startswith(minari_data.PREFIX) and not dataset[len(minari_data.PREFIX) :]:
        raise TrajectoryDataError("minari: needs a dataset id, e.g. minari:mujoco/pendulum/noisy-v0")


def make_gym_env(env_id: str):
    """A registered Gymnasium environment by id (``module:Env-v0`` imports its module first)."""
    import gymnasium  # (deferred: gymnasium's import cost only where an environment is made)

    try:
        with quiet_env_construction():
            return gymnasium.make(env_id)
    except gymnasium.error.Error as e:
        raise TrajectoryDataError(f"cannot make the evaluation environment {env_id!r}: {e}") from e


def normalise_actions(actions: np.ndarray, low, high) -> np.ndarray:
    """Map actions from the Box ``[low, high]`` into [-1, 1] (unchanged when the Box is [-1, 1])."""
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise TrajectoryDataError(f"the action space [{lo}, {hi}] is unbounded; the actor needs finite bounds")
    if np.allclose(lo, -1.0) and np.allclose(hi, 1.0):
        return actions
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    return ((np.asarray(actions, np.float64) - mid) / half).astype(np.float32)


def to_env_action(a, low, high):
    """The actor's [-1, 1] output in the Box ``[low, high]`` (numpy or jax arrays)."""
    lo, hi = np.asarray(low, np.float32), np.asarray(high, np.float32)
    if np.allclose(lo, -1.0) and np.allclose(hi, 1.0):
        return a
    return (hi + lo) / 2 + (hi - lo) / 2 * a


def own_env(dataset: str, eval_env: str | None):
    """A new environment for own data: ``eval_env``, else a Minari dataset's own (its evaluation environment if it
    records one, with its recorded arguments), else None."""
    if eval_env is not None:
        return make_gym_env(eval_env)
    if dataset.startswith(minari_data.PREFIX):
        return minari_data.recover_environment(dataset[len(minari_data.PREFIX) :])
    return None


def load_own(
    dataset: str, eval_env: str | None, make_env: bool = True, progress: bool = False
) -> tuple[object, OfflineDataset, dict]:
    """``(env or None, dataset with actions in [-1, 1], info)`` for ``minari:<id>`` or a trajectory path.

    The evaluation environment is ``eval_env`` or, for Minari, the dataset's own (its evaluation
    environment if it records one). ``info`` holds the env id and the observation and action spaces.
    """
    check_source(dataset)
    env = None
    if dataset.startswith(minari_data.PREFIX):
        did = dataset[len(minari_data.PREFIX) :]
        ds, obs_space, act_space, (collect_id, eval_id) = minari_data.load(did, progress=progress)
        env_id = eval_env or eval_id or collect_id
        if make_env and env_id is not None:
            env = own_env(dataset, eval_env)
    else:
        env_id = eval_env
        obs_space = act_space = None
        if env_id is not None:
            env = make_gym_env(env_id)
            obs_space = flat_box(env.observation_space, "observation", env_id)
            act_space = flat_box(env.action_space, "action", env_id)
        low = act_space.low if act_space is not None else None
        high = act_space.high if act_space is not None else None
        arrays = trajectories.read_arrays(dataset)
        o, a = arrays["observations"], arrays["actions"]
        if (
            env is not None
            and o.ndim == 2
            and a.ndim == 2
            and (o.shape[1:] != obs_space.shape or a.shape[1:] != act_space.shape)
        ):
            raise TrajectoryDataError(
                f"{dataset}: observations {o.shape[1:]} and actions {a.shape[1:]} do not match "
                f"{env_id}'s spaces {obs_space.shape} and {act_space.shape}"
            )
        if act_space is None:  # without an environment the actions must already be in [-1, 1]
            width = arrays["actions"].shape[1] if arrays["actions"].ndim == 2 else 1
            low, high = -np.ones(width), np.ones(width)
        try:
            ds = trajectories.from_arrays(arrays, dataset, low, high)
        except TrajectoryDataError as e:
            if act_space is None and "outside the action space" in str(e):
                raise TrajectoryDataError(
                    f"{e}. Without --eval-env the actions must lie in [-1, 1]; give the "
                    f"environment (--eval-env ID) and its action Box is used"
                ) from None
            raise
        if obs_space is None:
            from gymnasium.spaces import Box  # (deferred: gymnasium's import cost only where an environment is made)

            inf = np.full(ds.obs_dim, np.inf, np.float32)
            obs_space, act_space = Box(-inf, inf), Box(low.astype(np.float32), high.astype(np.float32))
    if env is not None:
        e_obs = flat_box(env.observation_space, "observation", env_id)
        e_act = flat_box(env.action_space, "action", env_id)
        if e_obs.shape != (ds.obs_dim,) or e_act.shape != (ds.act_dim,):
            raise TrajectoryDataError(
                f"{dataset}: observations ({ds.obs_dim},) and actions ({ds.act_dim},) do not "
                f"match {env_id}'s spaces {e_obs.shape} and {e_act.shape}"
            )
        if not (np.allclose(e_act.low, act_space.low) and np.allclose(e_act.high, act_space.high)):
            raise TrajectoryDataError(
                f"{dataset}: its action bounds [{act_space.low}, {act_space.high}] differ from "
                f"{env_id}'s [{e_act.low}, {e_act.high}]"
            )
    ds.actions = normalise_actions(ds.actions, act_space.low, act_space.high)
    info = {
        "env_id": env_id,
        "observation_space": box_dict(obs_space),
        "action_space": box_dict(act_space),
        "source": dataset,
    }
    return env, ds, info
