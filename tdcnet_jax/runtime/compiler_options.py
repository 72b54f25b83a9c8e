"""XLA compiler options for this project's jitted functions (train, eval and forward steps).

Why: XLA:CPU hands every convolution, dot and reduction to YNNPACK by default. For this model's
convolutions YNNPACK is the slower library, the kernel gradient most of all; XLA's own (Eigen)
convolutions are faster (``benchmarks/train_step.py --xla_cpu_fusions xla_default`` measures the
full step both ways; docs/performance.md has the figures).

So on CPU the library fusions are chosen explicitly (``CPU_LIBRARY_FUSIONS``), without
convolutions. That also avoids an accuracy loss: with YNNPACK taking both the convolutions and the
reductions, jaxlib 0.10.2 on an AVX2 CPU computed part of the model's gradients about 1e-2 away
from float64 (``tests/test_model_parity.py`` holds these options' gradients to float64).

The options are per compilation (``jax.jit(..., compiler_options=...)``): they change nothing
else in the process, and a researcher's own ``jax.jit`` can pass ``for_platform("cpu")`` to get
the same. They are left out when ``XLA_FLAGS`` already sets the YNNPACK fusions (the user's
choice wins) and when this jaxlib does not know them.

``memory_optimized=True`` adds XLA:CPU's memory-optimized instruction scheduler
(``CPU_MEMORY_SCHEDULER``; train steps get it through ``config.cpu_train_schedule``, whose
default "auto" asks for it). XLA's default (concurrency-optimized) scheduler starts work as
early as it can, so that independent thunks run side by side: in a train step that keeps
transposed copies of activations alive from the forward pass on, and with
``config.model.remat`` it hoists every block's recomputation to the start of the backward pass,
where all of them are alive at once and rematerialisation saves nothing. On this model's train
step the memory-optimized one gives a much smaller peak for a step about 2 % slower
(``benchmarks/train_step.py --cpu_train_schedule default`` compares; docs/performance.md has
the figures). The forward keeps XLA's scheduler: it holds few activations.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import jax
import jax.numpy as jnp

YNN_FUSION_OPTION = "xla_cpu_experimental_ynn_fusion_type"
# XLA's default list is INDIVIDUAL_DOT, INDIVIDUAL_CONVOLUTION, REDUCE; this drops convolutions.
CPU_LIBRARY_FUSIONS = ("LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT", "LIBRARY_FUSION_TYPE_REDUCE")
CPU_MEMORY_SCHEDULER = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
# XLA's oneDNN library fusion for convolutions, for benchmarks/cpu_deployment.py --onednn and
# benchmarks/train_step.py --onednn. Not adopted: jaxlib 0.10.2 accepts the option, but no
# convolution of the model ends up in a oneDNN fusion (same compiled code, same timings).
ONEDNN_CONV_OPTION = {
    "xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"}


def for_platform(platform: str | None = None,
                 library_fusions: tuple[str, ...] | None = None, *,
                 memory_optimized: bool = False) -> dict[str, Any]:
    """The compiler options for computations on ``platform`` (default: JAX's default backend).

    On CPU: the YNNPACK fusion list (``library_fusions`` overrides ``CPU_LIBRARY_FUSIONS``; an
    empty tuple: no YNNPACK at all), plus ``CPU_MEMORY_SCHEDULER`` with ``memory_optimized``.
    {} off CPU. Each option is left out when ``XLA_FLAGS`` sets it (the user's choice wins) or
    when this jaxlib rejects it.
    """
    platform = platform or jax.default_backend()
    if platform != "cpu":
        return {}
    fusions = CPU_LIBRARY_FUSIONS if library_fusions is None else tuple(library_fusions)
    candidates = {YNN_FUSION_OPTION: ",".join(fusions),
                  **(CPU_MEMORY_SCHEDULER if memory_optimized else {})}
    flags = os.environ.get("XLA_FLAGS", "")
    return {key: value for key, value in candidates.items()
            if key not in flags and _accepted(((key, value),))}


def for_mesh(mesh: jax.sharding.Mesh | None, *, memory_optimized: bool = False) -> dict[str, Any]:
    """``for_platform`` of the mesh's devices (of the default backend without a mesh)."""
    platform = None if mesh is None else mesh.devices.flat[0].platform
    return for_platform(platform, memory_optimized=memory_optimized)


@functools.cache
def _accepted(items: tuple[tuple[str, str], ...]) -> bool:
    # A jaxlib without the option (or with other enum names) fails the compile; probe once.
    try:
        jax.jit(jnp.negative, compiler_options=dict(items)).lower(
            jax.ShapeDtypeStruct((2,), jnp.float32)).compile()
    except Exception:  # noqa: BLE001 - any rejection means: compile without the options
        return False
    return True
