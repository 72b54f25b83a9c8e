"""Datasets: TFDS builders over the official layouts, per-sample processing, grain loaders.

Modules: ``transcg``, ``cleargrasp``, ``omniverse`` (builders ``transcg``, ``cleargrasp``,
``omniverse_object``), ``synthetic`` (builder ``synthetic_transparent``), ``rgbd_folder``
(builder ``rgbd_folder``: one's own captures), ``camera`` (camera conventions), ``preprocess``
(per sample), ``pipeline`` (loaders), ``prepare`` (preparation and its CLI). Importing this
package is cheap: the builder modules (and TFDS) are imported only when a builder is asked for.

``DATASETS`` is the one list of datasets: the prepare CLI's choices and the config's
``data.manual_dir`` keys come from it. A dataset defined outside the package registers itself
with ``register_dataset(name, BuilderClass)`` (a ``builder.DepthDatasetBuilder`` subclass).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

from tdcnet_jax.errors import UserError


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A registered dataset: its TFDS name, where its builder is, and whether it is generated
    (``generated``: made by this package; else read from the user's download, ``manual_dir``)."""

    name: str
    builder: str | Any  # the module that defines the builder (imported lazily), or the class
    generated: bool = False


DATASETS: dict[str, Dataset] = {}
# The generated dataset's defaults (``data.synthetic`` in the config, the prepare CLI).
SYNTHETIC_DEFAULTS = {"num_scenes": 300, "seed": 0, "sensors": "D435,L515", "glass": "holes"}


def register_dataset(name: str, builder: str | Any, *, generated: bool = False) -> Dataset:
    """Adds dataset ``name``; ``builder``: its builder class, or the module defining it."""
    DATASETS[name] = Dataset(name, builder, generated)
    return DATASETS[name]


register_dataset("transcg", "tdcnet_jax.data.transcg")
register_dataset("cleargrasp", "tdcnet_jax.data.cleargrasp")
register_dataset("omniverse_object", "tdcnet_jax.data.omniverse")
register_dataset("synthetic_transparent", "tdcnet_jax.data.synthetic.builder", generated=True)
register_dataset("rgbd_folder", "tdcnet_jax.data.rgbd_folder")  # your own captures


def real_datasets() -> tuple[str, ...]:
    """The datasets read from a download (each has a ``data.manual_dir.<name>`` key)."""
    return tuple(name for name, d in DATASETS.items() if not d.generated)


def builder_class(name: str):
    """The registered TFDS builder class of dataset ``name`` (imports its module)."""
    if name not in DATASETS:
        raise UserError(f"unknown dataset {name!r}; known: {sorted(DATASETS)}")
    builder = DATASETS[name].builder
    if not isinstance(builder, str):
        return builder
    importlib.import_module(builder)
    import tensorflow_datasets as tfds  # noqa: PLC0415

    return tfds.builder_cls(name)
