"""LAC deployment runtime: numpy, gymnasium and an inference engine; never jax, flax or tensorflow."""

from lac.runtime.policy import LoadError, Policy, load

__all__ = ["LoadError", "Policy", "load"]
