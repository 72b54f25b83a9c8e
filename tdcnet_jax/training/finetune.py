"""The choices of small-data fine-tuning (``config.finetune``), each a pure piece the trainer
composes:

- ``trainable``: which top-level parts of the network the optimizer updates
  (``TRAINABLE_PRESETS``: "all", "fusion_decoder", "decoder", or a comma list of the model's
  parameter scopes, e.g. "resnet,fusion,decoder,final"); the others get a zero update, weight
  decay included (``optax.multi_transform``).
- ``batch_norm``: "update" (train-mode BatchNorm: batch statistics, running averages updated,
  as in pre-training) or "frozen" (the running statistics of the source normalize, and stay).
- ``beta``: "restart" (the loss-ratio rule starts again at alpha) or "continue" (from the
  source run's final beta, which its checkpoint stores with the scheduler state).

``optim.warmup_steps`` (``schedules.lr_schedule``) is the fourth; mixing the source data back in
is ``data.train`` with ``data.train_weights``. configs/finetune.py's docstring says which values
the measurements chose (docs/finetuning.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import flax.linen as nn
import jax
import optax

from tdcnet_jax.errors import UserError
from tdcnet_jax.models.layers import BatchNorm

BATCH_NORM_MODES = ("update", "frozen")
BETA_MODES = ("restart", "continue")
# The model's top-level parameter scopes each preset trains; "all" trains every scope.
TRAINABLE_PRESETS = {
    "fusion_decoder": ("fusion", "decoder", "final"),
    "decoder": ("decoder", "final"),
}


def trainable_scopes(spec: str, scopes: Iterable[str]) -> tuple[str, ...]:
    """The scopes ``spec`` (``config.finetune.trainable``) trains, out of the model's ``scopes``
    (the top-level keys of its params). Raises UserError naming an unknown scope."""
    scopes = tuple(scopes)
    spec = str(spec).strip()
    if spec == "all":
        return scopes
    names = TRAINABLE_PRESETS.get(spec) or tuple(s.strip() for s in spec.split(",") if s.strip())
    unknown = [n for n in names if n not in scopes]
    if unknown or not names:
        raise UserError(f"finetune.trainable {spec!r}: expected 'all', one of "
                        f"{sorted(TRAINABLE_PRESETS)} or a comma list of the model's parameter "
                        f"scopes {list(scopes)}" + (f"; {unknown[0]!r} is none" if unknown
                                                     else ""))
    return tuple(s for s in scopes if s in names)


def partial_optimizer(tx: optax.GradientTransformation, trainable: Iterable[str]
                      ) -> optax.GradientTransformation:
    """``tx`` on the parameters under the top-level scopes ``trainable``, a zero update on the
    rest (their moments are never allocated: optax.set_to_zero keeps no state)."""
    trainable = frozenset(trainable)

    def labels(params: Mapping[str, Any]) -> dict[str, Any]:
        return {scope: jax.tree.map(lambda _, s=scope: "train" if s in trainable else "frozen",
                                    tree)
                for scope, tree in params.items()}

    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


def _batch_norm_on_running_stats(next_fun, args, kwargs, context):
    # BatchNorm.__call__(x, train, input_bias=None): train=False normalizes with the running
    # statistics and leaves them unchanged; every other module (drop path) keeps its mode.
    if isinstance(context.module, BatchNorm) and context.method_name == "__call__":
        if "train" in kwargs:
            kwargs = {**kwargs, "train": False}
        elif len(args) >= 2:
            args = (args[0], False, *args[2:])
    return next_fun(*args, **kwargs)


def frozen_batch_norm():
    """A context under which a model traced in train mode runs its BatchNorms in inference mode
    (``flax.linen.intercept_methods``), for ``steps.loss_fn(..., batch_norm="frozen")``."""
    return nn.intercept_methods(_batch_norm_on_running_stats)


@dataclasses.dataclass(frozen=True)
class SourceBeta:
    """The smooth-loss weight a fine-tuning run starts at. reduced: the source run's loss-ratio
    rule had lowered beta (the scheduler's state to start from); beta: its final value; why:
    the line the run prints."""

    reduced: bool
    beta: float | None
    why: str


def source_beta(mode: str, host_state: Mapping[str, Any] | None,
                source_config: Mapping[str, Any] | None, loss_config: Any,
                source: str) -> SourceBeta:
    """What ``config.finetune.beta`` = ``mode`` starts the run at, from the source
    checkpoint's stored host state (``checkpoints.load_host_state``; None for a converted
    checkpoint) and config (its ``loss`` group)."""
    if mode not in BETA_MODES:
        raise UserError(f"finetune.beta must be one of {BETA_MODES}, got {mode!r}")
    alpha, factor = float(loss_config.alpha), float(loss_config.reduced_factor)
    if mode == "restart":
        return SourceBeta(False, alpha, f"beta restarts at alpha = {alpha:g}")
    scheduler = (host_state or {}).get("scheduler")
    if not isinstance(scheduler, Mapping) or "reduced" not in scheduler:
        return SourceBeta(False, alpha, f"init_from {source} stores no beta (not a training "
                                        f"run's checkpoint): beta starts at alpha = {alpha:g}")
    reduced = bool(scheduler["reduced"])
    loss = dict((source_config or {}).get("loss") or {})
    src_alpha = float(loss.get("alpha", alpha))
    src_factor = float(loss.get("reduced_factor", factor))
    final = src_alpha * src_factor if reduced else src_alpha
    mine = alpha * factor if reduced else alpha
    line = (f"beta continues from init_from's final beta {final:g} "
            f"({'lowered' if reduced else 'not lowered'} by its loss-ratio rule)")
    if abs(final - mine) > 1e-12:
        line += (f"; with this run's loss.alpha {alpha:g} and reduced_factor {factor:g} that is "
                 f"{mine:g}")
    return SourceBeta(reduced, mine, line)
