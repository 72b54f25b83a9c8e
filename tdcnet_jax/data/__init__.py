"""Datasets: TFDS builders over the official layouts, per-sample processing, grain loaders.

Modules: ``transcg``, ``cleargrasp``, ``omniverse`` (builders ``transcg``, ``cleargrasp``,
``omniverse_object``), ``synthetic`` (builder ``synthetic_transparent``), ``preprocess``
(per sample), ``pipeline`` (loaders), ``prepare`` (CLI). Importing this package is cheap: the
builder modules (and TFDS) are imported only when a builder is asked for.
"""

from __future__ import annotations

import importlib

# TFDS name -> module that defines (and so registers) its builder.
BUILDER_MODULES = {
    "transcg": "tdcnet_jax.data.transcg",
    "cleargrasp": "tdcnet_jax.data.cleargrasp",
    "omniverse_object": "tdcnet_jax.data.omniverse",
    "synthetic_transparent": "tdcnet_jax.data.synthetic",
}


def builder_class(name: str):
    """The registered TFDS builder class of dataset ``name`` (imports its module)."""
    if name not in BUILDER_MODULES:
        raise ValueError(f"unknown dataset {name!r}; known: {sorted(BUILDER_MODULES)}")
    importlib.import_module(BUILDER_MODULES[name])
    import tensorflow_datasets as tfds  # noqa: PLC0415

    return tfds.builder_cls(name)
