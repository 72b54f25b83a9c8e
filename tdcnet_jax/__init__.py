"""TDCNet in JAX/Flax: transparent-object depth completion."""

__version__ = "0.1.0"
