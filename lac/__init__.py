"""LAC: Light Actor, deep Critic.

``import lac`` is cheap and JAX-free: the deployment entry point `lac.load` comes from the
``lac.runtime`` subpackage, and the training side is imported only when its modules are used.
"""

from __future__ import annotations

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: ``import lac`` stays cheap
if TYPE_CHECKING:
    import os
    from typing import Any

    from lac.config import Config, make_config
    from lac.runtime.policy import Policy


def _version() -> str:
    """The installed distribution's version (pyproject.toml is its one source); a source tree that was never
    installed says so."""
    from importlib.metadata import PackageNotFoundError, version  # (import lac stays cheap and JAX-free)

    try:
        return version("lac-rl")
    except PackageNotFoundError:
        return "0+unknown (not installed)"


__version__ = _version()


def load(path: str | os.PathLike[str], backend: str = "auto", threads: int = 1, **kwargs: Any) -> Policy:
    """Load an exported LAC policy: ``policy = lac.load(path); policy.act(obs)``.

    Args:
        path: A ``.onnx``, ``.tflite`` or C artifact, a run directory, or ``zoo:<env-task>/<preset>``.
        backend: ``auto`` (by file type), ``onnxruntime``, ``litert`` or ``native``.
        threads: Intra-op threads of the engine.
        **kwargs: ``allow_nonfinite``, ``verify``, ``seed`` and ``providers``, as
            [`lac.runtime.policy.load`][lac.runtime.policy.load] takes them.

    Returns:
        The [`Policy`][lac.runtime.policy.Policy].

    Raises:
        LoadError: The artifact cannot be served, or is not what it says it is.
    """
    from lac.runtime.policy import load as _load  # (import lac stays cheap and JAX-free)

    return _load(path, backend=backend, threads=threads, **kwargs)


def __getattr__(name: str) -> Any:
    if name in ("LoadError", "Policy"):  # the runtime's, imported on first use
        import lac.runtime.policy  # (import lac stays cheap and JAX-free)

        return getattr(lac.runtime.policy, name)
    if name in ("Config", "make_config"):  # the training configuration (lac.config), imported on first use
        import lac.config  # (import lac stays cheap and JAX-free)

        return getattr(lac.config, name)
    raise AttributeError(f"module 'lac' has no attribute {name!r}")


__all__ = ["Config", "LoadError", "Policy", "__version__", "load", "make_config"]
