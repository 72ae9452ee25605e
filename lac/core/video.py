"""Episode videos: frames rendered offscreen after each step, a small overlay, written as GIF or MP4.

Rendering reads the simulator's state after ``env.step`` and before the next action, so it never changes
what the policy sees or does (a test compares the actions with and without a recorder). MuJoCo renders
headless with ``MUJOCO_GL=egl``, which `prepare_headless` sets when nothing else is chosen.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lac.core.atomic import atomic_write
from lac.core.errors import UserError

FORMATS = (".gif", ".mp4")


class VideoError(UserError, ValueError):
    """A video that cannot be written: an unknown format, or MP4 without its encoder."""


def prepare_headless() -> None:
    """MuJoCo's offscreen backend: EGL unless the user chose one (``MUJOCO_GL``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


class Recorder:
    """Collects the frames of the first ``episodes`` episodes of an evaluation (or of the episodes ``only`` names,
    by index), every ``every``-th step, each
    with an overlay of the policy's name, the step and the success flag so far; ``close()`` writes the file."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        label: str,
        episodes: int = 1,
        every: int = 2,
        fps: int = 25,
        only: tuple[int, ...] | None = None,
    ):
        self.path = Path(path)
        if self.path.suffix.lower() not in FORMATS:
            raise VideoError(f"{self.path}: a video is .gif or .mp4")
        if episodes < 1 or every < 1:
            raise VideoError("--video-episodes and the frame interval must be >= 1")
        if self.path.suffix.lower() == ".mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError as e:
                raise VideoError(
                    "MP4 needs the imageio-ffmpeg encoder: pip install 'lac-rl[video]' (or write a .gif)"
                ) from e
        self.label, self.episodes, self.every, self.fps = label, int(episodes), int(every), int(fps)
        self.only = None if only is None else frozenset(int(e) for e in only)  # these episodes instead of the first
        self._episodes: dict[int, list[tuple[np.ndarray, int]]] = {}  # episode -> its frames and their durations

    @property
    def frames(self) -> list[np.ndarray]:
        """The frames, episode by episode in episode order (a batched evaluation renders them interleaved)."""
        return [f for ep in sorted(self._episodes) for f, _ in self._episodes[ep]]

    @property
    def hold(self) -> list[int]:
        """Each frame's duration, in frame intervals."""
        return [h for ep in sorted(self._episodes) for _, h in self._episodes[ep]]

    def wants(self, episode: int) -> bool:
        return episode in self.only if self.only is not None else episode < self.episodes

    def frame(self, env, episode: int, step: int, success: float | None, done: bool, seed: int | None = None) -> None:
        """Render the env's current state if this step is one to keep (the last one of an episode always is,
        held for a second with the episode's outcome); ``seed``, the episode's reset seed, labels it."""
        if not self.wants(episode) or (step % self.every and not done):
            return
        try:
            image = env.render()
        except AttributeError as e:  # gymnasium's answer for an env made without a render mode
            raise VideoError(f"the environment cannot render ({e}): make it with render_mode='rgb_array'") from e
        if image is None or np.asarray(image).ndim != 3:
            raise VideoError("the environment renders no RGB frame: make it with render_mode='rgb_array'")
        flag = "-" if success is None else ("yes" if success >= 1.0 else "no")
        which = f"seed {seed}" if seed is not None else f"ep {episode}"
        kept = self._episodes.setdefault(episode, [])
        kept.append((overlay(np.asarray(image), f"{self.label}  {which}  step {step}  success {flag}"), 1))
        if done:  # the outcome stays on screen for a second
            outcome = "success" if success is not None and success >= 1.0 else "no success"
            kept.append(
                (overlay(np.asarray(image), f"{self.label}  {which}  {outcome} after {step} steps"), max(1, self.fps))
            )

    def close(self) -> Path:
        frames, hold = self.frames, self.hold
        if not frames:
            raise VideoError("no frames were rendered (zero episodes?)")
        from PIL import Image  # (the video extra)

        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix.lower() == ".gif":
            images = [Image.fromarray(f) for f in frames]

            def write(f):
                durations = [h * (1000 // self.fps) for h in hold]
                images[0].save(f, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)

            atomic_write(self.path, write)
        else:
            import imageio.v2 as imageio  # (the video extra)

            tmp = self.path.with_name(f".{self.path.stem}.part.mp4")  # ffmpeg picks the container by extension
            with imageio.get_writer(tmp, fps=self.fps, format="FFMPEG", macro_block_size=1) as w:
                for f, h in zip(frames, hold):
                    for _ in range(h):
                        w.append_data(f)
            os.replace(tmp, self.path)
        return self.path


def overlay(image: np.ndarray, text: str) -> np.ndarray:
    """The frame with ``text`` in a dark band along its top edge."""
    from PIL import Image, ImageDraw  # (the video extra)

    im = Image.fromarray(image.astype(np.uint8))
    draw = ImageDraw.Draw(im)
    band = max(12, im.height // 16)
    draw.rectangle([0, 0, im.width, band], fill=(0, 0, 0))
    draw.text((3, 1), text, fill=(255, 255, 255))
    return np.asarray(im)
