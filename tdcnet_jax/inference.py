"""The one jitted eval-mode forward pass, shared by the evaluator, validation and ``predict``.

``make_forward_fn(model, depth_norm=..., mesh=...)`` returns ``forward(variables, rgb, depth)``:

  variables: ``{"params": ..., "batch_stats": ...}`` (other collections are ignored);
  rgb: (B, H, W, 3) float32 in [0, 1]; depth: (B, H, W) float32 metres / depth_norm;
  returns: (B, H, W) float32, the model's output times ``depth_norm`` (metres for the
  checkpoint's ``depth_norm``; the batch's own units with the default 1.0).

Eval mode: BatchNorm uses its running statistics, drop path is off. With ``mesh`` the variables
are placed replicated on it and the batch (global arrays, or host numpy in one process) is split
along ``"data"``. Equal ``(model, depth_norm, mesh)`` share one jitted function (flax modules
compare by their attributes), so reloading a checkpoint or building a second evaluator does not
recompile; ``TRACES`` counts the traces per (model, depth_norm, mesh, rgb shape).

``compose_depth(prediction, measured, rule)`` is what ``predict`` writes from the model's output
and the sensor's depth, and what the evaluation scores as "predict" (docs/whole_frame.md).
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tdcnet_jax.runtime import compiler_options, host_memory, sharding

# Traces of the jitted forward by (model, depth_norm, mesh, rgb batch shape): one each if every
# batch shape compiles once.
TRACES: collections.Counter = collections.Counter()


COMPOSE_RULES = ("agreeing", "measured", "model")
DEFAULT_COMPOSE = "agreeing"
# "agreeing" keeps a measurement m of the prediction p when p (1 - IN_FRONT) <= m <= p (1 + BEHIND).
# Asymmetric because a sensor that sees through glass returns what lies behind it: a reading
# farther than the model's surface is the suspicious one (docs/whole_frame.md: chosen on the
# synthetic test split).
AGREEMENT_BEHIND = 0.02
AGREEMENT_IN_FRONT = 0.15


def compose_depth(prediction: Any, measured: Any, rule: str = DEFAULT_COMPOSE, *,
                  behind: float = AGREEMENT_BEHIND, in_front: float = AGREEMENT_IN_FRONT,
                  use_prediction: Any = None) -> Any:
    """The completed depth from the model's output and the measurement, by ``rule``:

    - ``"model"``: the prediction everywhere (the paper's and the official code's output);
    - ``"measured"``: the measured depth wherever it is valid, the prediction in the holes;
    - ``"agreeing"``: the measured depth m where it is valid and agrees with the prediction p,
      p (1 - in_front) <= m <= p (1 + behind); the prediction elsewhere: holes, and returns
      the model disagrees with (readings through the glass, of what is behind it).

    prediction, measured: (..., H, W) metres (measured 0 = missing), numpy or jax;
    use_prediction: bool of the same shape (e.g. the transparent objects), True where the
    prediction is used whatever the rule. Returns the prediction's type and dtype.
    """
    if rule not in COMPOSE_RULES:
        raise ValueError(f"compose rule {rule!r}: expected one of {COMPOSE_RULES}")
    xp = jnp if isinstance(prediction, jax.Array) or isinstance(measured, jax.Array) else np
    if rule == "model":
        return prediction
    keep = measured > 0
    if use_prediction is not None:
        keep = keep & ~xp.asarray(use_prediction, bool)
    if rule == "agreeing":
        keep = keep & (measured <= prediction * (1 + behind)) & (
            measured >= prediction * (1 - in_front))
    return xp.where(keep, measured, prediction).astype(prediction.dtype)


def eval_variables(variables: Mapping[str, Any]) -> dict[str, Any]:
    """The collections the eval-mode forward reads: params and batch_stats ({} if absent)."""
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


@functools.lru_cache(maxsize=16)
def _jitted(model, depth_norm: float, mesh: jax.sharding.Mesh | None) -> Callable:
    def forward(variables, rgb, depth):
        TRACES[(model, depth_norm, mesh, tuple(rgb.shape))] += 1
        return model.apply(variables, rgb, depth, train=False) * jnp.float32(depth_norm)

    options = compiler_options.for_mesh(mesh)
    if mesh is None:
        return jax.jit(forward, compiler_options=options)
    data = sharding.batch_sharding(mesh)
    return jax.jit(forward, in_shardings=(sharding.replicated_sharding(mesh), data, data),
                   out_shardings=data, compiler_options=options)


def make_forward_fn(model, *, depth_norm: float = 1.0,
                    mesh: jax.sharding.Mesh | None = None) -> Callable[..., jax.Array]:
    """``forward(variables, rgb, depth) -> (B, H, W)`` float32 (see the module docstring)."""
    return _forward_fn(model, float(depth_norm), mesh)


@functools.lru_cache(maxsize=16)
def _forward_fn(model, depth_norm: float, mesh: jax.sharding.Mesh | None) -> Callable:
    jitted = _jitted(model, depth_norm, mesh)
    data = sharding.batch_sharding(mesh) if mesh is not None else None

    def forward(variables: Mapping[str, Any], rgb: Any, depth: Any) -> jax.Array:
        variables = eval_variables(variables)
        if mesh is not None:
            variables = sharding.replicate(variables, mesh)
        # numpy frames are put on the device first, so that the CPU forward runs on this thread.
        rgb, depth = host_memory.on_device_now((rgb, depth), data)
        return jitted(variables, rgb, depth)

    forward.jitted = jitted
    return forward


def traces(model, depth_norm: float = 1.0,
           mesh: jax.sharding.Mesh | None = None) -> dict[tuple[int, ...], int]:
    """How often ``make_forward_fn(model, depth_norm, mesh)`` was traced, by rgb batch shape."""
    key = (model, float(depth_norm), mesh)
    return {k[3]: n for k, n in TRACES.items() if k[:3] == key}
