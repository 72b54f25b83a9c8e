"""Warm start: a step-0 train state on the weights of another checkpoint (fine-tuning).

``init_from`` is anything ``checkpoints.load`` reads: a converted checkpoint directory
(``python -m tdcnet_jax.convert``), one step of a training run (``<workdir>/checkpoints/<N>``),
a ``checkpoints/`` folder or a training workdir (its best step by validation RMSE, else its
latest). Its ``params`` and
``batch_stats`` replace the fresh ones; the optimizer state, the step and the rng are fresh.

strict (default): the two variable trees must have the same paths and shapes; otherwise
``WarmStartError`` names the first parameter that differs. Not strict: every tensor whose path
and shape match is taken, the others keep their fresh initialisation, and the report lists them
(e.g. a variant model with another fusion or decoder width).

The train command builds the model with the source's architecture (``model_config_from_source``:
the model fields of the source checkpoint's stored config, but those given on the command line
and the compute settings ``RUN_FIELDS``), so fine-tuning a run of any config needs no model
flags.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import numpy as np
import optax
from flax import traverse_util

from tdcnet_jax import checkpoints
from tdcnet_jax.errors import UserError
from tdcnet_jax.training import steps


class WarmStartError(UserError):
    """The source checkpoint does not fit the model (one line naming the parameter)."""


# Model fields that say how the network computes or is regularised, not which weights it has:
# a fine-tuning run keeps its own config's values for them.
RUN_FIELDS = frozenset({"dtype", "remat", "branches.swin.drop_path_rate"})


def _dotted(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}; tuples as lists (a JSON-stored config's form)."""
    out: dict[str, Any] = {}
    for key, value in dict(tree).items():
        if isinstance(value, Mapping):
            out.update(_dotted(dict(value), f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = list(value) if isinstance(value, (tuple, list)) else value
    return out


def _nested(dotted: Mapping[str, Any]) -> dict[str, Any]:
    return traverse_util.unflatten_dict({tuple(k.split(".")): v for k, v in dotted.items()})


def model_config_from_source(model_config: Mapping[str, Any], source_model: Mapping[str, Any],
                             explicit: Iterable[str] = (), *, source: str = "init_from",
                             strict: bool = True) -> dict[str, Any]:
    """``model_config`` (``config.model``) with the architecture of the init_from checkpoint:
    every field of ``source_model`` (the model config the source checkpoint stores) but
    ``RUN_FIELDS`` and the ``explicit`` ones (dotted names such as ``"embed_dim"`` or
    ``"branches.swin.depths"``: what the command line set) comes from the source.

    Raises WarmStartError (one line) when an explicit field differs from the source's and
    ``strict``: the source's weights would not fit. Returns the nested mapping ``create_model``
    reads.
    """
    mine, theirs = _dotted(model_config), _dotted(source_model)
    explicit = set(explicit)
    if strict:
        for key in sorted(explicit & set(theirs)):
            if key in mine and key not in RUN_FIELDS and mine[key] != theirs[key]:
                raise WarmStartError(
                    f"init_from {source}: model.{key} is {theirs[key]} in its config, "
                    f"{mine[key]} on the command line; drop --config.model.{key} to fine-tune "
                    f"its architecture, or set --config.init_from_strict=False to take only "
                    f"the tensors that fit")
    merged = dict(mine)
    merged.update({k: v for k, v in theirs.items() if k not in RUN_FIELDS and k not in explicit})
    return _nested(merged)


@dataclasses.dataclass(frozen=True)
class WarmStartReport:
    """source: the resolved checkpoint directory. loaded: how many tensors came from it.
    initialised: "collection/path" of the tensors left at their fresh values (strict: none).
    unused: source tensors the model has no place for."""

    source: pathlib.Path
    loaded: int
    initialised: tuple[str, ...] = ()
    unused: tuple[str, ...] = ()

    def lines(self) -> list[str]:
        out = [f"init_from {self.source}: {self.loaded} tensors loaded"
               + (f", {len(self.initialised)} newly initialised" if self.initialised else "")]
        if self.initialised:
            out.append("newly initialised: " + ", ".join(self.initialised))
        if self.unused:
            out.append("not used from the checkpoint: " + ", ".join(self.unused))
        return out


def _flat(variables: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for collection in ("params", "batch_stats"):
        tree = variables.get(collection) or {}
        for path, leaf in traverse_util.flatten_dict(dict(tree)).items():
            out["/".join((collection, *map(str, path)))] = leaf
    return out


def _unflat(flat: Mapping[str, Any]) -> dict[str, Any]:
    trees: dict[str, dict] = {"params": {}, "batch_stats": {}}
    for key, leaf in flat.items():
        collection, *path = key.split("/")
        trees[collection][tuple(path)] = leaf
    return {c: traverse_util.unflatten_dict(t) for c, t in trees.items()}


def load_variables(path: str | pathlib.Path, step: int | None = None
                   ) -> tuple[dict[str, Any], pathlib.Path]:
    """({"params", "batch_stats"}, the resolved checkpoint directory) of ``path``."""
    try:
        directory = checkpoints.resolve(path, step)
        _, variables, _ = checkpoints.load(directory)
    except checkpoints.CheckpointError as e:
        raise WarmStartError(f"init_from: {e}") from None
    return variables, directory


def merge_variables(fresh: Mapping[str, Any], source: Mapping[str, Any], *, strict: bool = True,
                    source_name: str = "init_from") -> tuple[dict[str, Any], int, list[str],
                                                              list[str]]:
    """``fresh`` with the tensors of ``source`` put in.

    Returns (variables, tensors loaded, paths left fresh, source paths not used). strict: any
    difference of paths or shapes raises WarmStartError naming the first (in the model's
    order).
    """
    fresh_flat, source_flat = _flat(fresh), _flat(source)
    merged, initialised = {}, []
    for key, leaf in fresh_flat.items():
        theirs = source_flat.get(key)
        if theirs is not None and tuple(np.shape(theirs)) == tuple(np.shape(leaf)):
            merged[key] = jax.numpy.asarray(theirs, dtype=leaf.dtype)
            continue
        if strict:
            if theirs is None:
                why = "is missing from the checkpoint"
            else:
                why = (f"has shape {tuple(np.shape(theirs))} in the checkpoint, "
                       f"{tuple(np.shape(leaf))} in the model")
            raise WarmStartError(
                f"{source_name}: parameter {key} {why}; the config's model differs from the "
                f"checkpoint's (set init_from_strict=False to take only what matches)")
        merged[key] = leaf
        initialised.append(key)
    unused = [key for key in source_flat if key not in fresh_flat]
    if strict and unused:
        raise WarmStartError(
            f"{source_name}: parameter {unused[0]} of the checkpoint has no place in the model; "
            f"the config's model differs from the checkpoint's (set init_from_strict=False to "
            f"take only what matches)")
    return _unflat(merged), len(merged) - len(initialised), initialised, unused


def warm_start_state(model, tx: optax.GradientTransformation, rng: jax.Array,
                     image_size: tuple[int, int], init_from: str | pathlib.Path, *,
                     strict: bool = True, lr_fn: Callable | None = None,
                     mesh: jax.sharding.Mesh | None = None
                     ) -> tuple[steps.TrainState, WarmStartReport]:
    """A step-0 ``TrainState`` of ``model`` with the variables of ``init_from`` and a fresh
    optimizer (``tx.init`` of those params). The rng, and the values of the tensors not taken
    (strict=False), are those ``steps.create_train_state(model, tx, rng, ...)`` gives."""
    source, directory = load_variables(init_from)
    name = f"init_from {directory}"
    init_rng, state_rng = jax.random.split(rng)
    h, w = image_size
    shapes = jax.eval_shape(functools.partial(model.init, train=False), {"params": init_rng},
                            jax.ShapeDtypeStruct((1, h, w, 3), jax.numpy.float32),
                            jax.ShapeDtypeStruct((1, h, w), jax.numpy.float32))
    variables, loaded, initialised, unused = merge_variables(
        {"params": shapes["params"], "batch_stats": shapes.get("batch_stats", {})}, source,
        strict=strict, source_name=name)
    if initialised:  # only now are fresh values needed (the same ones create_train_state makes)
        fresh = steps.create_train_state(model, tx, rng, image_size)
        variables, loaded, initialised, unused = merge_variables(
            {"params": fresh.params, "batch_stats": fresh.batch_stats}, source, strict=False,
            source_name=name)
    state = steps.train_state_from_variables(model, tx, variables, state_rng, lr_fn=lr_fn,
                                                 mesh=mesh)
    return state, WarmStartReport(directory, loaded, tuple(initialised), tuple(unused))
