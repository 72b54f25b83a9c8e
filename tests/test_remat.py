"""Per-block rematerialisation (``TDCNet.remat``): same loss and gradients, really rematerialised.

A tiny TDCNet (32 x 32, batch 2) with stochastic depth on, so that the drop-path draws inside
rematerialised Swin blocks are checked to be the ones of the plain model.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from helpers import TINY_MODEL, initial_variables, make_batch

from configs.default import get_config
from tdcnet_jax.models import create_model
from tdcnet_jax.training import steps

# TINY_MODEL with one block per ResNet stage and stochastic depth on.
MODEL_KW = dict(TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1), drop_path_rate=0.3)


def _loss_and_grads(model, variables, batch):
    def loss(params):
        return steps.loss_fn(params, variables["batch_stats"], batch, 0.1,
                                 jax.random.PRNGKey(3), apply_fn=model.apply,
                                 loss_config=get_config().loss)

    grad_fn = jax.value_and_grad(loss, has_aux=True)
    (value, (_, stats)), grads = jax.jit(grad_fn)(variables["params"])
    return float(value), grads, stats, grad_fn


@pytest.mark.slow
def test_remat_gives_the_same_loss_and_gradients():
    batch = {k: jnp.asarray(v) for k, v in make_batch(seed=5, b=2).items()}
    plain = create_model(**MODEL_KW)
    sample = (jax.random.PRNGKey(0), batch["rgb"][:1], batch["depth"][:1])
    variables = initial_variables(jax.eval_shape(plain.init, *sample), seed=0)
    loss0, grads0, stats0, _ = _loss_and_grads(plain, variables, batch)
    # Every block recomputed in the backward pass: the strongest policy.
    model = create_model(**MODEL_KW, remat="nothing_saveable")
    # Same parameter tree: remat changes how, not what, the network computes.
    assert (jax.tree.structure(jax.eval_shape(model.init, *sample))
            == jax.tree.structure(variables))
    loss, grads, stats, grad_fn = _loss_and_grads(model, variables, batch)
    # 4 BasicBlocks, 4 Swin blocks, 3 MFFMs and 4 decoder blocks, each recomputed once.
    assert str(jax.make_jaxpr(grad_fn)(variables["params"])).count("remat2[") == 15
    assert abs(loss - loss0) <= 1e-5 * abs(loss0)
    flat, flat0 = traverse_util.flatten_dict(grads), traverse_util.flatten_dict(grads0)
    assert flat.keys() == flat0.keys()
    for path, g0 in flat0.items():
        err = float(jnp.linalg.norm(flat[path] - g0)) / max(float(jnp.linalg.norm(g0)), 1e-12)
        assert err <= 1e-5 or float(jnp.abs(flat[path] - g0).max()) < 1e-9, (path, err)
    for new, old in zip(jax.tree.leaves(stats), jax.tree.leaves(stats0), strict=True):
        np.testing.assert_allclose(new, old, rtol=1e-6, atol=1e-7)


def test_remat_option_is_checked_and_configurable():
    with pytest.raises(ValueError, match="TDCNet.remat = 'sometimes'"):
        create_model(get_config().model, remat="sometimes")
    assert create_model(get_config().model).remat == "none"
    assert create_model(get_config().model, remat="nothing_saveable").remat == "nothing_saveable"


def _train_step_temp_bytes(remat: str, memory_optimized: bool) -> int:
    from tdcnet_jax.runtime import compiler_options
    from tdcnet_jax.training import schedules

    config = get_config()
    model = create_model(**MODEL_KW, remat=remat)
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch=10)
    state = jax.eval_shape(lambda: steps.create_train_state(
        model, tx, jax.random.PRNGKey(0), (64, 64), lr_fn=lr_fn))
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype)
             for k, v in make_batch(seed=5, b=4, h=64, w=64).items()}
    options = compiler_options.for_platform("cpu", memory_optimized=memory_optimized)
    step = steps.make_train_step(config.loss, xla_options=options)
    compiled = step.jitted.lower(state, batch, np.float32(0.1)).compile()
    return compiled.memory_analysis().temp_size_in_bytes


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's scheduler option")
def test_remat_shrinks_the_train_step_with_the_memory_optimized_schedule():
    # XLA's buffer assignment, not a measurement: with the scheduler train_lib picks on CPU each
    # recomputation waits for its block's backward pass, so fewer activations are alive at once
    # (XLA's default scheduler hoists all of them to the start of the backward pass).
    plain = _train_step_temp_bytes("none", memory_optimized=True)
    rematted = _train_step_temp_bytes("nothing_saveable", memory_optimized=True)
    assert rematted < 0.8 * plain, (rematted, plain)
