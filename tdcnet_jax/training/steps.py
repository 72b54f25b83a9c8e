"""Train state and the jit-compiled train step (evaluation is ``evaluation.Evaluator``'s, on the
forward of ``inference.make_forward_fn``).

The pure pieces (``loss_fn``, ``train_step``) compose with any flax model called as
``model.apply(variables, rgb, depth, train=..., mutable=["batch_stats"], rngs={"dropout": k})``
that returns (B, H, W) depth in metres. ``make_train_step`` jits them, with
the state donated, and pins shardings to a ``sharding.create_mesh`` mesh when one is given:
parameters and optimizer state replicated, the batch split along ``"data"``. Under jit the
global batch is one array, so BatchNorm statistics are global-batch ones on any device count.

Mixed precision (``config.model.dtype = "bfloat16"``): the model computes in bf16 while its
parameters, BatchNorm statistics, gradients and optimizer state stay float32
(``check_state_precision`` refuses anything narrower); the prediction is cast to float32
before the losses, so the surface normals and both loss terms are float32 too.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.training import train_state

from tdcnet_jax.objective import losses
from tdcnet_jax.runtime import compiler_options, host_memory, sharding
from tdcnet_jax.training import finetune

Batch = Mapping[str, jax.Array]


class TrainState(train_state.TrainState):
    """flax TrainState plus BatchNorm statistics, the dropout rng and a skip counter.

    step: int32, number of updates applied (equal to optax's count, so ``lr_fn(step)`` is the
    lr of the next update; a skipped batch advances neither, so each skip delays the epoch
    milestones of the lr schedule by one step).
    skipped_steps: int32, number of batches whose loss or gradient was non-finite and whose
    update was dropped. rng: uint32 (2,) key, split once per train step.
    lr_fn: the optimizer's lr schedule (static), for logging; None if unknown.
    """

    batch_stats: Any = struct.field(pytree_node=True)
    rng: jax.Array = struct.field(pytree_node=True)
    skipped_steps: jax.Array = struct.field(pytree_node=True)
    lr_fn: Callable | None = struct.field(pytree_node=False, default=None)


def create_train_state(model: nn.Module, tx: optax.GradientTransformation, rng: jax.Array,
                       image_size: tuple[int, int], *, lr_fn: Callable | None = None,
                       mesh: jax.sharding.Mesh | None = None) -> TrainState:
    """Initialises the model on a dummy (1, H, W) input and the optimizer on its parameters.

    rng: uint32 (2,) key (``jax.random.PRNGKey``); image_size: (H, W), multiples of 16 for
    TDCNet. With ``mesh`` the state is replicated over it.
    """
    init_rng, state_rng = jax.random.split(rng)
    h, w = image_size
    rgb = jnp.zeros((1, h, w, 3), jnp.float32)
    depth = jnp.zeros((1, h, w), jnp.float32)
    variables = jax.jit(functools.partial(model.init, train=False))({"params": init_rng}, rgb,
                                                                     depth)
    return train_state_from_variables(model, tx, variables, state_rng, lr_fn=lr_fn, mesh=mesh)


def train_state_from_variables(model: nn.Module, tx: optax.GradientTransformation,
                               variables: Mapping[str, Any], rng: jax.Array, *,
                               lr_fn: Callable | None = None,
                               mesh: jax.sharding.Mesh | None = None) -> TrainState:
    """A step-0 train state on given ``{"params", "batch_stats"}`` (e.g. converted official
    weights, to fine-tune); rng: the key the train steps split for drop path."""
    params = variables["params"]
    check_state_precision({"params": params, "batch_stats": variables.get("batch_stats", {})})
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        apply_fn=model.apply,
        params=params,
        tx=tx,
        # One compiled init for all the moments: op by op, every parameter shape would leave
        # its own small executable in JAX's caches for the life of the process.
        opt_state=jax.jit(tx.init)(params),
        batch_stats=variables.get("batch_stats", {}),
        rng=rng,
        skipped_steps=jnp.zeros((), jnp.int32),
        lr_fn=lr_fn,
    )
    return sharding.replicate(state, mesh) if mesh is not None else state


def loss_fn(params: Any, batch_stats: Any, batch: Batch, beta: jax.Array, rng: jax.Array, *,
            apply_fn: Callable, loss_config: Any, batch_norm: str = "update"):
    """The training objective of one batch, differentiable in ``params``.

    Forward in train mode (BatchNorm on batch statistics, drop path on ``rng``), then
    ``losses.total_loss``. ``batch_norm="frozen"``: the BatchNorms normalize with their running
    statistics and keep them (``finetune.frozen_batch_norm``). Returns
    (loss, (parts, new_batch_stats)).
    """
    variables = {"params": params, "batch_stats": batch_stats}
    if batch_norm not in finetune.BATCH_NORM_MODES:
        raise ValueError(f"batch_norm must be one of {finetune.BATCH_NORM_MODES}, "
                         f"got {batch_norm!r}")
    frozen = finetune.frozen_batch_norm() if batch_norm == "frozen" else contextlib.nullcontext()
    with frozen:
        pred, updates = apply_fn(variables, batch["rgb"], batch["depth"], train=True,
                                 mutable=["batch_stats"], rngs={"dropout": rng})
    # Losses and normals in float32 whatever the model's compute dtype.
    loss, parts = losses.total_loss(pred.astype(jnp.float32), batch, beta, loss_config)
    return loss, (parts, updates.get("batch_stats", batch_stats))


def check_state_precision(tree: Any, where: str = "train state") -> None:
    """Raises ValueError naming the first floating leaf narrower than float32.

    The mixed-precision policy: parameters, BatchNorm statistics and optimizer moments are
    float32 (AdamW's update of bf16 weights would lose most small steps to rounding).
    """
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        dtype = jnp.result_type(leaf)
        if jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).bits < 32:
            raise ValueError(f"{where}: {jax.tree_util.keystr(path)} is {dtype.name}; "
                             f"parameters and BatchNorm statistics must be float32 (the model's "
                             f"dtype sets the compute precision only)")


def _select(keep_new: jax.Array, new: Any, old: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(keep_new, a, b), new, old)


def train_step(state: TrainState, batch: Batch, beta: jax.Array, *, loss_config: Any,
               batch_norm: str = "update") -> tuple[TrainState, dict[str, jax.Array]]:
    """One AdamW step on one batch. Pure; jit it with ``make_train_step``.

    beta: float32 scalar, the smooth-loss weight (traced, so new values never recompile).
    A batch whose loss or gradient norm is not finite leaves params, opt_state, batch_stats
    and step bit-identical and increments ``skipped_steps``.
    Returns (new_state, metrics) with float32 scalars loss, depth_loss, smooth_loss (the
    unweighted term), grad_norm, lr (of this update), beta and skipped (1.0 if dropped).
    """
    rng, step_rng = jax.random.split(state.rng)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, (parts, new_batch_stats)), grads = grad_fn(
        state.params, state.batch_stats, batch, beta, step_rng, apply_fn=state.apply_fn,
        loss_config=loss_config, batch_norm=batch_norm)
    # Gradients in the parameters' dtype (float32), so the update never runs in bf16.
    grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, state.params)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updated = state.apply_gradients(grads=grads, batch_stats=new_batch_stats)
    new_state = state.replace(
        step=jnp.where(finite, updated.step, state.step),
        params=_select(finite, updated.params, state.params),
        opt_state=_select(finite, updated.opt_state, state.opt_state),
        batch_stats=_select(finite, updated.batch_stats, state.batch_stats),
        rng=rng,
        skipped_steps=state.skipped_steps + jnp.where(finite, 0, 1).astype(jnp.int32),
    )
    out = dict(parts)
    out["grad_norm"] = grad_norm
    out["beta"] = jnp.asarray(beta, jnp.float32)
    out["skipped"] = jnp.where(finite, 0.0, 1.0)
    if state.lr_fn is not None:
        out["lr"] = jnp.asarray(state.lr_fn(state.step), jnp.float32)
    return new_state, out


def _as_beta(beta: Any) -> Any:
    # One dtype for every beta (python floats are weakly typed), so the cache key never changes.
    if isinstance(beta, jax.core.Tracer):
        return beta.astype(jnp.float32)
    return np.asarray(beta, np.float32)


def memory_optimized_schedule(config: Any) -> bool:
    """Whether the train step compiles with XLA:CPU's memory-optimized scheduler
    (``config.cpu_train_schedule``: "auto", the default, and "memory_optimized" do; "default"
    keeps XLA's own scheduler)."""
    return config.get("cpu_train_schedule", "auto") in ("auto", "memory_optimized")


def make_train_step(loss_config: Any, *, mesh: jax.sharding.Mesh | None = None,
                    donate: bool = True,
                    xla_options: Mapping[str, Any] | None = None,
                    memory_optimized_schedule: bool = True,
                    batch_norm: str = "update") -> Callable:
    """``train_step(state, batch, beta) -> (state, metrics)`` jitted, the state donated.

    ``batch_norm``: "update" or "frozen" (``loss_fn``; ``config.finetune.batch_norm``).

    ``xla_options``: compiler options, default ``compiler_options.for_mesh(mesh,
    memory_optimized=memory_optimized_schedule)`` ({} keeps XLA's defaults; the trainer passes
    ``memory_optimized_schedule(config)``). A batch of numpy arrays is put on the device before
    the step (``host_memory.on_device_now``). The returned function's ``.jitted`` attribute is
    the underlying ``jax.jit`` object (for ``lower``, cost analysis, or ``_cache_size()`` to
    count compilations).
    """
    step = functools.partial(train_step, loss_config=loss_config, batch_norm=batch_norm)
    kwargs: dict[str, Any] = {"donate_argnums": (0,) if donate else ()}
    if xla_options is None:
        xla_options = compiler_options.for_mesh(mesh,
                                                memory_optimized=memory_optimized_schedule)
    kwargs["compiler_options"] = dict(xla_options)
    batch_target = sharding.batch_sharding(mesh) if mesh is not None else None
    if mesh is not None:
        rep = sharding.replicated_sharding(mesh)
        kwargs["in_shardings"] = (rep, batch_target, rep)
        kwargs["out_shardings"] = (rep, rep)
    jitted = jax.jit(step, **kwargs)

    @functools.wraps(train_step)
    def run(state: TrainState, batch: Batch, beta: Any):
        # A numpy batch is put on the device first, so that the CPU step runs on this thread.
        batch = host_memory.on_device_now(batch, batch_target)
        return jitted(state, batch, _as_beta(beta))

    run.jitted = jitted
    return run
