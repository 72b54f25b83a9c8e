"""The Transformer branch: a Swin Transformer over the 4-channel RGB-D image (paper,
"CNN-Transformer Parallel Dual-Branch"; official ``models/swin_transformer.py``).

Patch embedding (2x2 patches, LayerNorm), then four stages of (shifted-)window attention blocks;
stages 2-4 start with a patch merging (2x2 neighbourhood concat, LayerNorm, linear 4C -> 2C), so
stage i runs at 1 / 2^(i+1) of the input with width C * 2^i, aligned with the CNN branch.

Details that the published weights depend on, kept from the official code:
- the MLP activation is ReLU (not GELU); LayerNorm eps is 1e-5;
- every block pads its (normalized) feature map with zeros on the bottom/right up to a multiple of
  the window size, *after* norm1, and the padded tokens are not masked out of the attention; the
  shifted-window mask only separates the cyclic-shift regions of the padded map;
- the shift is applied even when a stage is smaller than one window.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from tdcnet_jax.models.layers import (
    DropPath,
    Dtype,
    conv_kernel_init,
    linear_kernel_init,
    uniform_init,
)
from tdcnet_jax.models.remat import remat_block

LN_EPS = 1e-5
MASK_VALUE = -100.0  # the official value for attention across shifted regions


def layer_norm(dtype: Dtype, name: str) -> nn.LayerNorm:
    # Two-pass variance: the one-pass E[x^2] - E[x]^2 loses digits against PyTorch.
    return nn.LayerNorm(epsilon=LN_EPS, dtype=dtype, use_fast_variance=False, name=name)


def linear(features: int, dtype: Dtype, name: str, use_bias: bool = True) -> nn.Dense:
    """nn.Linear as timm's Swin initializes it: N(0, 0.02^2) weights, zero bias."""
    return nn.Dense(features, use_bias=use_bias, dtype=dtype, kernel_init=linear_kernel_init,
                    name=name)


def relative_position_index(window_size: int) -> np.ndarray:
    """(N, N) index into the (2M-1)^2 bias table for every pair of tokens of an M x M window."""
    coords = np.stack(np.meshgrid(np.arange(window_size), np.arange(window_size), indexing="ij"))
    coords = coords.reshape(2, -1)
    rel = (coords[:, :, None] - coords[:, None, :]).transpose(1, 2, 0) + (window_size - 1)
    return rel[..., 0] * (2 * window_size - 1) + rel[..., 1]


def window_partition(x: jax.Array, window_size: int) -> jax.Array:
    """(B, Hp, Wp, C) -> (B, Hp/M, Wp/M, M*M, C), windows in row-major order."""
    b, h, w, c = x.shape
    m = window_size
    x = x.reshape(b, h // m, m, w // m, m, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // m, w // m, m * m, c)


def window_reverse(windows: jax.Array, window_size: int) -> jax.Array:
    """Inverse of ``window_partition``: (B, nH, nW, M*M, C) -> (B, nH*M, nW*M, C)."""
    b, nh, nw, _, c = windows.shape
    m = window_size
    x = windows.reshape(b, nh, nw, m, m, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, nh * m, nw * m, c)


def shifted_window_mask(hp: int, wp: int, window_size: int, shift: int) -> np.ndarray:
    """(nH, nW, N, N) additive mask (0 or -100) for attention across cyclic-shift regions.

    Regions are the official ones: rows [0, Hp-M), [Hp-M, Hp-s), [Hp-s, Hp) times the same for
    columns, labelled on the padded (Hp, Wp) map.
    """
    img = np.zeros((hp, wp), np.int32)
    m, s = window_size, shift
    bounds_h = [(0, hp - m), (hp - m, hp - s), (hp - s, hp)]
    bounds_w = [(0, wp - m), (wp - m, wp - s), (wp - s, wp)]
    label = 0
    for h0, h1 in bounds_h:
        for w0, w1 in bounds_w:
            img[max(h0, 0):max(h1, 0), max(w0, 0):max(w1, 0)] = label
            label += 1
    windows = img.reshape(hp // m, m, wp // m, m).transpose(0, 2, 1, 3).reshape(hp // m, wp // m,
                                                                                 m * m)
    diff = windows[..., None, :] - windows[..., :, None]
    return np.where(diff != 0, MASK_VALUE, 0.0).astype(np.float32)


@jax.custom_jvp
def softmax(logits: jax.Array) -> jax.Array:
    """Softmax over the last axis whose derivative needs only its output.

    The same values as ``jax.nn.softmax``; autodiff of that (without the ``jax_softmax_custom_jvp``
    flag) keeps both ``exp(x - max)`` and the result for the backward pass, two attention-sized
    arrays per block, where this rule keeps the result alone.
    """
    unnormalized = jnp.exp(logits - jax.lax.stop_gradient(logits.max(-1, keepdims=True)))
    return unnormalized / unnormalized.sum(-1, keepdims=True)


@softmax.defjvp
def _softmax_jvp(primals, tangents):
    (logits,), (logits_dot,) = primals, tangents
    y = softmax(logits)
    return y, y * (logits_dot - jnp.sum(y * logits_dot, -1, keepdims=True))


class WindowAttention(nn.Module):
    """Multi-head self-attention inside each window, with a learned relative position bias.

    x: (B, nH, nW, N, C) windows of N = M*M tokens; mask: None or (nH, nW, N, N) additive.
    """

    num_heads: int
    window_size: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: np.ndarray | None) -> jax.Array:
        c = x.shape[-1]
        heads = self.num_heads
        head_dim = c // heads
        m = self.window_size
        n = m * m
        table = self.param("relative_position_bias_table", linear_kernel_init,
                           ((2 * m - 1) ** 2, heads))
        qkv = linear(3 * c, self.dtype, "qkv")(x)
        qkv = qkv.reshape(*x.shape[:-1], 3, heads, head_dim)
        # (3, B, nH, nW, heads, N, d): with the heads beside the windows the two products have
        # all batch dimensions leading, and XLA:CPU runs the forward's product-softmax-product as
        # one fused kernel instead of transposing the logits.
        q, k, v = jnp.moveaxis(qkv, (-3, -2), (0, -3))
        q = q * (head_dim ** -0.5)
        logits = jnp.einsum("...qd,...kd->...qk", q, k).astype(jnp.float32)
        bias = table[relative_position_index(m).reshape(-1)].reshape(n, n, heads)
        logits = logits + bias.transpose(2, 0, 1)
        if mask is not None:
            logits = logits + mask[:, :, None]
        attn = softmax(logits).astype(self.dtype)
        out = jnp.einsum("...qk,...kd->...qd", attn, v)
        return linear(c, self.dtype, "proj")(jnp.moveaxis(out, -3, -2).reshape(*x.shape[:-1], c))


class SwinBlock(nn.Module):
    """(Shifted-)window attention + MLP, each a pre-norm residual with stochastic depth.

    x: (B, H, W, C) -> (B, H, W, C).
    """

    num_heads: int
    window_size: int = 7
    shift: int = 0
    mlp_ratio: float = 4.0
    drop_path: float = 0.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        b, h, w, c = x.shape
        m = self.window_size
        y = layer_norm(self.dtype, "norm1")(x)
        pad_b, pad_r = (-h) % m, (-w) % m
        y = jnp.pad(y, ((0, 0), (0, pad_b), (0, pad_r), (0, 0)))
        hp, wp = h + pad_b, w + pad_r
        mask = None
        if self.shift > 0:
            y = jnp.roll(y, (-self.shift, -self.shift), axis=(1, 2))
            mask = shifted_window_mask(hp, wp, m, self.shift)
        y = WindowAttention(self.num_heads, m, dtype=self.dtype, name="attn")(
            window_partition(y, m), mask)
        y = window_reverse(y, m)
        if self.shift > 0:
            y = jnp.roll(y, (self.shift, self.shift), axis=(1, 2))
        y = y[:, :h, :w, :]
        drop = DropPath(self.drop_path, name="drop_path")
        x = x + drop(y, deterministic=not train)
        y = layer_norm(self.dtype, "norm2")(x)
        y = linear(int(c * self.mlp_ratio), self.dtype, "fc1")(y)
        y = linear(c, self.dtype, "fc2")(nn.relu(y))
        return x + drop(y, deterministic=not train)


class PatchEmbed(nn.Module):
    """Non-overlapping p x p patches -> ``features`` channels, then LayerNorm.

    x: (B, H, W, Cin) -> (B, ceil(H/p), ceil(W/p), features); zero-pads bottom/right as needed.
    """

    features: int
    patch_size: int = 2
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.patch_size
        x = jnp.pad(x, ((0, 0), (0, (-x.shape[1]) % p), (0, (-x.shape[2]) % p), (0, 0)))
        x = nn.Conv(self.features, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype,
                    kernel_init=conv_kernel_init,
                    bias_init=uniform_init(1 / np.sqrt(p * p * x.shape[-1])),
                    name="proj")(x.astype(self.dtype))
        return layer_norm(self.dtype, "norm")(x)


class PatchMerging(nn.Module):
    """2x2 neighbourhood concat (order x[0::2,0::2], x[1::2,0::2], x[0::2,1::2], x[1::2,1::2]),
    LayerNorm, linear 4C -> 2C without bias. (B, H, W, C) -> (B, ceil(H/2), ceil(W/2), 2C)."""

    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        x = jnp.pad(x, ((0, 0), (0, x.shape[1] % 2), (0, x.shape[2] % 2), (0, 0)))
        x = jnp.concatenate(
            [x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], axis=-1)
        x = layer_norm(self.dtype, "norm")(x)
        return linear(2 * c, self.dtype, "reduction", use_bias=False)(x)


class SwinBranch(nn.Module):
    """Swin Transformer feature pyramid.

    x: (B, H, W, Cin) (RGB-D, Cin = 4, in the official model) -> four feature maps
    (B, H/2^(i+1), W/2^(i+1), embed_dim * 2^i) for i = 0..3 (ceil division at odd sizes).
    ``drop_path_rate``: stochastic depth rising linearly from 0 over all blocks (timm's rule).
    """

    embed_dim: int = 24
    depths: Sequence[int] = (2, 2, 6, 2)
    num_heads: Sequence[int] = (3, 6, 12, 24)
    window_size: int = 7
    patch_size: int = 2
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.1
    dtype: Dtype = jnp.float32
    remat: str = "none"  # per-block rematerialisation policy (models/remat.py)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> list[jax.Array]:
        x = PatchEmbed(self.embed_dim, self.patch_size, dtype=self.dtype, name="patch_embed")(x)
        rates = np.linspace(0.0, self.drop_path_rate, sum(self.depths))
        block_class = remat_block(SwinBlock, self.remat, static_argnums=(2,))
        features = []
        block_index = 0
        for stage, (depth, heads) in enumerate(zip(self.depths, self.num_heads)):
            if stage > 0:
                x = PatchMerging(dtype=self.dtype, name=f"layers_{stage}_downsample")(x)
            for i in range(depth):
                shift = 0 if i % 2 == 0 else self.window_size // 2
                x = block_class(heads, self.window_size, shift, self.mlp_ratio,
                              float(rates[block_index]), dtype=self.dtype,
                              name=f"layers_{stage}_blocks_{i}")(x, train)
                block_index += 1
            features.append(x)
        return features
