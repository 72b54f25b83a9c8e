"""bf16 mixed-precision training (``config.model.dtype = "bfloat16"``): the policy on a tiny
model (traced, not compiled), and the numerics of the full model's train-mode loss and gradients
against the float32 parity fixture.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from helpers import TINY_MODEL, make_batch

from configs.default import get_config
from tdcnet_jax.models import create_model
from tdcnet_jax.training import schedules, steps


def _float_dtypes(tree) -> set[str]:
    return {jnp.dtype(x.dtype).name for x in jax.tree.leaves(tree)
            if jnp.issubdtype(x.dtype, jnp.floating)}


def test_bf16_policy_keeps_params_statistics_and_optimizer_in_float32():
    config = get_config()
    model = create_model(config.model, **TINY_MODEL, drop_path_rate=0.0, dtype="bfloat16")
    assert model.dtype == jnp.bfloat16
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch=10)
    batch = {k: jnp.asarray(v) for k, v in make_batch(seed=1, b=2).items()}
    state = jax.eval_shape(lambda: steps.create_train_state(
        model, tx, jax.random.PRNGKey(0), (32, 32), lr_fn=lr_fn))
    step = steps.make_train_step(config.loss)
    beta = np.float32(0.1)
    lowered = step.jitted.lower(state, batch, beta)
    new_state, out = lowered.out_info
    for name in ("params", "batch_stats", "opt_state"):
        assert _float_dtypes(getattr(state, name)) == {"float32"}, name
        assert _float_dtypes(getattr(new_state, name)) == {"float32"}, name
    assert _float_dtypes(out) == {"float32"}
    # ... while the network really computes in bf16: its convolutions and matmuls.
    hlo = lowered.as_text()
    assert "stablehlo.convolution" in hlo and "xbf16>" in hlo
    conv_lines = [line for line in hlo.splitlines() if "stablehlo.convolution" in line]
    assert sum("bf16" in line for line in conv_lines) > len(conv_lines) // 2


def test_state_in_bf16_is_refused():
    model = create_model(**TINY_MODEL, drop_path_rate=0.0)
    variables = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)),
                               jnp.zeros((1, 32, 32)))
    variables = jax.tree.map(lambda x: jnp.zeros(x.shape, jnp.float32), variables)
    tx, _ = schedules.create_optimizer(get_config().optim, steps_per_epoch=10)
    steps.train_state_from_variables(model, tx, variables, jax.random.PRNGKey(0))
    stats = traverse_util.flatten_dict(variables["batch_stats"])
    first = next(iter(stats))
    stats[first] = stats[first].astype(jnp.bfloat16)
    variables["batch_stats"] = traverse_util.unflatten_dict(stats)
    with pytest.raises(ValueError, match=r"is bfloat16; parameters and BatchNorm statistics "
                                         r"must be float32"):
        steps.train_state_from_variables(model, tx, variables, jax.random.PRNGKey(0))


@pytest.mark.default_xla
def test_bf16_train_step_loss_and_gradients_close_to_float32_fixture(ref_cases_dir):
    """The fixture's loss (masked L2, the depth term of ``steps.loss_fn`` with beta 0) and
    its float32 gradients, made by the official code; our float32 model matches them to 1e-4
    (test_model_parity)."""
    from tdcnet_jax.checkpoints.convert import _to_flax_layout, from_torch_state_dict, torch_name

    root = ref_cases_dir / "seed1_96x128_b2"
    variables = from_torch_state_dict(dict(np.load(root / "state_dict.npz")))
    inputs, ref = np.load(root / "inputs.npz"), np.load(root / "train_step.npz")
    b, h, w = ref["gt"].shape
    k = np.array([[0.95 * w, 0, w / 2], [0, 1.27 * h, h / 2], [0, 0, 1]], np.float32)
    batch = dict(rgb=inputs["rgb"].transpose(0, 2, 3, 1), depth=inputs["depth"],
                 depth_gt=ref["gt"], loss_mask=ref["loss_mask"],
                 loss_mask_dilated=ref["loss_mask"], intrinsics=np.tile(k, (b, 1, 1)))
    model = create_model(drop_path_rate=0.0, dtype="bfloat16")

    def loss(params):
        return steps.loss_fn(params, variables["batch_stats"], batch, 0.0,
                                 jax.random.PRNGKey(0), apply_fn=model.apply,
                                 loss_config=get_config().loss)

    (value, (_, new_stats)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(
        variables["params"])
    assert _float_dtypes(grads) == {"float32"} and _float_dtypes(new_stats) == {"float32"}
    want_loss = float(ref["loss"])
    assert float(value) != want_loss  # bf16 really ran
    assert abs(float(value) - want_loss) <= 2e-2 * want_loss
    diff = norm = 0.0
    for path, g in traverse_util.flatten_dict(grads).items():
        want = _to_flax_layout(path, ref[f"grad/{torch_name(path)}"], g.shape).astype(np.float64)
        diff += float(np.sum((np.asarray(g, np.float64) - want) ** 2))
        norm += float(np.sum(want ** 2))
    fro = (diff / norm) ** 0.5
    print(f"bf16 vs float32 fixture: loss {abs(float(value) - want_loss) / want_loss:.2e} "
          f"relative, gradients {fro:.2e} (Frobenius, relative, all parameters)")
    # The bound. The float32 depth conv of the head (models/decoder.py, DepthHead)
    # is what brings it within: with that conv in bf16 its bias gradient, summed over every
    # pixel in bf16, alone exceeds the bound.
    assert fro < 5e-2
