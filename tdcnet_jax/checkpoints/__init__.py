"""Checkpoints: the model-checkpoint format (``model_files``), integrity checks
(``integrity``), the training run's manager (``manager``), the data fields a checkpoint fixes
(``data_config``) and the conversion of the official PyTorch weights (``convert``).

The public names are re-exported here: ``checkpoints.load(path)``, ``checkpoints.resolve``,
``checkpoints.TrainCheckpointManager``, ``checkpoints.CheckpointError``, ...
"""

from tdcnet_jax.checkpoints.data_config import (
    MODEL_DATA_FIELDS,
    REQUIRED_DATA_FIELDS,
    eval_data_config,
)
from tdcnet_jax.checkpoints.integrity import (
    CONFIG_ITEM,
    DAMAGED_SUFFIX,
    MODEL_ITEM,
    STEP_METADATA,
    checkpoint_damage,
    set_aside,
    set_aside_damaged_steps,
    step_metric,
    step_numbers,
)
from tdcnet_jax.checkpoints.manager import (
    DATA_ITEM,
    HOST_ITEM,
    TRAIN_ITEM,
    TRAIN_ITEMS,
    VAL_METRIC,
    TrainCheckpointManager,
    load_host_state,
)
from tdcnet_jax.checkpoints.model_files import (
    CheckpointError,
    is_model_checkpoint,
    load,
    load_config,
    resolve,
    save_model,
)
from tdcnet_jax.runtime.abandoned_reads import quiet_abandoned_reads

__all__ = [
    "CONFIG_ITEM", "DAMAGED_SUFFIX", "DATA_ITEM", "HOST_ITEM", "MODEL_DATA_FIELDS", "MODEL_ITEM",
    "REQUIRED_DATA_FIELDS", "STEP_METADATA", "TRAIN_ITEM", "TRAIN_ITEMS", "VAL_METRIC",
    "CheckpointError", "TrainCheckpointManager", "checkpoint_damage", "eval_data_config",
    "is_model_checkpoint", "load", "load_config", "load_host_state", "quiet_abandoned_reads",
    "resolve", "save_model", "set_aside", "set_aside_damaged_steps", "step_metric", "step_numbers",
]
