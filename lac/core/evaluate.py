"""OGBench singletask evaluation (Appendix B): success rate over episodes; JAX-free (takes a callable)."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable

import numpy as np

from lac.core.video import prepare_headless

# The two warnings that building an OGBench env prints on a headless machine, filtered by message
# only while an env is built (every other warning still shows).
_BOX_CAST = r".*precision lowered by casting to float32"
_NO_DISPLAY = r".*DISPLAY environment variable is missing"


@contextlib.contextmanager
def quiet_env_construction():
    """Silence gymnasium's float64-bounds cast warning and glfw's missing-display warning, nothing else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_BOX_CAST, category=UserWarning)
        warnings.filterwarnings("ignore", message=_NO_DISPLAY)
        yield


def fix_action_space(env):
    """Give an env whose ``action_space`` property builds a new Box on every access one float32 Box.

    OGBench's manipulation envs return ``Box(low=-np.ones(5), ...)`` from a property: float64
    bounds (gymnasium warns on each build) and a fresh, unseeded generator each time, which their
    ``reset`` samples from for its goal-settling steps, so a seeded reset was not reproducible. The
    unwrapped env gets a one-off subclass whose ``action_space`` is one float32 Box, reseeded by
    every ``reset(seed=...)``. Envs without such a property are returned unchanged.
    """
    from gymnasium.spaces import Box  # (deferred: gymnasium's import cost only where an environment is made)

    base = env.unwrapped
    cls = type(base)
    prop = getattr(cls, "action_space", None)
    if not isinstance(prop, property) or getattr(cls, "_lac_fixed_action_space", False):
        return env
    with quiet_env_construction():
        space = prop.fget(base)
    if not isinstance(space, Box):
        return env
    box = Box(np.asarray(space.low, np.float32), np.asarray(space.high, np.float32), space.shape, np.float32)

    def reset(self, *args, seed=None, **kwargs):
        if seed is not None:
            box.seed(int(seed))
        return cls.reset(self, *args, seed=seed, **kwargs)

    base.__class__ = type(
        cls.__name__,
        (cls,),
        {
            "action_space": box,
            "reset": reset,
            "_lac_fixed_action_space": True,
            "__module__": cls.__module__,
            "__qualname__": cls.__qualname__,
        },
    )
    return env


def fix_global_draws(env):
    """Make a seeded ``reset`` of OGBench's maze envs reproducible.

    Their reset draws the start's (and goal's) noise, and a teleport maze's step its exit, from numpy's global
    generator, which ``reset(seed=...)`` leaves alone. The unwrapped env gets a one-off subclass whose seeded
    reset seeds that generator from the reset's seed first. Other envs are returned unchanged.
    """
    base = env.unwrapped
    cls = type(base)
    if not cls.__module__.startswith("ogbench.locomaze") or getattr(cls, "_lac_seeds_global_draws", False):
        return env

    def reset(self, *args, seed=None, **kwargs):
        if seed is not None:
            np.random.seed(int(np.random.SeedSequence(int(seed)).generate_state(1)[0]))
        return cls.reset(self, *args, seed=seed, **kwargs)

    attrs = {"reset": reset, "_lac_seeds_global_draws": True, "__module__": cls.__module__}
    base.__class__ = type(cls.__name__, (cls,), {**attrs, "__qualname__": cls.__qualname__})
    return env


def fix_env(env):
    """An OGBench env whose seeded resets are reproducible (`fix_action_space`, `fix_global_draws`)."""
    return fix_global_draws(fix_action_space(env))


def make_env(env_id: str, render: bool = False):
    """A singletask OGBench env by gymnasium id (registers OGBench's envs first); ``render``: offscreen RGB frames
    (MuJoCo's EGL backend unless ``MUJOCO_GL`` says otherwise)."""
    kwargs: dict = {}
    if render:
        prepare_headless()
        kwargs = {"render_mode": "rgb_array", "width": 256, "height": 256}
    with quiet_env_construction():
        import gymnasium  # (deferred: gymnasium's import cost only where an environment is made)
        import ogbench  # noqa: F401  (registers the envs)

        try:
            env = gymnasium.make(env_id, **kwargs)
        except TypeError:  # an env without width/height options renders at its own size
            env = gymnasium.make(env_id, render_mode="rgb_array") if render else gymnasium.make(env_id)
    return fix_env(env)


def success_of(info: dict) -> float | None:
    """The success an environment reports in its last ``info`` (``success`` or ``is_success``), else None."""
    for key in ("success", "is_success"):
        if key in info:
            return float(info[key])
    return None


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of an evaluation's ``episode``-th episode under evaluation seed ``seed``."""
    return seed * 100_003 + episode


def evaluate(
    act: Callable[[np.ndarray], np.ndarray],
    env_or_id,
    episodes: int = 50,
    seed: int = 0,
    progress: bool = False,
    recorder=None,
    per_episode: bool = False,
    envs: int = 1,
) -> dict:
    """Run ``episodes`` episodes with ``act(obs) -> action``; report success rate, return and length.

    Actions are clipped to the environment's action Box. ``success`` is None when the environment
    reports none (neither ``info["success"]`` nor ``info["is_success"]`` at an episode's end). A
    ``recorder`` (`lac.core.video.Recorder`) renders its episodes' frames after each step; the env
    must then render (``make_env(id, render=True)``), and nothing the policy sees changes. ``per_episode``:
    also each episode's seed, success and return (what a zoo card records).

    ``envs`` > 1 steps that many environments side by side (``env_or_id`` an id, or a list of envs), with one
    ``act`` call per step on a batch ``[envs, obs_dim]`` (a finished slot's row repeats its last observation, so
    the batch keeps one shape). Slot ``k`` plays episodes ``k, k + envs, ...``, each reset with its own seed, so a
    policy whose rows do not depend on each other gives exactly the serial evaluation's episodes.
    """
    seeds = [episode_seed(seed, ep) for ep in range(episodes)]
    if envs > 1 and episodes > 1:
        return _evaluate_batched(act, env_or_id, seeds, min(int(envs), episodes), progress, recorder, per_episode)
    env = make_env(env_or_id, render=recorder is not None) if isinstance(env_or_id, str) else env_or_id
    low = np.asarray(env.action_space.low, np.float32)
    high = np.asarray(env.action_space.high, np.float32)
    successes, returns, lengths = [], [], []
    it = range(episodes)
    if progress:
        from tqdm import tqdm  # (the train extra)

        it = tqdm(it, desc="eval", unit="ep", leave=False)
    for ep in it:
        obs, info = env.reset(seed=seeds[ep])
        done, ret, length = False, 0.0, 0
        if recorder is not None:
            recorder.frame(env, ep, 0, success_of(info), False, seed=seeds[ep])
        while not done:
            action = np.asarray(act(np.asarray(obs, dtype=np.float32)), dtype=np.float32)
            obs, reward, terminated, truncated, info = env.step(np.clip(action, low, high))
            ret += float(reward)
            length += 1
            done = terminated or truncated
            if recorder is not None:
                recorder.frame(env, ep, length, success_of(info), done, seed=seeds[ep])
        successes.append(success_of(info))
        returns.append(ret)
        lengths.append(length)
    return _result(seeds, successes, returns, lengths, per_episode)


def _evaluate_batched(act, env_or_id, seeds, n, progress, recorder, per_episode) -> dict:
    """`evaluate` over ``n`` environments stepped together (slot ``k``: episodes ``k, k + n, ...``)."""
    episodes = len(seeds)
    plan = [list(range(k, episodes, n)) for k in range(n)]
    if isinstance(env_or_id, str):  # only a slot that plays a recorded episode renders
        wanted = [recorder is not None and any(recorder.wants(e) for e in p) for p in plan]
        slots = [make_env(env_or_id, render=w) for w in wanted]
    else:
        slots = list(env_or_id)
        if len(slots) < n:
            raise ValueError(f"a batched evaluation over {n} environments was given {len(slots)}")
    low = np.asarray(slots[0].action_space.low, np.float32)
    high = np.asarray(slots[0].action_space.high, np.float32)
    successes: list = [None] * episodes
    returns, lengths = [0.0] * episodes, [0] * episodes
    nxt = [0] * n  # each slot's position in its plan
    bar = None
    if progress:
        from tqdm import tqdm  # (the train extra)

        bar = tqdm(total=episodes, desc="eval", unit="ep", leave=False)

    def begin(k: int) -> np.ndarray:
        ep = plan[k][nxt[k]]
        obs, info = slots[k].reset(seed=seeds[ep])
        if recorder is not None:
            recorder.frame(slots[k], ep, 0, success_of(info), False, seed=seeds[ep])
        return np.asarray(obs, np.float32)

    obs = np.stack([begin(k) for k in range(n)])
    live = [True] * n
    while any(live):
        actions = np.asarray(act(obs), np.float32)
        for k in range(n):
            if not live[k]:
                continue
            ep = plan[k][nxt[k]]
            o, reward, terminated, truncated, info = slots[k].step(np.clip(actions[k], low, high))
            returns[ep] += float(reward)
            lengths[ep] += 1
            done = terminated or truncated
            if recorder is not None:
                recorder.frame(slots[k], ep, lengths[ep], success_of(info), done, seed=seeds[ep])
            obs[k] = np.asarray(o, np.float32)
            if done:
                successes[ep] = success_of(info)
                if bar is not None:
                    bar.update(1)
                nxt[k] += 1
                if nxt[k] < len(plan[k]):
                    obs[k] = begin(k)
                else:
                    live[k] = False
    if bar is not None:
        bar.close()
    return _result(seeds, successes, returns, lengths, per_episode)


def _result(seeds, successes, returns, lengths, per_episode) -> dict:
    episodes = len(seeds)
    reported = episodes and all(s is not None for s in successes)
    extra = {}
    if per_episode:
        extra = {
            "episode_seeds": seeds,
            "episode_success": successes,
            "episode_return": returns,
        }
    return {
        **extra,
        "episodes": int(episodes),
        "success": float(np.mean(successes)) if reported else (float("nan") if not episodes else None),
        "return_mean": float(np.mean(returns)) if episodes else float("nan"),
        "return_std": float(np.std(returns)) if episodes else float("nan"),
        "length_mean": float(np.mean(lengths)) if episodes else float("nan"),
    }
