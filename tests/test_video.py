"""Episode videos: rendered offscreen, written as GIF or MP4, and never changing the actions."""

import numpy as np
import pytest

from lac.core.evaluate import evaluate, make_env
from lac.core.video import Recorder, VideoError

ENV = "InvertedPendulum-v5"  # a MuJoCo env whose episodes end in a few steps under a constant push


def _act(obs):
    return np.array([0.6 * np.sign(obs[1] + 1e-3)], np.float32)  # a crude, deterministic controller


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_a_video_records_the_episodes_without_changing_them(tmp_path, suffix):
    plain = evaluate(_act, make_env(ENV), episodes=3, seed=4)
    rec = Recorder(tmp_path / f"ep{suffix}", "unit-test policy", episodes=2, every=2)
    recorded = evaluate(_act, ENV, episodes=3, seed=4, recorder=rec)
    assert recorded == plain  # the same returns, lengths and success: rendering changed nothing
    path = rec.close()
    assert path.exists() and path.stat().st_size > 1000
    frames = rec.frames
    assert len(frames) >= 4 and frames[0].shape[2] == 3
    band = frames[0][: frames[0].shape[0] // 20]
    assert (band < 40).mean() > 0.5 and band.max() > 200  # a dark band with white text
    if suffix == ".gif":
        from PIL import Image

        with Image.open(path) as im:
            assert im.n_frames == len(frames)


def test_a_video_refuses_what_it_cannot_write(tmp_path):
    with pytest.raises(VideoError, match=r"\.gif or \.mp4"):
        Recorder(tmp_path / "x.avi", "p")
    with pytest.raises(VideoError, match="no frames"):
        Recorder(tmp_path / "x.gif", "p").close()
    env = make_env(ENV)  # made without render_mode
    env.reset(seed=0)
    with pytest.raises(VideoError, match="render_mode"):
        Recorder(tmp_path / "x.gif", "p").frame(env, 0, 0, None, False)


def test_a_batched_evaluation_plays_the_serial_episodes_and_records_them_alike(tmp_path):
    """``envs`` > 1: one policy call per step for all environments, each episode with its own seed, so a policy
    whose rows are independent plays exactly the serial episodes; recorded episodes that ran side by side in two
    slots come out one after the other, frame for frame as a serial recording."""
    rows = lambda obs: np.stack([_act(o) for o in obs])  # noqa: E731  (the same controller, row by row)
    serial = evaluate(_act, ENV, episodes=7, seed=4, per_episode=True)
    assert evaluate(rows, ENV, episodes=7, seed=4, per_episode=True, envs=3) == serial
    a = Recorder(tmp_path / "a.gif", "p", only=(1, 5), every=3)
    b = Recorder(tmp_path / "b.gif", "p", only=(1, 5), every=3)
    evaluate(_act, ENV, episodes=7, seed=4, recorder=a)
    evaluate(rows, ENV, episodes=7, seed=4, recorder=b, envs=3)  # episodes 1 and 5 play in slots 1 and 2
    assert len(a.frames) == len(b.frames) > 4 and a.hold == b.hold
    # every frame's overlay (seed, step, success) is the serial one's, and the first episode's frames are equal
    # pixel for pixel (MuJoCo's tracking camera keeps state between renders of one env, so a later episode's
    # picture depends on which episodes that env rendered before)
    band = a.frames[0].shape[0] // 16
    assert all(np.array_equal(x[:band], y[:band]) for x, y in zip(a.frames, b.frames))
    first = a.hold.index(max(a.hold)) + 1  # the frames up to the first episode's held outcome
    assert all(np.array_equal(x, y) for x, y in zip(a.frames[:first], b.frames[:first]))
