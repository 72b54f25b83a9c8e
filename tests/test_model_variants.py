"""The paper's ablation variants of TDCNet (backbone and input per branch, multi-scale fusion).

Every variant (each row of the paper's backbone, input and fusion tables) is traced forward and
backward in train mode at a tiny size, and its parameter count per scope is checked against a count
computed here from the layer shapes alone. The default options give the official count. The new
pieces (branch inputs, ToDE-Trans's FFM, "none") are checked against hand computations, and two
variants that between them use the new code paths run a compiled train step on data.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from helpers import TINY_MODEL, initial_variables

from tdcnet_jax.models import TDCNet, create_model
from tdcnet_jax.models.fusion import MultiScaleFusion, ffm
from tdcnet_jax.models.tdcnet import branch_input

IN_CHANNELS = {"depth": 1, "rgb": 3, "rgbd": 4}

# ------------------------------------------------------------------ counts from layer shapes


def conv_n(k: int, cin: int, cout: int, bias: bool = True) -> int:
    return k * k * cin * cout + (cout if bias else 0)


def dense_n(cin: int, cout: int, bias: bool = True) -> int:
    return cin * cout + (cout if bias else 0)


def norm_n(c: int) -> int:  # BatchNorm or LayerNorm: scale and bias
    return 2 * c


def resnet_n(cin: int, widths, blocks=(2, 2, 2, 2), stem: int = 64) -> int:
    """7x7 stem (no bias) + BN, then BasicBlocks: two 3x3 convs (no bias) + BN each, and a 1x1
    projection + BN where the width or the stride changes."""
    n = conv_n(7, cin, stem, bias=False) + norm_n(stem)
    c = stem
    for stage, (width, n_blocks) in enumerate(zip(widths, blocks)):
        for block in range(n_blocks):
            stride = 2 if stage > 0 and block == 0 else 1
            n += 2 * norm_n(width) + conv_n(3, c, width, False) + conv_n(3, width, width, False)
            if stride != 1 or c != width:
                n += conv_n(1, c, width, False) + norm_n(width)
            c = width
    return n


def swin_n(cin: int, embed: int, depths, heads, window: int, patch: int = 2,
           mlp_ratio: int = 4) -> int:
    """Patch embedding (p x p conv + LN); per stage after the first a patch merging (LN over 4C',
    linear 4C' -> 2C' without bias, C' the previous width); per block LN, a (2M-1)^2 x heads
    relative-position table, qkv and proj linears, LN and a two-layer MLP."""
    n = conv_n(patch, cin, embed) + norm_n(embed)
    for stage, (depth, h) in enumerate(zip(depths, heads)):
        c = embed * 2 ** stage
        if stage > 0:
            n += norm_n(2 * c) + dense_n(2 * c, c, bias=False)
        block = (norm_n(c) + (2 * window - 1) ** 2 * h + dense_n(c, 3 * c) + dense_n(c, c)
                 + norm_n(c) + dense_n(c, mlp_ratio * c) + dense_n(mlp_ratio * c, c))
        n += depth * block
    return n


def mffm_n(c: int, variant: str, reduction: int = 8) -> int:
    """Channel attention (C -> C/r -> C), spatial attention (7x7 conv, 2 -> 1), the grouped 7x7
    conv (one group of 2 inputs per output channel) and one (official) or two (paper) 1x1 convs."""
    ca = dense_n(c, c // reduction) + dense_n(c // reduction, c)
    sa = conv_n(7, 2, 1)
    gconv = 7 * 7 * 2 * c + c
    out = dense_n(c, c) * (1 if variant == "official" else 2)
    return ca + sa + gconv + out


def decoder_n(widths, features: int) -> int:
    """Four blocks (in, out): two 3x3 convs in -> in + BN, a 2x2 transposed conv in -> out + BN."""
    n = 0
    ins = [widths[3], features + widths[2], features + widths[1], features + widths[0]]
    outs = [features, features, features, features // 2]
    for c, f in zip(ins, outs):
        n += 2 * (conv_n(3, c, c) + norm_n(c)) + conv_n(2, c, f) + norm_n(f)
    return n


def head_n(c: int) -> int:
    return conv_n(3, c, c) + norm_n(c) + conv_n(3, c, 1)


def expected_counts(branches, fusion: str = "mffm", mffm_variant: str = "official", *,
                    embed_dim, depths, num_heads, window_size, decoder_features) -> dict:
    """{top-level scope: parameter count}; branches: [(scope, "cnn" | "swin", in_channels)]."""
    widths = [embed_dim * 2 ** i for i in range(4)]
    counts = {}
    for scope, backbone, cin in branches:
        counts[scope] = (resnet_n(cin, widths) if backbone == "cnn"
                         else swin_n(cin, embed_dim, depths, num_heads, window_size))
    if fusion == "mffm":  # the parameter-free fusions leave no "fusion" scope
        counts["fusion"] = sum(mffm_n(c, mffm_variant) for c in widths[1:])
    counts["decoder"] = decoder_n(widths, decoder_features)
    counts["final"] = head_n(decoder_features // 2)
    return counts


def actual_counts(params) -> dict:
    return {k: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(v)) for k, v in params.items()}


# ------------------------------------------------------------------------ the paper's rows

# (id, TDCNet options, expected branches [(scope, backbone, input channels)], fusion, variant)
VARIANTS = [
    ("ours", {}, [("resnet", "cnn", 1), ("swin", "swin", 4)], "mffm", "official"),
    ("backbone_cnn_cnn", dict(backbone_b="cnn"),
     [("resnet_a", "cnn", 1), ("resnet_b", "cnn", 4)], "mffm", "official"),
    ("backbone_swin_swin", dict(backbone_a="swin"),
     [("swin_a", "swin", 1), ("swin_b", "swin", 4)], "mffm", "official"),
    ("backbone_swin_cnn", dict(backbone_a="swin", backbone_b="cnn"),
     [("swin", "swin", 1), ("resnet", "cnn", 4)], "mffm", "official"),
    ("input_rgbd_rgbd", dict(input_a="rgbd"),
     [("resnet", "cnn", 4), ("swin", "swin", 4)], "mffm", "official"),
    ("input_depth_rgb", dict(input_b="rgb"),
     [("resnet", "cnn", 1), ("swin", "swin", 3)], "mffm", "official"),
    ("input_rgbd_rgb", dict(input_a="rgbd", input_b="rgb"),
     [("resnet", "cnn", 4), ("swin", "swin", 3)], "mffm", "official"),
    ("fusion_none", dict(fusion="none"),
     [("resnet", "cnn", 1), ("swin", "swin", 4)], "none", "official"),
    ("fusion_ffm", dict(fusion="ffm"),
     [("resnet", "cnn", 1), ("swin", "swin", 4)], "ffm", "official"),
    ("fusion_mffm_paper", dict(mffm_variant="paper"),
     [("resnet", "cnn", 1), ("swin", "swin", 4)], "mffm", "paper"),
]

B, H, W = 2, 32, 48


def _train_loss(model):
    def loss(params, batch_stats, rgb, depth, key):
        out, updates = model.apply({"params": params, "batch_stats": batch_stats}, rgb, depth,
                                   train=True, mutable=["batch_stats"], rngs={"dropout": key})
        return jnp.mean(jnp.square(out - 0.5)), (out, updates["batch_stats"])
    return loss


@pytest.mark.parametrize("options,branches,fusion,variant",
                         [v[1:] for v in VARIANTS], ids=[v[0] for v in VARIANTS])
def test_variant_traces_forward_and_backward_with_the_parameter_count_of_its_layers(
        options, branches, fusion, variant):
    model = create_model(**TINY_MODEL, **options)
    rgb = jax.ShapeDtypeStruct((B, H, W, 3), jnp.float32)
    depth = jax.ShapeDtypeStruct((B, H, W), jnp.float32)
    variables = jax.eval_shape(model.init, jax.random.PRNGKey(0), rgb, depth)
    assert actual_counts(variables["params"]) == expected_counts(branches, fusion, variant,
                                                                 **TINY_MODEL)

    # The first layer of each branch takes that branch's input channels.
    for scope, backbone, cin in branches:
        first = (variables["params"][scope]["conv1"]["kernel"] if backbone == "cnn"
                 else variables["params"][scope]["patch_embed"]["proj"]["kernel"])
        assert first.shape[2] == cin, (scope, first.shape)

    # Train-mode forward and backward, traced: shapes of the output, gradients and statistics.
    grads, (out, stats) = jax.eval_shape(
        jax.grad(_train_loss(model), has_aux=True), variables["params"],
        variables["batch_stats"], rgb, depth, jax.random.PRNGKey(0))
    assert out.shape == (B, H, W) and out.dtype == jnp.float32
    assert jax.tree.map(lambda x: (x.shape, x.dtype), grads) == jax.tree.map(
        lambda x: (x.shape, x.dtype), variables["params"])
    assert jax.tree.structure(stats) == jax.tree.structure(variables["batch_stats"])


def test_formula_and_default_model_give_the_official_parameter_count():
    full = dict(embed_dim=24, depths=(2, 2, 6, 2), num_heads=(3, 6, 12, 24), window_size=7,
                decoder_features=128)
    counts = expected_counts([("resnet", "cnn", 1), ("swin", "swin", 4)], **full)
    assert sum(counts.values()) == 6_360_086
    variables = jax.eval_shape(TDCNet().init, jax.random.PRNGKey(0),
                               jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32),
                               jax.ShapeDtypeStruct((1, 32, 32), jnp.float32))
    assert actual_counts(variables["params"]) == counts


# ---------------------------------------------------------------- the new pieces, by hand


def test_branch_inputs_select_the_channels():
    rng = np.random.default_rng(0)
    rgb = rng.uniform(size=(2, 4, 6, 3)).astype(np.float32)
    depth = rng.uniform(size=(2, 4, 6, 1)).astype(np.float32)
    np.testing.assert_array_equal(branch_input("depth", rgb, depth), depth)
    np.testing.assert_array_equal(branch_input("rgb", rgb, depth), rgb)
    rgbd = np.asarray(branch_input("rgbd", rgb, depth))
    assert rgbd.shape == (2, 4, 6, 4)
    np.testing.assert_array_equal(rgbd[..., :3], rgb)
    np.testing.assert_array_equal(rgbd[..., 3], depth[..., 0])
    with pytest.raises(ValueError, match="unknown branch input 'rgbdd'"):
        branch_input("rgbdd", rgb, depth)


def _np_ffm(f_add: np.ndarray, f_prev: np.ndarray) -> np.ndarray:
    """ToDE-Trans's FFM with loops: each output pixel times the mean of the previous scale's
    2x2 block over all its channels."""
    b, h, w, _ = f_add.shape
    out = np.empty_like(f_add, dtype=np.float64)
    for n in range(b):
        for y in range(h):
            for x in range(w):
                out[n, y, x] = f_add[n, y, x] * f_prev[n, 2 * y:2 * y + 2, 2 * x:2 * x + 2].mean()
    return out


def test_ffm_matches_a_hand_computation_and_chains_over_the_fused_scales():
    rng = np.random.default_rng(1)
    pyramid = [rng.normal(size=(2, 16 // 2 ** i, 24 // 2 ** i, 4 * 2 ** i)).astype(np.float32)
               for i in range(4)]
    np.testing.assert_allclose(ffm(pyramid[1], pyramid[0]), _np_ffm(pyramid[1], pyramid[0]),
                               rtol=1e-5, atol=1e-6)

    fused = MultiScaleFusion("ffm").apply({}, pyramid)
    expected = [pyramid[0].astype(np.float64)]
    for f in pyramid[1:]:  # F_fuse(i) = FFM(F_add(i), F_fuse(i-1))
        expected.append(_np_ffm(f, expected[-1]))
    for ours, want in zip(fused, expected, strict=True):
        np.testing.assert_allclose(ours, want, rtol=1e-4, atol=1e-6)

    none = MultiScaleFusion("none").apply({}, pyramid)
    for ours, f in zip(none, pyramid, strict=True):
        np.testing.assert_array_equal(ours, f)
    with pytest.raises(ValueError, match="twice the size"):
        ffm(pyramid[1], pyramid[2])


def test_bad_options_are_rejected_with_the_option_named():
    rgb, depth = jnp.zeros((1, 16, 16, 3)), jnp.zeros((1, 16, 16))
    cases = [(dict(backbone_a="vit"), "TDCNet.backbone_a = 'vit'"),
             (dict(input_b="depthh"), "TDCNet.input_b = 'depthh'"),
             (dict(fusion="sum"), "TDCNet.fusion = 'sum'"),
             (dict(mffm_variant="both"), "TDCNet.mffm_variant = 'both'"),
             (dict(fusion="ffm", mffm_variant="paper"), "applies only to fusion='mffm'")]
    for options, message in cases:
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            jax.eval_shape(create_model(**TINY_MODEL, **options).init, jax.random.PRNGKey(0), rgb,
                           depth)
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            create_model(dict(TINY_MODEL, **options))
    assert create_model(dict(backbone_a="swin", backbone_b="cnn")).backbone_a == "swin"


# ------------------------------------------------------------- compiled runs on real data


# Two variants that between them run the new code paths on data: the Swin branch on depth, the
# CNN branch on RGB-D and on RGB, both scope schemes ("resnet"/"swin" and "resnet_a"/"resnet_b")
# and both parameter-free fusions. Their fusion and decoder see the same shapes as with the MFFM,
# whose compiled forward and backward the parity tests run; every row is traced above. (A compiled
# train step costs 10-50 s of XLA:CPU compile time per variant, so not every row runs here.)
NUMERIC = [
    dict(backbone_a="swin", backbone_b="cnn", fusion="ffm"),  # Swin on depth, CNN on RGB-D
    dict(backbone_b="cnn", input_a="rgbd", input_b="rgb", fusion="none"),
]


@pytest.mark.parametrize("options", NUMERIC, ids=["swin_depth+cnn_rgbd+ffm",
                                                  "cnn_rgbd+cnn_rgb+none"])
def test_variant_trains_one_step_compiled(options):
    model = create_model(**TINY_MODEL, **options)
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    rgb = jax.random.uniform(k1, (B, 32, 32, 3))
    depth = 0.3 + jax.random.uniform(k2, (B, 32, 32))
    variables = initial_variables(jax.eval_shape(model.init, jax.random.PRNGKey(0), rgb, depth),
                                  seed=3)
    grad_fn = jax.value_and_grad(_train_loss(model), has_aux=True)
    args = (variables["params"], variables["batch_stats"], rgb, depth, jax.random.PRNGKey(4))
    # Optimisation level 0 halves XLA:CPU's compile time here; the computation is the same.
    compiled = jax.jit(grad_fn).lower(*args).compile(
        compiler_options={"xla_backend_optimization_level": 0})
    (loss, (out, stats)), grads = compiled(*args)

    assert out.shape == (B, 32, 32) and bool(jnp.all(jnp.isfinite(out))) and bool(
        jnp.all(out >= 0))
    assert np.isfinite(float(loss))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    # Both branches reach the output: the first layer of each gets a gradient.
    for scope, sub in grads.items():
        if scope in ("decoder", "final"):
            continue
        first = sub["conv1"]["kernel"] if "conv1" in sub else sub["patch_embed"]["proj"]["kernel"]
        assert float(jnp.abs(first).max()) > 0, scope
    # Train mode moved every BatchNorm's running mean away from its initial 0.
    for path, mean in traverse_util.flatten_dict(stats).items():
        if path[-1] == "mean":
            assert float(jnp.abs(mean).max()) > 0, path

