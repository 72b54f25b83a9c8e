"""The CPU compiler options: convolutions out of YNNPACK, same numbers, user flags respected."""

import re

import jax
import jax.numpy as jnp
import numpy as np

from configs.default import get_config
from tdcnet_jax.models.layers import conv2d
from tdcnet_jax.runtime import compiler_options
from tdcnet_jax.training import steps


def library_fused_ops(fn, *args, options=None) -> set[str]:
    """HLO opcodes inside the YNNPACK fusions of ``fn`` compiled with ``options``."""
    text = jax.jit(fn, compiler_options=options).lower(*args).compile().as_text()
    ops = set()
    for called in re.findall(r"%ynn_fusion[.\d]* = [^\n]*calls=(%[\w.\-]+)", text):
        body = re.search(re.escape(called) + r" [^\n]*\{\n(.*?)\n\}", text, re.S).group(1)
        ops |= set(re.findall(r"= \w+\[[^\]]*\]\S* (\w+)\(", body))
    return ops


def conv_then_dense(x, kernel, dense):
    y = conv2d(x, kernel, 1, 1)
    return jnp.sum(jnp.tanh(y @ dense) ** 2)


def _inputs(channels=32):  # XLA gives YNNPACK convolutions of >= 32 channels, not narrower ones
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    return (jax.random.normal(keys[0], (2, 12, 16, channels)),
            jax.random.normal(keys[1], (3, 3, channels, channels)) * 0.1,
            jax.random.normal(keys[2], (channels, channels)) * 0.2)


def test_cpu_options_take_convolutions_out_of_ynnpack_and_keep_dots_there():
    args = _inputs()
    grad = jax.grad(conv_then_dense, argnums=(0, 1, 2))
    options = compiler_options.for_platform("cpu")
    assert options == {compiler_options.YNN_FUSION_OPTION:
                       "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"}
    assert "convolution" in library_fused_ops(grad, *args)  # XLA's default, worked around here
    ours = library_fused_ops(grad, *args, options=options)
    assert "convolution" not in ours and "dot" in ours
    # Same function: values and all three gradients.
    for a, b in zip(jax.jit(grad, compiler_options=options)(*args), jax.jit(grad)(*args),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))


def test_options_yield_to_xla_flags_other_platforms_and_unknown_values(monkeypatch):
    assert compiler_options.for_platform("gpu") == {}
    assert compiler_options.for_platform("tpu") == {}
    # An empty tuple is a real choice: no YNNPACK fusion at all.
    none = compiler_options.for_platform("cpu", library_fusions=())
    assert none == {compiler_options.YNN_FUSION_OPTION: ""}
    assert not library_fused_ops(conv_then_dense, *_inputs(), options=none)
    # A value this jaxlib rejects is dropped (the compile would fail), not passed on.
    assert compiler_options.for_platform(
        "cpu", library_fusions=("LIBRARY_FUSION_TYPE_NO_SUCH_THING",)) == {}
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=+eltwise")
    assert compiler_options.for_platform("cpu") == {}
    # Each option yields on its own: the scheduler stays when only the fusions are set.
    assert (compiler_options.for_platform("cpu", memory_optimized=True)
            == compiler_options.CPU_MEMORY_SCHEDULER)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_DEFAULT")
    assert (compiler_options.for_platform("cpu", memory_optimized=True)
            == {compiler_options.YNN_FUSION_OPTION: ",".join(compiler_options.CPU_LIBRARY_FUSIONS)})


def test_the_jitted_steps_compile_with_the_options(monkeypatch):
    from tdcnet_jax import inference
    from tdcnet_jax.models import create_model

    seen = []
    real_jit = jax.jit

    def recording_jit(fn, **kwargs):
        seen.append(kwargs.get("compiler_options"))
        return real_jit(fn, **kwargs)

    monkeypatch.setattr(steps.jax, "jit", recording_jit)
    cfg = get_config()
    steps.make_train_step(cfg.loss)  # the memory-optimized scheduler by default
    steps.make_train_step(cfg.loss, memory_optimized_schedule=False)
    # The eval forward, for a model no other test builds (its jitted function is cached).
    inference.make_forward_fn(create_model(decoder_features=40))
    steps.make_train_step(cfg.loss, xla_options={})
    plain = compiler_options.for_platform("cpu")
    smaller = compiler_options.for_platform("cpu", memory_optimized=True)
    assert smaller == {**plain, **compiler_options.CPU_MEMORY_SCHEDULER}
    assert seen == [smaller, plain, plain, {}]


def test_train_schedule_follows_the_config():
    config = get_config()
    assert config.cpu_train_schedule == "auto"
    assert steps.memory_optimized_schedule(config)  # "auto": the memory-optimized one
    config.model.remat = "nothing_saveable"
    assert steps.memory_optimized_schedule(config)
    config.cpu_train_schedule = "default"
    assert not steps.memory_optimized_schedule(config)
    config.model.remat = "none"
    assert not steps.memory_optimized_schedule(config)
    config.cpu_train_schedule = "memory_optimized"
    assert steps.memory_optimized_schedule(config)
