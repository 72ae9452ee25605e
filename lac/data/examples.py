"""A small own-data example with a known answer: Pendulum swing-up logged by a noisy scripted controller.

The controller pumps energy into the pendulum until it nears the top, then balances it with a PD
law. Its actions are logged with heavy noise (each step: with probability ``random_prob`` a uniform
torque, else the controller's torque plus Gaussian noise), so the data's mean return is far below
the controller's, and an offline learner that recovers the controller beats the data. Used by the
tests, the README's own-data example and ``benchmarks/own_data_defaults.py``.
"""

from __future__ import annotations

import numpy as np

ENV_ID = "Pendulum-v1"
MAX_TORQUE = 2.0


def controller(obs: np.ndarray) -> np.ndarray:
    """Energy-pumping swing-up and PD balance for Pendulum-v1 (theta = 0 upright; thetadd = 15 sin + 3u)."""
    cos, sin, vel = float(obs[0]), float(obs[1]), float(obs[2])
    theta = np.arctan2(sin, cos)
    if cos > 0.85:  # near the top: balance
        u = -(10.0 * theta + 2.0 * vel)
    else:  # E = 0.5 thetad^2 + 15 (cos - 1) is 0 upright at rest; dE/dt = 3 u thetad
        energy = 0.5 * vel**2 + 15.0 * (cos - 1.0)
        u = 2.0 * np.sign(vel if abs(vel) > 1e-3 else 1.0) * (-energy)
    return np.clip(np.array([u], np.float32), -MAX_TORQUE, MAX_TORQUE)


def behaviour(rng: np.random.Generator, noise: float, random_prob: float):
    """The logged behaviour: the controller's torque with Gaussian noise, or a uniform one."""

    def act(obs):
        if rng.random() < random_prob:
            return rng.uniform(-MAX_TORQUE, MAX_TORQUE, 1).astype(np.float32)
        return np.clip(controller(obs) + noise * rng.standard_normal(1), -MAX_TORQUE, MAX_TORQUE).astype(np.float32)

    return act


def pendulum_trajectories(episodes: int = 20, noise: float = 1.0, random_prob: float = 0.3, seed: int = 0) -> dict:
    """D4RL-style arrays (with ``next_observations``) of ``episodes`` logged Pendulum episodes, and their returns."""
    import gymnasium  # (deferred: gymnasium's import cost only where an environment is made)

    env = gymnasium.make(ENV_ID)
    rng = np.random.default_rng(seed)
    act = behaviour(rng, noise, random_prob)
    keys = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
    out: dict[str, list] = {k: [] for k in keys}
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 10_007 + ep)
        done, ret = False, 0.0
        while not done:
            a = act(obs)
            nxt, r, term, trunc, _ = env.step(a)
            for k, v in zip(keys, (obs, a, r, term, trunc, nxt)):
                out[k].append(v)
            ret += float(r)
            obs, done = nxt, term or trunc
        returns.append(ret)
    env.close()
    d = {k: np.asarray(v, np.float32 if k not in ("terminals", "timeouts") else bool) for k, v in out.items()}
    d["returns"] = np.asarray(returns, np.float64)  # per episode, for reporting (not read by the loader)
    return d


def controller_return(episodes: int = 10, seed: int = 1000) -> float:
    """The noise-free controller's mean return (what an offline learner can at best recover)."""
    import gymnasium  # (deferred: gymnasium's import cost only where an environment is made)

    env = gymnasium.make(ENV_ID)
    rets = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(controller(obs))
            ret += float(r)
            done = term or trunc
        rets.append(ret)
    env.close()
    return float(np.mean(rets))
