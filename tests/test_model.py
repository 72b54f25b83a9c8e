"""Model properties on tiny configurations: building-block formulations, BatchNorm semantics,
stochastic depth, padding of odd sizes, the paper's MFFM formula and input validation."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL

from tdcnet_jax.models import MFFM, SwinBranch, create_model
from tdcnet_jax.models.layers import BatchNorm, ConvTranspose2x2, PairedGroupConv


def _inputs(key, b=2, h=32, w=48):
    k1, k2 = jax.random.split(key)
    rgb = jax.random.uniform(k1, (b, h, w, 3))
    depth = 0.3 + 1.2 * jax.random.uniform(k2, (b, h, w))
    return rgb, depth


def test_paired_group_conv_equals_grouped_convolution_of_the_channel_shuffle():
    key = jax.random.PRNGKey(0)
    a, b = jax.random.normal(key, (2, 2, 9, 11, 6))
    module = PairedGroupConv(7)
    variables = module.init(key, a, b)

    def official(params, a, b):
        # The official form: interleave [a_0, b_0, a_1, b_1, ...], reflect-pad, grouped conv.
        shuffled = jnp.stack([a, b], axis=-1).reshape(*a.shape[:-1], 12)
        padded = jnp.pad(shuffled, ((0, 0), (3, 3), (3, 3), (0, 0)), mode="reflect")
        return jax.lax.conv_general_dilated(padded, params["kernel"], (1, 1), "VALID",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                            feature_group_count=6) + params["bias"]

    def ours(params, a, b):
        return module.apply({"params": params}, a, b)

    params = variables["params"]  # kernel (7, 7, 2, C) = flax's grouped layout
    np.testing.assert_allclose(ours(params, a, b), official(params, a, b), rtol=1e-5, atol=1e-5)
    # The hand-written backward pass against autodiff of the grouped convolution.
    weights = jax.random.normal(jax.random.PRNGKey(9), (2, 9, 11, 6))
    grads = [jax.grad(lambda p, a, b, f=f: jnp.sum(f(p, a, b) * weights), argnums=(0, 1, 2))(
        params, a, b) for f in (ours, official)]
    for g_ours, g_ref in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1]), strict=True):
        np.testing.assert_allclose(g_ours, g_ref, rtol=1e-4, atol=1e-4)


def test_conv_transpose_2x2_equals_flax_conv_transpose():
    key = jax.random.PRNGKey(1)
    x = jax.random.normal(key, (2, 5, 7, 6))
    ours = ConvTranspose2x2(4)
    variables = ours.init(key, x)
    flax_ct = nn.ConvTranspose(4, (2, 2), strides=(2, 2), padding="VALID")
    np.testing.assert_allclose(ours.apply(variables, x), flax_ct.apply(variables, x),
                               rtol=1e-5, atol=1e-5)
    # And the scatter it stands for, by hand: every input pixel becomes a 2x2 block.
    k = np.asarray(variables["params"]["kernel"])[::-1, ::-1]
    y = np.asarray(ours.apply(variables, x))
    np.testing.assert_allclose(y[0, 2 * 3 + 1, 2 * 4 + 0],
                               np.asarray(x)[0, 3, 4] @ k[1, 0] + variables["params"]["bias"],
                               rtol=1e-5, atol=1e-5)
    # Its hand-written gradient rule against autodiff of flax's transposed convolution.
    weights = jax.random.normal(jax.random.PRNGKey(2), (2, 10, 14, 4))

    def loss(module, params, x):
        return jnp.sum(jnp.tanh(module.apply({"params": params}, x)) * weights)

    for argnum in (0, 1):
        ours_grad = jax.grad(lambda p, x: loss(ours, p, x), argnum)(variables["params"], x)
        flax_grad = jax.grad(lambda p, x: loss(flax_ct, p, x), argnum)(variables["params"], x)
        for a, b in zip(jax.tree.leaves(ours_grad), jax.tree.leaves(flax_grad), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_batchnorm_follows_pytorch_running_statistics():
    x = jax.random.normal(jax.random.PRNGKey(2), (3, 4, 5, 2)) * 2.0 + 1.0
    bn = BatchNorm(momentum=0.1, epsilon=1e-5)
    variables = bn.init(jax.random.PRNGKey(0), x, train=True)
    y, updates = bn.apply(variables, x, train=True, mutable=["batch_stats"])
    xn = np.asarray(x, np.float64).reshape(-1, 2)
    mean, var_b, var_u = xn.mean(0), xn.var(0), xn.var(0, ddof=1)
    np.testing.assert_allclose(updates["batch_stats"]["mean"], 0.9 * 0 + 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(updates["batch_stats"]["var"], 0.9 * 1 + 0.1 * var_u, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(y).reshape(-1, 2), (xn - mean) / np.sqrt(var_b + 1e-5),
                               rtol=1e-4, atol=1e-5)
    # Eval mode uses the running statistics.
    stats = {"mean": jnp.array([0.5, -1.0]), "var": jnp.array([4.0, 0.25])}
    y_eval = bn.apply({"params": variables["params"], "batch_stats": stats}, x, train=False)
    np.testing.assert_allclose(np.asarray(y_eval).reshape(-1, 2),
                               (xn - [0.5, -1.0]) / np.sqrt(np.array([4.0, 0.25]) + 1e-5),
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("train", [True, False])
def test_batchnorm_input_bias_is_the_same_function_with_a_zero_train_gradient(train):
    x = jax.random.normal(jax.random.PRNGKey(3), (2, 3, 3, 4))
    b = jnp.array([0.3, -2.0, 1.0, 5.0])
    bn = BatchNorm()
    variables = bn.init(jax.random.PRNGKey(0), x, train=True)
    variables = {"params": variables["params"],
                 "batch_stats": {"mean": jnp.arange(4.0), "var": jnp.full(4, 2.0)}}

    def run(b, folded):
        inp, bias = (x, b) if folded else (x + b, None)
        y, upd = bn.apply(variables, inp, train, bias, mutable=["batch_stats"])
        return y, upd

    y_fold, up_fold = run(b, True)
    y_add, up_add = run(b, False)
    np.testing.assert_allclose(y_fold, y_add, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(up_fold["batch_stats"]["mean"], up_add["batch_stats"]["mean"],
                               rtol=1e-5, atol=1e-7)
    grad = jax.grad(lambda b: jnp.sum(run(b, True)[0] * jnp.arange(1.0, 5.0)))(b)
    if train:
        assert np.all(np.asarray(grad) == 0.0)
    else:
        assert np.all(np.abs(np.asarray(grad)) > 0)


def test_drop_path_zero_is_deterministic_and_positive_rate_uses_the_rng():
    # Stochastic depth lives in the Swin blocks; one stage of two blocks keeps this cheap.
    x = jax.random.normal(jax.random.PRNGKey(4), (4, 8, 8, 8))
    outputs = {}
    for rate in (0.0, 0.5):
        branch = SwinBranch(8, depths=(2,), num_heads=(2,), window_size=4, drop_path_rate=rate)
        variables = branch.init(jax.random.PRNGKey(0), x, train=False)
        fwd = jax.jit(lambda key, b=branch, v=variables: b.apply(v, x, train=True,
                                                                   rngs={"dropout": key})[0])
        outputs[rate] = [np.asarray(fwd(jax.random.PRNGKey(s))) for s in (1, 2, 3, 1)]
        eval_out = branch.apply(variables, x, train=False)[0]
        if rate == 0.0:
            np.testing.assert_allclose(outputs[rate][0], eval_out, rtol=1e-5, atol=1e-5)
    assert all(np.array_equal(outputs[0.0][0], o) for o in outputs[0.0][1:])
    o = outputs[0.5]
    np.testing.assert_array_equal(o[0], o[3])  # same rng, same draw
    assert not np.allclose(o[0], o[1], atol=1e-6) or not np.allclose(o[0], o[2], atol=1e-6)


def test_odd_size_equals_the_crop_of_the_explicitly_padded_input():
    rgb, depth = _inputs(jax.random.PRNGKey(5), b=1, h=100, w=150)
    model = create_model(**TINY_MODEL)
    variables = jax.jit(model.init)(jax.random.PRNGKey(0), rgb, depth)
    apply = jax.jit(model.apply)
    out = apply(variables, rgb, depth)
    assert out.shape == (1, 100, 150)
    rgb_p = jnp.pad(rgb, ((0, 0), (0, 12), (0, 10), (0, 0)), mode="edge")
    depth_p = jnp.pad(depth, ((0, 0), (0, 12), (0, 10)), mode="edge")
    padded_out = apply(variables, rgb_p, depth_p)
    assert padded_out.shape == (1, 112, 160)
    np.testing.assert_allclose(out, padded_out[:, :100, :150], rtol=1e-5, atol=1e-6)


def test_initialization_follows_the_official_model():
    model = create_model(**TINY_MODEL)
    params = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)),
                                 jnp.zeros((1, 32, 32)))["params"]
    # (leaf, expected std or uniform bound): every Conv2d N(0, 2/(k*k*out)) (TDCNet.__init__),
    # conv biases and ConvTranspose2d U(+-1/sqrt(fan_in)) (PyTorch), Swin linears N(0, 0.02^2).
    normal = {
        ("decoder", "up2", "conv1", "kernel"): np.sqrt(2 / (9 * (16 + 32))),
        ("resnet", "conv1", "kernel"): np.sqrt(2 / (49 * 64)),
        ("fusion", "MFFM1", "pa", "kernel"): np.sqrt(2 / (49 * 16)),
        ("fusion", "MFFM3", "conv", "kernel"): np.sqrt(2 / 64),
        ("swin", "layers_2_blocks_0", "fc1", "kernel"): 0.02,
    }
    uniform = {
        ("decoder", "up2", "conv1", "bias"): 1 / np.sqrt(9 * (16 + 32)),
        ("decoder", "up4", "up", "kernel"): 1 / np.sqrt(4 * 8),
        ("fusion", "MFFM1", "pa", "bias"): 1 / np.sqrt(98),
    }
    flat = {tuple(p.key for p in path): v for path, v in
            jax.tree_util.tree_flatten_with_path(params)[0]}
    for key, std in normal.items():
        assert abs(np.std(flat[key]) / std - 1) < 0.15, key
    for key, bound in uniform.items():
        values = np.asarray(flat[key])
        assert values.max() <= bound and values.min() >= -bound, key
        assert values.max() > 0.5 * bound and values.min() < -0.5 * bound, key
    assert np.all(np.asarray(params["swin"]["layers_0_blocks_0"]["fc1"]["bias"]) == 0)


def test_input_shapes_are_checked():
    model = create_model(**TINY_MODEL)
    rgb, depth = _inputs(jax.random.PRNGKey(6))
    with pytest.raises(ValueError, match=r"depth must be \(B, H, W\)"):
        model.init(jax.random.PRNGKey(0), rgb, depth[:, :16])
    with pytest.raises(ValueError, match=r"rgb must be \(B, H, W, 3\)"):
        model.init(jax.random.PRNGKey(0), rgb[..., :2], depth)


def _np_reflect_conv(inputs, kernel, bias):
    """Direct loops: inputs list of (H, W) planes, kernel (k, k, len(inputs)) -> (H, W)."""
    k = kernel.shape[0]
    p = k // 2
    h, w = inputs[0].shape
    out = np.full((h, w), bias, np.float64)
    for t, plane in enumerate(inputs):
        padded = np.pad(plane, p, mode="reflect")
        for y in range(h):
            for x in range(w):
                out[y, x] += np.sum(padded[y:y + k, x:x + k] * kernel[:, :, t])
    return out


def test_paper_mffm_matches_a_hand_computation():
    rng = np.random.default_rng(0)
    c, h, w = 8, 4, 5
    f_add = rng.normal(size=(1, h, w, c)).astype(np.float32)
    f_prev = rng.normal(size=(1, 2 * h, 2 * w, c // 2)).astype(np.float32)
    module = MFFM(variant="paper")
    variables = module.init(jax.random.PRNGKey(0), f_add, f_prev)
    params = jax.tree.map(lambda x: rng.normal(size=x.shape).astype(np.float32) * 0.3,
                          variables["params"])
    ours = np.asarray(module.apply({"params": params}, f_add, f_prev))[0]

    p = {k: jax.tree.map(lambda a: np.asarray(a, np.float64), v) for k, v in params.items()}
    prev = f_prev[0].astype(np.float64)
    pooled = prev.reshape(h, 2, w, 2, c // 2).mean(axis=(1, 3))
    pooled = np.concatenate([pooled, pooled], -1)  # CR: channel tile
    x = f_add[0].astype(np.float64) + pooled  # X = F_High + CR(AAP(F_Low))
    ca = np.maximum(x.mean((0, 1)) @ p["ca"]["fc1"]["kernel"] + p["ca"]["fc1"]["bias"], 0)
    ca = ca @ p["ca"]["fc2"]["kernel"] + p["ca"]["fc2"]["bias"]  # (C,)
    sa = _np_reflect_conv([x.max(-1), x.mean(-1)], p["sa"]["conv"]["kernel"][..., 0],
                          p["sa"]["conv"]["bias"][0])  # [GMP, GAP] order, as the paper
    att = sa[..., None] + ca
    gk, gb = p["pa"]["kernel"], p["pa"]["bias"]
    weight = np.stack([_np_reflect_conv([att[..., i], x[..., i]], gk[..., i], gb[i])
                       for i in range(c)], -1)
    weight = 1 / (1 + np.exp(-weight))  # one sigmoid
    expected = ((weight * f_add[0]) @ p["conv_a"]["kernel"] + p["conv_a"]["bias"]
                + ((1 - weight) * pooled) @ p["conv_b"]["kernel"] + p["conv_b"]["bias"])
    np.testing.assert_allclose(ours, expected, rtol=1e-4, atol=1e-4)
