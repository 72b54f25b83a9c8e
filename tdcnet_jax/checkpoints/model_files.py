"""A *model checkpoint* (orbax): what ``convert`` writes and ``load`` reads.

A model checkpoint is an orbax composite checkpoint directory with two items:

    <dir>/model/    {"params": ..., "batch_stats": ...} (StandardSave)
    <dir>/config/   JSON: {"model": TDCNet attributes, "data": {"image_size": [H, W],
                     "depth_min", "depth_max", "depth_norm", ...}, ...}

``python -m tdcnet_jax.convert`` writes one; training writes one per step under
``<workdir>/checkpoints/<step>/`` and adds its own items beside these two (``manager``).
``load`` accepts any of: a model checkpoint, a ``checkpoints/`` folder or a training workdir:
there, ``step`` if given, else the run's selected step (the one with the lowest validation RMSE,
step 0 of a fine-tuning run included), else (no step has one) the latest; ``resolve`` skips
damaged steps (``integrity``).
"""

from __future__ import annotations

import json
import pathlib
import sys
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp

from tdcnet_jax.checkpoints.integrity import (
    CONFIG_ITEM,
    MODEL_ITEM,
    _cached_damage,
    step_metric,
    step_numbers,
)
from tdcnet_jax.errors import UserError
from tdcnet_jax.models import TDCNet, abstract_variables, create_model
from tdcnet_jax.runtime.abandoned_reads import quiet_abandoned_reads


class CheckpointError(UserError):
    """A path that is not a readable tdcnet_jax checkpoint (the message says why)."""


def _to_jsonable(tree: Any) -> Any:
    return json.loads(json.dumps(tree, default=lambda o: o.tolist() if hasattr(o, "tolist")
                                 else list(o) if isinstance(o, tuple) else str(o)))


def save_model(directory: str | pathlib.Path, variables: Mapping[str, Any],
               config: Mapping[str, Any]) -> pathlib.Path:
    """Writes ``variables`` ({'params', 'batch_stats'}) and ``config`` as a model checkpoint."""
    directory = pathlib.Path(directory).absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(directory, args=ocp.args.Composite(**{
            MODEL_ITEM: ocp.args.StandardSave(dict(variables)),
            CONFIG_ITEM: ocp.args.JsonSave(_to_jsonable(dict(config))),
        }))
    return directory


def is_model_checkpoint(path: pathlib.Path) -> bool:
    return (path / MODEL_ITEM).is_dir() and (path / CONFIG_ITEM).is_dir()


def resolve(path: str | pathlib.Path, step: int | None = None) -> pathlib.Path:
    """The model-checkpoint directory that ``path`` designates (see the module docstring).

    Without ``step``, in a run's step folders: the intact step with the lowest validation RMSE
    (``integrity.step_metric``; a tie: the later step, the one training keeps), else the newest
    intact step (a damaged one is skipped with one line on stderr); a damaged single checkpoint
    or a damaged ``step`` is refused.
    """
    path = pathlib.Path(path).expanduser().absolute()
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not path.is_dir():
        raise CheckpointError(
            f"{path} is a file, not a checkpoint directory; an official PyTorch checkpoint must "
            f"first be converted: python -m tdcnet_jax.convert --torch {path} --out DIR")
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if not any(path.iterdir()):
        raise CheckpointError(f"{path} is not a tdcnet_jax checkpoint: the folder is empty (a "
                              f"damaged checkpoint, or not one)")
    if is_model_checkpoint(path) or (path / "_CHECKPOINT_METADATA").exists():
        damage = _cached_damage(path)
        if damage:
            raise CheckpointError(f"checkpoint {path} is damaged: {damage}; it cannot be used "
                                  f"(convert or copy it again)")
        return path
    steps = step_numbers(path)
    if steps and step is not None:
        if step not in steps:
            raise CheckpointError(f"{path} has no step {step} (steps: {steps})")
        damage = _cached_damage(path / str(step))
        if damage:
            raise CheckpointError(f"checkpoint step folder {path / str(step)} is damaged: "
                                  f"{damage}")
        return path / str(step)
    scored = {s: m for s in steps if (m := step_metric(path / str(s))) is not None}
    # the best by validation first (lowest RMSE, later step on a tie), then newest first
    order = sorted(scored, key=lambda s: (scored[s], -s)) + [
        s for s in reversed(steps) if s not in scored]
    skipped = []
    for s in order:
        damage = _cached_damage(path / str(s))
        if damage is None:
            which = ("the best good one by validation RMSE" if s in scored
                     else "the newest good one")
            for bad, why in skipped:
                print(f"warning: checkpoint step folder {path / str(bad)} is damaged ({why}); "
                      f"using step {s}, {which}", file=sys.stderr, flush=True)
            return path / str(s)
        skipped.append((s, damage))
    if skipped:
        raise CheckpointError(
            f"{path}: every step folder is damaged ("
            + "; ".join(f"{s}: {why}" for s, why in skipped) + ")")
    raise CheckpointError(
        f"{path} is not a tdcnet_jax checkpoint: expected '{MODEL_ITEM}/' and '{CONFIG_ITEM}/' "
        f"inside it, or numbered step folders holding them, or a 'checkpoints/' folder")


def load_config(path: str | pathlib.Path, step: int | None = None) -> dict:
    """The config stored with a checkpoint."""
    directory = resolve(path, step)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        restored = ckptr.restore(directory, args=ocp.args.Composite(
            **{CONFIG_ITEM: ocp.args.JsonRestore()}))
    return dict(restored[CONFIG_ITEM])


def load(path: str | pathlib.Path, step: int | None = None) -> tuple[TDCNet, dict, dict]:
    """Loads a checkpoint: returns ``(model, variables, config)``.

    ``variables`` is ``{'params', 'batch_stats'}`` of float32 arrays on the default device.
    """
    quiet_abandoned_reads()
    directory = resolve(path, step)
    config = load_config(directory)
    if "model" not in config:
        raise CheckpointError(f"{directory}: its config has no 'model' entry")
    try:
        model = create_model(config["model"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{directory}: its model config does not build a TDCNet: {e}") from e
    abstract = abstract_variables(model)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
                            abstract)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        try:
            restored = ckptr.restore(directory, args=ocp.args.Composite(
                **{MODEL_ITEM: ocp.args.StandardRestore(abstract)}))
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"{directory}: its weights do not fit the model its config "
                                  f"describes: {e}") from e
    return model, dict(restored[MODEL_ITEM]), config
