"""The data fields a checkpoint fixes for evaluation and prediction (``eval_data_config``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import ml_collections

from tdcnet_jax.checkpoints.model_files import CheckpointError

# The checkpoint's data fields that define what the model was trained on; they override the
# evaluation config's (``eval_data_config``).
MODEL_DATA_FIELDS = ("image_size", "depth_min", "depth_max", "depth_norm", "intrinsics_rule")
REQUIRED_DATA_FIELDS = ("image_size", "depth_min", "depth_max")


def eval_data_config(data_config: Any, checkpoint_config: Mapping[str, Any],
                     where: str = "checkpoint") -> ml_collections.ConfigDict:
    """``data_config`` (``config.data``: dataset locations, workers; None: nothing else) with
    the fields the model was trained with (``MODEL_DATA_FIELDS``: image_size as a tuple, the
    depth range, depth_norm (default 1.0), ...) taken from the checkpoint's config.

    Raises CheckpointError naming ``where`` if the checkpoint config lacks
    ``REQUIRED_DATA_FIELDS``.
    """
    ckpt_data = checkpoint_config.get("data") or {}
    missing = [k for k in REQUIRED_DATA_FIELDS if k not in ckpt_data]
    if missing:
        raise CheckpointError(f"{where}: its config has no data.{', data.'.join(missing)}; a "
                              "checkpoint written by tdcnet_jax.convert or train.py stores them")
    if isinstance(data_config, ml_collections.ConfigDict):
        data_config = data_config.to_dict()
    out = ml_collections.ConfigDict({"depth_norm": 1.0, **dict(data_config or {})})
    casts = {"image_size": lambda v: tuple(int(s) for s in v), "intrinsics_rule": str}
    for key in MODEL_DATA_FIELDS:
        if key in ckpt_data:
            out[key] = casts.get(key, float)(ckpt_data[key])
    return out
