"""Users' own data: a Minari dataset and the same trajectories as an .npz, end to end, and bad input."""

import json

import numpy as np
import pytest

from lac.data import user_data
from lac.data.dataset import NStepSampler
from lac.data.examples import behaviour
from lac.data.trajectories import TrajectoryDataError

DATASET_ID = "pendulum/noisy-v0"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """A local Minari dataset made with minari.DataCollector from Pendulum and a noisy scripted policy."""
    import gymnasium
    import minari

    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    env = minari.DataCollector(gymnasium.make("Pendulum-v1"))
    act = behaviour(np.random.default_rng(0), noise=1.0, random_prob=0.5)
    for ep in range(4):
        obs, _ = env.reset(seed=ep)
        done = False
        while not done:
            obs, _, term, trunc, _ = env.step(act(obs))
            done = term or trunc
    env.create_dataset(
        DATASET_ID,
        algorithm_name="scripted swing-up + noise",
        author="lac tests",
        author_email="tests@example.invalid",
        code_permalink="tests/test_own_data.py",
        eval_env="Pendulum-v1",
        description="Pendulum swing-up logged with heavy action noise",
    )
    # A dataset that declares the wrong action bounds for its environment ([-1, 1] for Pendulum's [-2, 2]).
    unit = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    env = minari.DataCollector(gymnasium.make("Pendulum-v1"), action_space=unit)
    env.reset(seed=0)
    for _ in range(200):
        env.step(np.clip(act(np.zeros(3)), -1, 1))
    env.create_dataset(
        "pendulum/unit-bounds-v0",
        algorithm_name="scripted",
        author="lac tests",
        author_email="tests@example.invalid",
        code_permalink="tests/test_own_data.py",
        eval_env="Pendulum-v1",
        description="declares [-1, 1] torques for Pendulum's [-2, 2]",
    )
    yield root
    mp.undo()


@pytest.fixture(scope="module")
def minari_as_npz(minari_root, tmp_path_factory):
    """The Minari dataset's episodes written as a D4RL-style .npz (with next_observations)."""
    import minari

    ds = minari.load_dataset(DATASET_ID)
    keys = {"observations": [], "actions": [], "rewards": [], "terminals": [], "timeouts": [], "next_observations": []}
    for ep in ds.iterate_episodes():
        keys["observations"].append(ep.observations[:-1])
        keys["next_observations"].append(ep.observations[1:])
        keys["actions"].append(ep.actions)
        keys["rewards"].append(ep.rewards)
        keys["terminals"].append(ep.terminations)
        keys["timeouts"].append(ep.truncations)
    path = tmp_path_factory.mktemp("npz") / "pendulum.npz"
    np.savez(path, **{k: np.concatenate(v) for k, v in keys.items()})
    return path


def test_minari_and_npz_routes_give_the_same_dataset_and_sampler_output(minari_root, minari_as_npz):
    env_a, a, info_a = user_data.load_own(f"minari:{DATASET_ID}", None, make_env=False)
    _, b, info_b = user_data.load_own(str(minari_as_npz), "Pendulum-v1")
    assert env_a is None and info_a["env_id"] == "Pendulum-v1" and info_b["env_id"] == "Pendulum-v1"
    assert info_a["action_space"] == info_b["action_space"] and info_a["action_space"]["high"] == [2.0]
    assert a.size == b.size == 800 and a.stats()["episodes"] == 4
    for field in ("observations", "actions", "rewards", "masks", "valids", "ends"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert np.abs(a.actions).max() <= 1.0 and np.abs(a.actions).max() > 0.9  # [-2, 2] torques mapped to [-1, 1]
    sa, sb = NStepSampler(a, 4, 0.99, 64, seed=3), NStepSampler(b, 4, 0.99, 64, seed=3)
    for _ in range(3):
        x, y = sa.sample(), sb.sample()
        assert all(np.array_equal(x[k], y[k]) for k in x)


@pytest.mark.slow
def test_train_on_minari_evaluate_export_load_act(minari_root, tmp_path, capsys):
    import lac
    from lac.cli.main import main

    run = tmp_path / "run"
    rc = main(
        [
            "train",
            "--dataset",
            f"minari:{DATASET_ID}",
            "--preset",
            "tiny",
            "--steps",
            "40",
            "--eval-every",
            "20",
            "--eval-episodes",
            "2",
            "--log-every",
            "20",
            "--checkpoint-every",
            "40",
            "--run-dir",
            str(run),
            "--no-progress",
        ]
    )
    assert rc == 0
    summary = json.loads((run / "summary.json").read_text())
    ev = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines()]
    assert [e["step"] for e in ev] == [20, 40] and all(e["success"] is None and e["return_mean"] < 0 for e in ev)
    assert summary["score"] is None and summary["return"] == pytest.approx(np.mean([e["return_mean"] for e in ev]))
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["env_id"] == "Pendulum-v1" and meta["dataset"] == f"minari:{DATASET_ID}"
    assert meta["defaults"]["gamma"] == 0.99
    assert main(["export", str(run)]) == 0
    policy = lac.load(run / "policy.onnx")
    assert policy.metadata["env_id"] == "Pendulum-v1" and policy.metadata["action_space"]["high"] == [2.0]
    assert policy.metadata["dataset"] == f"minari:{DATASET_ID}"
    a = policy.act(np.array([1.0, 0.0, 0.5], np.float32))
    assert a.shape == (1,) and policy.action_space.contains(a)
    # The artifact acts in the environment's units: the same return as the run's own evaluation of its checkpoint.
    capsys.readouterr()
    assert main(["eval", "--policy", str(run / "policy.onnx"), "--episodes", "2", "--seed", "5"]) == 0
    from_artifact = capsys.readouterr().out
    assert main(["eval", str(run), "--episodes", "2", "--seed", "5"]) == 0
    from_checkpoint = capsys.readouterr().out
    assert (
        "mean return" in from_artifact
        and from_artifact.split("mean return")[1] == from_checkpoint.split("mean return")[1]
    )
    assert main(["report", str(run)]) == 0
    assert f"{summary['return']:.1f}" in capsys.readouterr().out
    # Online in the dataset's own recorded environment (no --eval-env), with batched evaluation beside it.
    tuned = tmp_path / "tuned"
    rc = main(
        ["finetune", str(run), "--online-steps", "20", "--run-dir", str(tuned), "--eval-envs", "2", "--no-progress"]
    )
    assert rc == 0
    ev = [json.loads(x) for x in (tuned / "eval.jsonl").read_text().splitlines()]
    assert [e["step"] for e in ev] == [20, 40, 60] and ev[-1]["episodes"] == 2


def _npz(tmp_path, name="data", **changes):
    from lac.data.examples import pendulum_trajectories

    d = pendulum_trajectories(episodes=2, seed=1)
    d.pop("returns")
    d.update(changes)
    path = tmp_path / f"{name}.npz"
    np.savez(path, **d)
    return path


def test_bad_own_data_is_refused_before_any_training_step(minari_root, tmp_path):
    from lac.config import make_config
    from lac.run.train import train

    good = _npz(tmp_path)
    acts = np.load(good)["actions"]
    cases = [
        (dict(dataset="minari:missing/thing-v0"), "local datasets: " + DATASET_ID),
        (dict(dataset="minari:pendulum/unit-bounds-v0"), r"differ from Pendulum-v1's"),
        (dict(dataset=str(_npz(tmp_path, "big", actions=acts * 2))), "outside the action space"),  # torques beyond 2
        (
            dict(dataset=str(_npz(tmp_path, "wide", actions=np.concatenate([acts, acts], 1)))),
            "do not match Pendulum-v1",
        ),
        (dict(dataset=str(good), eval_env="CartPole-v1"), "supported is a flat Box"),
        (dict(dataset=str(good), eval_env="MountainCarContinuous-v0"), "do not match MountainCarContinuous-v0"),
        (dict(dataset=str(good), eval_env="NoSuchEnv-v9"), "cannot make the evaluation environment"),
    ]
    for i, (over, match) in enumerate(cases):
        over.setdefault("eval_env", "Pendulum-v1")
        if over["dataset"].startswith("minari:"):
            over.pop("eval_env")
        cfg = make_config("tiny", steps=5, progress=False, **over)
        with pytest.raises(TrajectoryDataError, match=match):
            train(cfg, run_dir=tmp_path / f"run{i}", log=lambda *_: None)
        assert not (tmp_path / f"run{i}" / "checkpoints").exists()
    with pytest.raises(TrajectoryDataError, match="needs a dataset id"):
        make_config("tiny", dataset="minari:")


@pytest.mark.slow
def test_without_an_eval_env_actions_must_be_in_unit_box_and_training_skips_evaluation(tmp_path):
    from lac.config import make_config
    from lac.run.train import train

    path = _npz(tmp_path)
    with pytest.raises(TrajectoryDataError, match="Without --eval-env"):
        train(
            make_config("tiny", dataset=str(path), steps=5, progress=False),
            run_dir=tmp_path / "r0",
            log=lambda *_: None,
        )
    d = dict(np.load(path))
    d["actions"] = d["actions"] / 2
    np.savez(tmp_path / "unit.npz", **d)
    said = []
    cfg = make_config(
        "tiny",
        dataset=str(tmp_path / "unit.npz"),
        steps=10,
        eval_every=5,
        progress=False,
        log_every=5,
        checkpoint_every=10,
    )
    assert cfg.env == "unit" and cfg.gamma == 0.99
    s = train(cfg, run_dir=tmp_path / "r1", log=said.append)
    assert s["evals"] == [] and any("training without evaluation" in m for m in said)


@pytest.mark.slow
def test_learning_on_logged_pendulum_beats_the_noisy_behaviour(tmp_path):
    """Known answer: the data is a good swing-up controller drowned in noise; the learned policy must beat the data."""
    from lac.config import make_config
    from lac.data.examples import pendulum_trajectories
    from lac.run.train import train

    d = pendulum_trajectories(episodes=20, noise=1.0, random_prob=0.5, seed=0)
    data_return = float(d.pop("returns").mean())
    np.savez(tmp_path / "pendulum.npz", **d)
    cfg = make_config(
        "tiny",
        dataset=str(tmp_path / "pendulum.npz"),
        eval_env="Pendulum-v1",
        steps=3000,
        eval_every=3000,
        eval_episodes=20,
        log_every=500,
        checkpoint_every=3000,
        progress=False,
    )
    # 3000 steps and 20 episodes: at 2000 steps and 5 episodes the outcome depended on the machine's CPU (XLA's
    # float order): -619 against the data's -675 here, where it had passed before; at 3000, seeds 0-2 gave -169,
    # -171 and -175
    s = train(cfg, run_dir=tmp_path / "run", log=lambda *_: None)
    learned = s["evals"][-1]["return_mean"]
    assert data_return < -600  # the behaviour is poor
    assert learned > data_return + 250, (learned, data_return)


def test_a_sweep_over_own_data_names_its_runs_by_the_spec_envs():
    from lac.sweep.spec import expand

    cells = expand(
        {
            "envs": ["pendulum"],
            "presets": ["tiny"],
            "seeds": [0, 1],
            "set": {"dataset": "logs.npz", "eval_env": "Pendulum-v1"},
            "grid": {"alpha": [1.0, 10.0]},
        }
    )
    assert [c.name for c in cells] == [
        "pendulum-tiny-alpha1.0-s0",
        "pendulum-tiny-alpha1.0-s1",
        "pendulum-tiny-alpha10.0-s0",
        "pendulum-tiny-alpha10.0-s1",
    ]
    assert all(c.config["dataset"] == "logs.npz" and c.config["gamma"] == 0.99 for c in cells)


def test_a_d4rl_style_hdf5_file_loads_as_its_npz_twin(tmp_path):
    import h5py

    from lac.data import trajectories

    npz = _npz(tmp_path, "twin")
    d = dict(np.load(npz))
    with h5py.File(tmp_path / "twin.hdf5", "w") as f:
        for k, v in d.items():
            f.create_dataset(k, data=v)
        f.create_group("infos").create_dataset("qpos", data=np.zeros((len(d["rewards"]), 2)))  # D4RL's extras
    a, b = trajectories.load(npz, [-2.0], [2.0]), trajectories.load(tmp_path / "twin.hdf5", [-2.0], [2.0])
    for field in ("observations", "actions", "rewards", "masks", "valids", "ends"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f.create_dataset("observations", data=d["observations"])
    with pytest.raises(TrajectoryDataError, match="lacks the datasets"):
        trajectories.load(tmp_path / "bad.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(TrajectoryDataError, match="not a readable HDF5"):
        trajectories.load(tmp_path / "junk.h5")
