"""The decoder and output head (official ``models/model.py``: ``UpSampleBN``, ``DecoderBN``,
``TDCNet.final``).

Four up-sampling blocks, each: [concat with the skip], two 3x3 conv + BatchNorm + LeakyReLU with a
residual around both, then a 2x2 stride-2 transposed conv + BatchNorm + ReLU. The head is a 3x3 conv
+ BatchNorm + ReLU and a 3x3 conv to one channel + ReLU, at the input resolution.

Official quirk kept for the weights: the BatchNorms after the transposed convs and in the head are
built as ``BatchNorm2d(n, n)``, which sets eps = n (128, 128, 128, 64 and 64 in the official model).
``bn_eps_quirk=False`` uses eps 1e-5 instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from tdcnet_jax.models.layers import BatchNorm, ConvTranspose2x2, Dtype, conv
from tdcnet_jax.models.remat import remat_block


class UpSampleBlock(nn.Module):
    """x (B, H, W, Cx) [+ skip (B, H, W, Cs)] -> (B, 2H, 2W, features)."""

    features: int
    residual: bool = True
    bn_eps_quirk: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, skip: jax.Array | None, train: bool) -> jax.Array:
        if skip is not None:
            x = jnp.concatenate([x, skip], axis=-1)
        c = x.shape[-1]
        # Each conv's bias goes to the BatchNorm after it (same function, exact zero gradient).
        y, b = conv(c, 3, dtype=self.dtype, name="conv1")(x, return_bias=True)
        y = nn.leaky_relu(BatchNorm(dtype=self.dtype, name="bn1")(y, train, b), 0.01)
        y, b = conv(c, 3, dtype=self.dtype, name="conv2")(y, return_bias=True)
        y = nn.leaky_relu(BatchNorm(dtype=self.dtype, name="bn2")(y, train, b), 0.01)
        self.sow("intermediates", "net", y)
        if self.residual:
            y = y + x
        y, b = ConvTranspose2x2(self.features, dtype=self.dtype, name="up")(y, return_bias=True)
        eps = float(self.features) if self.bn_eps_quirk else 1e-5
        return nn.relu(BatchNorm(epsilon=eps, dtype=self.dtype, name="up_bn")(y, train, b))


class Decoder(nn.Module):
    """Fused pyramid [f1, f2, f3, f4] (f_i at 1/2^i of the input, f1 finest) -> (B, H, W, F/2).

    Decodes from the coarsest level up, concatenating the finer levels as skips.
    """

    features: int = 128
    residual: bool = True
    bn_eps_quirk: bool = True
    dtype: Dtype = jnp.float32
    remat: str = "none"  # per-block rematerialisation policy (models/remat.py)

    @nn.compact
    def __call__(self, pyramid: Sequence[jax.Array], train: bool) -> jax.Array:
        f1, f2, f3, f4 = pyramid
        kw = dict(residual=self.residual, bn_eps_quirk=self.bn_eps_quirk, dtype=self.dtype)
        block = remat_block(UpSampleBlock, self.remat, static_argnums=(3,))
        x = block(self.features, name="up1", **kw)(f4, None, train)
        x = block(self.features, name="up2", **kw)(x, f3, train)
        x = block(self.features, name="up3", **kw)(x, f2, train)
        x = block(self.features // 2, name="up4", **kw)(x, f1, train)
        return x


class DepthHead(nn.Module):
    """(B, H, W, C) -> non-negative depth (B, H, W, 1), float32 (its last conv computes in
    float32 for any ``dtype``)."""

    bn_eps_quirk: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        c = x.shape[-1]
        y, b = conv(c, 3, dtype=self.dtype, name="conv1")(x, return_bias=True)
        eps = float(c) if self.bn_eps_quirk else 1e-5
        y = nn.relu(BatchNorm(epsilon=eps, dtype=self.dtype, name="bn")(y, train, b))
        # The depth itself in float32 whatever the compute dtype (a 64 -> 1 conv, a negligible
        # share of the FLOPs): in bf16 the prediction is rounded to about 3 digits, and the
        # gradient of this conv's bias, a sum over every pixel of loss gradients of both signs,
        # is accumulated in bf16; the latter dominated the bf16 gradient error on the fixture.
        y = conv(1, 3, dtype=jnp.float32, name="conv2")(y)
        self.sow("intermediates", "pre_relu", y)
        return nn.relu(y)
