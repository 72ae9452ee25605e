"""``Policy``: an exported LAC actor as a small Gymnasium-compatible object, and ``load``."""

from __future__ import annotations

import math
import os
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from lac.runtime.backends import BackendError, Engine, OnnxBackend
from lac.runtime.errors import LoadError
from lac.runtime.litert import LiteRTBackend
from lac.runtime.native import NativeBackend
from lac.runtime.zoo import resolve as zoo_resolve

if TYPE_CHECKING:
    from gymnasium.spaces import Box

SUPPORTED_FORMAT_VERSIONS = (1, 2)  # 1: before digests (read with a warning)
_F32 = np.dtype(np.float32)
_get_ident = threading.get_ident
_F64 = np.dtype(np.float64)
ENGINES: dict[str, type[OnnxBackend] | type[LiteRTBackend] | type[NativeBackend]] = {
    "onnxruntime": OnnxBackend,
    "litert": LiteRTBackend,
    "native": NativeBackend,
}
SUFFIX = {".onnx": "onnxruntime", ".tflite": "litert", ".c": "native", ".so": "native"}


def _box(space: dict) -> Box:
    from gymnasium.spaces import Box  # (deferred: gymnasium's import cost only where an environment is made)

    shape = tuple(int(s) for s in space["shape"])
    low = np.asarray(space["low"], dtype=np.float32).reshape(shape)
    high = np.asarray(space["high"], dtype=np.float32).reshape(shape)
    return Box(low=low, high=high, shape=shape, dtype=np.float32)


class Policy:
    """A policy: one observation -> one action, a batch -> a batch. Made by [`lac.load`][lac.load].

    A generative family's artifact (flow, diffusion, consistency) takes standard-normal noise as a
    second graph input; the Policy draws it from its own ``numpy.random.default_rng(seed)`` (``seed``
    of [`load`][lac.runtime.policy.load], or [`reseed`][lac.runtime.policy.Policy.reseed]), so ``act(obs)`` is
    the same call for every family and the same seed gives the same actions. A deterministic artifact ignores
    the seed.

    ``act(obs)`` accepts an array (or list) of the observation space's shape, or a batch
    ``(B, *shape)``; any real dtype is converted to float32. Bad input raises ``ValueError`` or
    ``TypeError`` naming the expected and received shape or dtype. NaN or inf observations are
    rejected unless ``allow_nonfinite=True``.

    Threads: a Policy may be shared by any number of threads; each call gets its own correct action
    on every backend (each thread runs on its own engine binding or interpreter, made on its first
    call). Every call returns a new array.

    Attributes:
        observation_space: The observations it takes (a ``gymnasium.spaces.Box``, from the artifact's metadata).
        action_space: The actions it gives (a ``gymnasium.spaces.Box``).
        metadata: The artifact's description: environment, preset, family, training step, spaces, digests.
        source: Where it was loaded from (the resolved file).
        integrity: ``"verified"`` when the artifact's sha256 digest was checked before serving, ``"unverified"``
            when ``verify=False`` skipped the check, ``"legacy (no digest)"`` for an artifact written before
            artifacts carried one.
        allow_nonfinite: Whether NaN or inf observations are served rather than refused.
    """

    def __init__(
        self,
        backend: Engine,
        metadata: dict,
        allow_nonfinite: bool = False,
        source: str = "<policy>",
        seed: int | None = None,
    ) -> None:
        self._backend = backend
        self._run = backend.run
        self.metadata = dict(metadata)
        self.source = source
        self.allow_nonfinite = bool(allow_nonfinite)
        backend.allow_nonfinite = self.allow_nonfinite
        self._act1 = backend.act1
        # The batch-1 path of the first thread that acts, called directly by act() on that thread (other threads
        # go through the backend's per-thread lookup): one Python call less on the hot path.
        self._fast_thread: int | None = None
        self._fast: Callable[[np.ndarray], np.ndarray | None] | None = None
        self.integrity = "unknown"
        self.observation_space = _box(metadata["observation_space"])
        self.action_space = _box(metadata["action_space"])
        self._obs_shape = tuple(self.observation_space.shape)
        self._obs_ndim = len(self._obs_shape)
        self._noise_shape = tuple(backend.noise_shape)
        self.reseed(seed)

    def reseed(self, seed: int | None) -> None:
        """Restart the noise generator, so a stochastic family's actions repeat those of the same seed.

        Args:
            seed: The seed of ``numpy.random.default_rng``; ``None`` draws fresh entropy.
        """
        self._rng = np.random.default_rng(seed)

    @property
    def stochastic(self) -> bool:
        """Whether the graph takes noise (the action then depends on the seed as well as the observation)."""
        return bool(self._noise_shape)

    @property
    def backend(self) -> str:
        """The engine serving the artifact: ``onnxruntime``, ``litert`` or ``native``."""
        return self._backend.name

    def _convert(self, obs: npt.ArrayLike) -> np.ndarray:
        if isinstance(obs, np.ma.MaskedArray):
            raise TypeError(
                "observation is a masked array; fill or drop the masked entries first "
                "(its hidden values would be used silently)"
            )
        try:
            x = np.asarray(obs)
        except (ValueError, TypeError) as e:  # ragged lists and the like
            raise TypeError(f"observation must be a numeric array of shape {self._obs_shape}: {e}") from None
        if x.dtype.kind not in "fiu":
            raise TypeError(
                f"observation must be numeric (float or int), got dtype {x.dtype}; expected shape {self._obs_shape}"
            )
        if x.dtype.kind == "f" and x.dtype.itemsize > 4 and x.size:
            big = np.abs(x[np.isfinite(x)]).max(initial=0.0)
            if big > np.finfo(np.float32).max:
                raise ValueError(
                    f"observation has a value {big:.3g} outside float32's range; the policy computes in float32"
                )
        return x.astype(np.float32)

    def _prepare(self, obs: npt.ArrayLike) -> tuple[np.ndarray, bool]:
        # The hot path (a float32 array of the right shape) costs a few hundred nanoseconds.
        x = obs if (type(obs) is np.ndarray and obs.dtype == np.float32) else self._convert(obs)
        shape = x.shape
        if shape == self._obs_shape:
            single = True
        elif len(shape) == self._obs_ndim + 1 and shape[1:] == self._obs_shape:
            single = False
            if shape[0] == 0:
                raise ValueError(
                    f"empty batch: got shape {shape}, expected (B, {', '.join(map(str, self._obs_shape))}) with B >= 1"
                )
        else:
            raise ValueError(
                f"observation has shape {shape}; expected {self._obs_shape} for one observation "
                f"or (B, {', '.join(map(str, self._obs_shape))}) for a batch"
            )
        if not x.flags.c_contiguous:
            x = np.ascontiguousarray(x)
        # x.x is finite iff every entry is (up to overflow of huge values, which the exact check clears).
        if not self.allow_nonfinite and not math.isfinite(np.vdot(x, x)) and not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0].tolist()
            raise ValueError(
                f"observation contains NaN or inf (first at index {bad}); "
                f"pass allow_nonfinite=True to lac.load to serve such input anyway"
            )
        return (x[None] if single else x), single

    def act(self, obs: npt.ArrayLike) -> np.ndarray:
        """The action for one observation, or the actions for a batch.

        Args:
            obs: One observation of the observation space's shape ``(obs_dim,)``, or a batch ``(B, obs_dim)``;
                an array or a nested list of any real dtype (converted to float32).

        Returns:
            A new float32 array: ``(act_dim,)`` for one observation, ``(B, act_dim)`` for a batch.

        Raises:
            ValueError: The shape is neither, the batch is empty, a value is NaN or inf (unless the policy was
                loaded with ``allow_nonfinite=True``) or outside float32's range.
            TypeError: The observation is not numeric (strings, objects, ragged lists, masked arrays).
        """
        # Fast path: one float32 (or float64, MuJoCo's, converted on the way in) observation of the right shape,
        # on the batch-1 path of the first thread that acted; the finiteness check is the graph's own (or the
        # backend's), and None sends a bad observation below, to the checks that name what is wrong.
        if (
            _get_ident() == self._fast_thread
            and type(obs) is np.ndarray
            and obs.shape == self._obs_shape
            and (obs.dtype is _F32 or (obs.dtype is _F64 and not self.allow_nonfinite))
        ):
            a = self._fast(obs)  # type: ignore[misc]
            if a is not None:
                return a
        elif self._noise_shape:
            return self._act_noise(obs)
        elif (
            type(obs) is np.ndarray
            and obs.shape == self._obs_shape
            and (obs.dtype is _F32 or (obs.dtype == _F64 and not self.allow_nonfinite))
        ):  # another thread, or the first call: this thread's path (the backend's per-thread lookup)
            a = self._thread_act1()(obs)
            if a is not None:
                return a
        x, single = self._prepare(obs)  # converted and checked (raises on bad input)
        if single:  # already checked: the bound path serves it (None cannot come back for checked input)
            a = self._act1(x[0])
            return a if a is not None else self._run(x)[0]
        return self._run(x)

    def _thread_act1(self) -> Callable[[np.ndarray], np.ndarray | None]:
        f = self._backend.thread_act1()
        if self._fast_thread is None:  # a thread's ident is reused only once that thread has ended
            self._fast, self._fast_thread = f, _get_ident()
        return f

    def _act_noise(self, obs: npt.ArrayLike) -> np.ndarray:
        x, single = self._prepare(obs)
        z = self._rng.standard_normal((x.shape[0], *self._noise_shape), dtype=np.float32)
        if single:
            a = self._act1(x[0], z[0])
            return a if a is not None else self._run(x, z)[0]
        return self._run(x, z)

    __call__ = act

    def predict(
        self, observation: npt.ArrayLike, state: object = None, episode_start: object = None, deterministic: bool = True
    ) -> tuple[np.ndarray, None]:
        """The ``(action, state)`` convention of tools such as Stable-Baselines3.

        Args:
            observation: As for [`act`][lac.runtime.policy.Policy.act].
            state: Ignored (the policy has no recurrent state).
            episode_start: Ignored.
            deterministic: Ignored: a deterministic artifact is deterministic, a generative one draws its noise.

        Returns:
            ``(act(observation), None)``.
        """
        return self.act(observation), None

    def __repr__(self) -> str:
        m = self.metadata
        return (
            f"Policy({self.source!r}, backend={self.backend}, env={m.get('env_id')}, preset={m.get('preset')}, "
            f"family={m.get('family', 'deterministic')}, "
            f"step={m.get('training_step')}, obs={self._obs_shape}, act={tuple(self.action_space.shape)})"
        )


def _check_metadata(meta: dict | None, source: str) -> dict:
    if meta is None:
        raise LoadError(
            f"{source} is not a LAC policy: it carries no '{'lac_policy'}' description (export it with lac export)"
        )
    if meta.get("format") != "lac-policy":
        raise LoadError(f"{source} is not a LAC policy (format {meta.get('format')!r})")
    version = meta.get("format_version")
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise LoadError(
            f"{source} has artifact format version {version!r}; this runtime reads versions "
            f"{list(SUPPORTED_FORMAT_VERSIONS)}: upgrade lac-rl (or re-export the policy)"
        )
    for key in ("observation_space", "action_space"):
        if key not in meta:
            raise LoadError(f"{source}: its description lacks {key!r}")
    return meta


def _resolve(path: Path) -> Path:
    if path.is_dir():
        for name in ("policy.onnx", "policy.tflite", "policy.c"):
            if (path / name).exists():
                return path / name
        raise LoadError(
            f"{path} holds no exported policy (policy.onnx, policy.tflite or policy.c); "
            f"run: lac export {path} --format onnx"
        )
    if not path.exists():
        raise LoadError(f"{path} does not exist")
    return path


def _check_integrity(engine: Engine, meta: dict, source: str, verify: bool) -> str:
    """The artifact's digest state; an artifact of format 2+ without its digest is refused."""
    if not verify:
        warnings.warn(
            f"{source}: integrity check skipped (verify=False); a corrupted file "
            f"would give wrong actions without an error",
            RuntimeWarning,
            stacklevel=3,
        )
        return "unverified"
    if engine.integrity == "absent":
        if meta.get("format_version", 1) >= 2:
            raise LoadError(
                f"{source} lacks the digest that artifact format {meta['format_version']} carries: "
                f"the file was corrupted or modified after export. Re-export it with lac export"
            )
        warnings.warn(
            f"{source} is a format-1 artifact without a digest: it cannot be checked for corruption. "
            f"Re-export it with this version of lac export",
            RuntimeWarning,
            stacklevel=3,
        )
        return "legacy (no digest)"
    return engine.integrity


def load(
    path: str | os.PathLike[str],
    backend: str = "auto",
    threads: int = 1,
    allow_nonfinite: bool = False,
    verify: bool = True,
    seed: int | None = None,
    providers: Sequence[str] | None = None,
) -> Policy:
    """Load an exported LAC policy (what [`lac.load`][lac.load] calls).

    Args:
        path: ``zoo:<env-task>/<preset>`` (a trained artifact shipped in the zoo, ``lac.runtime.zoo``), a
            ``.onnx`` file, a ``.tflite`` file (with its ``.json`` description beside it), a C actor ``.c`` (with
            its ``.h``; compiled into a cache on first load, ``lac.runtime.native``) or a library built from one
            (``.so`` with its ``.json``), or a run directory holding ``policy.onnx``, ``policy.tflite`` or
            ``policy.c``.
        backend: ``auto`` (by file type), ``onnxruntime``, ``litert`` or ``native``.
        threads: Intra-op threads of the engine.
        allow_nonfinite: Serve NaN or inf observations instead of refusing them.
        verify: Check the artifact's sha256 digest before serving it; ``False`` skips the check with a warning.
        seed: The noise generator's seed, for a generative family's artifact.
        providers: ONNX Runtime execution providers to run an ``.onnx`` artifact on, in order of preference
            (default ``["CPUExecutionProvider"]``), e.g. ``["CUDAExecutionProvider", "CPUExecutionProvider"]``
            with onnxruntime-gpu installed.

    Returns:
        The [`Policy`][lac.runtime.policy.Policy], checked: its graph takes the described observations and
        gives the described actions.

    Raises:
        LoadError: The file is missing, of an unknown kind, damaged (its digest does not match), its graph
            disagrees with its description, the backend cannot serve it, or a provider is not in this
            onnxruntime install (the error names those it has).
        ValueError: An unknown backend name.
    """
    if str(path).startswith("zoo:"):  # a zoo entry shipped with the package (lac.runtime.zoo)
        path = zoo_resolve(str(path))
    path = _resolve(Path(path))
    backend = _backend_for(path, backend, providers)
    try:
        if backend == "onnxruntime":
            engine: Engine = OnnxBackend.from_path(path, threads, verify=verify, providers=providers)
        else:
            engine = ENGINES[backend].from_path(path, threads, verify=verify)
    except BackendError as e:
        raise LoadError(str(e)) from None
    meta = _check_metadata(engine.metadata, str(path))
    integrity = _check_integrity(engine, meta, str(path), verify)
    policy = Policy(engine, meta, allow_nonfinite=allow_nonfinite, source=str(path), seed=seed)
    policy.integrity = integrity
    _probe(engine, policy, path)
    return policy


def _backend_for(path: Path, backend: str, providers: Sequence[str] | None) -> str:
    """The engine that serves ``path``: the one its file type names (``auto``), or the one asked for if it can."""
    if backend not in ENGINES and backend != "auto":
        raise ValueError(f"unknown backend {backend!r}; choose auto, {', '.join(ENGINES)}")
    wants = SUFFIX.get(path.suffix, "onnxruntime")
    if backend == "auto":
        backend = wants
    if backend == "litert" and path.suffix != ".tflite":
        raise LoadError(f"backend litert needs a .tflite file, got {path}")
    if backend == "onnxruntime" and wants != "onnxruntime":
        raise LoadError(f"backend onnxruntime needs a .onnx file, got {path}")
    if backend == "native" and wants != "native":
        raise LoadError(f"backend native needs a C actor (.c, or a built .so with its .json), got {path}")
    if providers is not None and backend != "onnxruntime":
        raise LoadError(f"providers are ONNX Runtime's: {path} loads on the {backend} backend")
    return backend


def _probe(engine: Engine, policy: Policy, path: Path) -> None:
    """The graph must take and give what the description says: one zero observation through it."""
    probe = np.zeros((1, *policy.observation_space.shape), np.float32)
    try:
        out = (
            engine.run(probe, np.zeros((1, *engine.noise_shape), np.float32))
            if engine.noise_shape
            else engine.run(probe)
        )
    except Exception as e:
        raise LoadError(
            f"{path}: the model does not accept observations of shape "
            f"{policy.observation_space.shape} described in its metadata ({e})"
        ) from None
    if tuple(out.shape[1:]) != tuple(policy.action_space.shape) or out.dtype != np.float32:
        raise LoadError(
            f"{path}: the model returns {out.dtype} actions of shape {out.shape[1:]}, its "
            f"description says float32 {policy.action_space.shape}"
        )
