"""Building blocks shared by the branches, the fusion and the decoder.

Everything here follows the PyTorch semantics the published weights were trained with (BatchNorm
running statistics, reflection padding), and is written so that its gradients are fast on every
XLA backend: XLA:CPU computes the kernel gradient of a ``feature_group_count`` convolution and of a
strided transposed convolution very slowly, so those two are expressed as slices and matrix
products.
(The plain convolutions are fast on CPU when compiled with ``tdcnet_jax.runtime.compiler_options``.)
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any

# The official initialization (TDCNet.__init__ re-initializes every Conv2d; timm's Swin init for
# the linear layers; PyTorch's defaults elsewhere), so that training from scratch starts where
# the official code started.
conv_kernel_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")  # N(0, 2/(k*k*out))
# timm trunc_normal_(std=.02) cuts at +-2 absolute, 100 std: in effect N(0, 0.02^2).
linear_kernel_init = nn.initializers.normal(0.02)


def uniform_init(bound: float):
    """U(-bound, bound): PyTorch's default for conv biases (bound = 1/sqrt(fan_in))."""
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)
    return init


class BatchNorm(nn.Module):
    """BatchNorm2d with PyTorch's semantics, over NHWC (or any (..., C)) inputs.

    Train mode normalizes with the biased batch variance and updates the running statistics as
    PyTorch does: ``running = (1 - momentum) * running + momentum * batch``, with the *unbiased*
    batch variance for ``running_var`` (flax's BatchNorm uses the biased one and the opposite
    momentum convention). Statistics are computed in float32 whatever the compute dtype. Under jit
    with the batch sharded over devices the means are global-batch means.

    Variables: params ``scale``, ``bias``; batch_stats ``mean``, ``var``.
    """

    momentum: float = 0.1
    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, train: bool,
                 input_bias: jax.Array | None = None) -> jax.Array:
        """Normalizes ``x + input_bias`` (``input_bias``: (C,), the preceding conv's bias).

        Passing the conv's bias here instead of adding it first is the same function, but in train
        mode the bias then has an exactly zero gradient (the batch mean removes it) instead of a
        rounding-noise one that Adam would amplify into a random walk.
        """
        features = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        running_mean = self.variable("batch_stats", "mean", jnp.zeros, (features,), jnp.float32)
        running_var = self.variable("batch_stats", "var", jnp.ones, (features,), jnp.float32)
        stats_dtype = jnp.promote_types(x.dtype, jnp.float32)  # float32, or float64 under x64
        shift_in = 0.0 if input_bias is None else input_bias.astype(stats_dtype)
        if train:
            axes = tuple(range(x.ndim - 1))
            xf = x.astype(stats_dtype)
            mean = jnp.mean(xf, axes)
            var = jnp.mean(jnp.square(xf - mean), axes)
            if not self.is_initializing():
                n = int(np.prod(x.shape[:-1]))
                unbiased = var * (n / max(n - 1, 1))
                m = self.momentum
                running_mean.value = (1 - m) * running_mean.value + m * jax.lax.stop_gradient(
                    mean + shift_in)
                running_var.value = (1 - m) * running_var.value + m * jax.lax.stop_gradient(
                    unbiased)
        else:
            mean, var = running_mean.value - shift_in, running_var.value
        mul = jax.lax.rsqrt(var + self.epsilon) * scale
        shift = bias - mean * mul
        # Normalized in float32 even for a bf16 model: the backward pass subtracts the batch mean
        # of the gradient here, a cancellation that bf16 cannot hold (eps = n BatchNorms of the
        # decoder cancel about three digits), so the gradient leaves as float32 and is rounded
        # only after the cancellation.
        return (x.astype(stats_dtype) * mul + shift).astype(self.dtype)


def reflect_pad(x: jax.Array, pad: int) -> jax.Array:
    """PyTorch ``padding_mode='reflect'`` on the spatial axes of (B, H, W, C)."""
    return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="reflect")


def conv(features: int, kernel: int, *, stride: int = 1, padding: int | None = None,
         use_bias: bool = True, dtype: Dtype = jnp.float32, name: str | None = None) -> Conv2d:
    """A PyTorch-style Conv2d (zero padding ``padding``, default ``kernel // 2``) in NHWC."""
    pad = kernel // 2 if padding is None else padding
    return Conv2d(features, kernel, stride, pad, use_bias, dtype=dtype, name=name)


def conv2d(x: jax.Array, kernel: jax.Array, stride: int = 1, padding: int = 0) -> jax.Array:
    """NHWC x HWIO convolution with zero padding ``padding`` on every side.

    x: (B, H, W, C); kernel: (k, k, C, O) -> (B, H', W', O).
    """
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride),
                                        ((padding, padding), (padding, padding)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


class Conv2d(nn.Module):
    """Zero-padded 2-D convolution, NHWC, kernel (k, k, in, out) as ``flax.linen.Conv``.

    ``return_bias=True`` returns ``(conv_without_bias, bias)`` so that a following BatchNorm can
    take the bias as ``input_bias`` (see ``BatchNorm``).
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    use_bias: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, return_bias: bool = False):
        k = self.kernel_size
        kernel = self.param("kernel", conv_kernel_init, (k, k, x.shape[-1], self.features))
        y = conv2d(x.astype(self.dtype), kernel.astype(self.dtype), self.stride, self.padding)
        if not self.use_bias:
            return (y, None) if return_bias else y
        bias = self.param("bias", uniform_init(1 / np.sqrt(k * k * x.shape[-1])),
                          (self.features,))
        return (y, bias) if return_bias else y + bias.astype(self.dtype)


def _shifted_sum(inputs, kernel: jax.Array) -> jax.Array:
    # A scan over kernel rows (columns unrolled) keeps the program small: XLA:CPU compiles the
    # fully unrolled k*k taps several times slower, for no faster code.
    # The k*k*T taps accumulate in float32 even for bf16 inputs (a bf16 running sum of 98 taps
    # would lose about two digits); float32 inputs compute exactly as before.
    k = kernel.shape[0]
    b, hp, wp, c = inputs[0].shape
    h, w = hp - k + 1, wp - k + 1
    acc = jnp.promote_types(inputs[0].dtype, jnp.float32)

    def row(out, dy):
        taps = jax.lax.dynamic_index_in_dim(kernel, dy, 0, keepdims=False).astype(acc)
        for t, x in enumerate(inputs):
            rows = jax.lax.dynamic_slice_in_dim(x, dy, h, axis=1).astype(acc)
            for dx in range(k):
                out = out + rows[:, :, dx:dx + w, :] * taps[dx, t]
        return out, None

    out, _ = jax.lax.scan(row, jnp.zeros((b, h, w, c), acc), jnp.arange(k))
    return out.astype(inputs[0].dtype)


@jax.custom_vjp
def shifted_depthwise_conv(inputs: tuple[jax.Array, ...], kernel: jax.Array) -> jax.Array:
    """Sum over inputs t of a depthwise VALID conv of ``inputs[t]`` with ``kernel[:, :, t]``.

    inputs: T arrays (B, H + k - 1, W + k - 1, C) (already padded); kernel: (k, k, T, C).
    Returns (B, H, W, C). Written as shifted slices, which XLA fuses into loops, with a
    hand-written backward pass: the input gradient is the same shifted sum over the zero-padded
    output gradient with the flipped kernel, the kernel gradient k*k*T reductions. (Autodiff of
    the slices would pad the gradient once per tap; ``feature_group_count`` convolutions have a
    pathologically slow kernel gradient on XLA:CPU.)
    """
    return _shifted_sum(inputs, kernel)


def _shifted_fwd(inputs, kernel):
    return _shifted_sum(inputs, kernel), (inputs, kernel)


def _shifted_bwd(residuals, g):
    inputs, kernel = residuals
    k = kernel.shape[0]
    h, w = g.shape[1:3]
    g_padded = jnp.pad(g, ((0, 0), (k - 1, k - 1), (k - 1, k - 1), (0, 0)))
    flipped = kernel[::-1, ::-1]
    d_inputs = tuple(_shifted_sum((g_padded,), flipped[:, :, t:t + 1]).astype(x.dtype)
                     for t, x in enumerate(inputs))

    acc = jnp.promote_types(g.dtype, jnp.float32)
    g_acc = g.astype(acc)

    def kernel_row(_, dy):
        rows = [jax.lax.dynamic_slice_in_dim(x, dy, h, axis=1).astype(acc) for x in inputs]
        return None, jnp.stack([
            jnp.stack([jnp.sum(r[:, :, dx:dx + w, :] * g_acc, axis=(0, 1, 2)) for r in rows])
            for dx in range(k)])

    _, d_kernel = jax.lax.scan(kernel_row, None, jnp.arange(k))
    return d_inputs, d_kernel.astype(kernel.dtype)


shifted_depthwise_conv.defvjp(_shifted_fwd, _shifted_bwd)


class PairedGroupConv(nn.Module):
    """Grouped conv with one group per channel over the interleave ``[a_0, b_0, a_1, b_1, ...]``.

    This is ``Conv2d(2C, C, k, groups=C)`` applied to the channel shuffle of ``a`` and ``b`` (the
    MFFM's "CS" then "GConv"): output channel c sees only ``a_c`` and ``b_c``. The kernel has
    flax's grouped layout (k, k, 2, C), index 2 choosing ``a`` (0) or ``b`` (1).

    a, b: (B, H, W, C) -> (B, H, W, C). ``pad_mode``: "reflect" (the official code) or "zeros".
    """

    kernel_size: int = 7
    pad_mode: str = "reflect"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, a: jax.Array, b: jax.Array) -> jax.Array:
        c = a.shape[-1]
        k = self.kernel_size
        # A Conv2d of the official model: N(0, 2/(k*k*C)) kernel, U(+-1/sqrt(2*k*k)) bias.
        kernel = self.param("kernel", conv_kernel_init, (k, k, 2, c))
        bias = self.param("bias", uniform_init(1.0 / np.sqrt(2 * k * k)), (c,))
        pad = k // 2
        if self.pad_mode == "reflect":
            padded = [reflect_pad(a, pad), reflect_pad(b, pad)]
        else:
            padded = [jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0))) for x in (a, b)]
        padded = tuple(x.astype(self.dtype) for x in padded)
        out = shifted_depthwise_conv(padded, kernel.astype(self.dtype))
        return out + bias.astype(self.dtype)


@jax.custom_vjp
def conv_transpose_2x2(x: jax.Array, taps: jax.Array) -> jax.Array:
    """Every pixel of x (B, H, W, C) becomes a 2x2 block: out[b, 2h+k, 2w+l] = x[b, h, w] @
    taps[k, l]; taps: (2, 2, C, O) -> (B, 2H, 2W, O).

    One (B*H*W, C) x (C, 4*O) product. The rule below writes its gradients as the same kind of
    products with the 2x2 taps gathered next to the channels, so every transposed copy moves
    whole rows of 2*O values. Autodiff of the equivalent einsum lets XLA:CPU transpose the
    output gradient element by element, in the kernel gradient most of all.
    """
    b, h, w, c = x.shape
    y = x.reshape(b * h * w, c) @ _taps_matrix(taps)
    y = y.reshape(b, h, w, 2, 2, -1).transpose(0, 1, 3, 2, 4, 5)
    return y.reshape(b, 2 * h, 2 * w, -1)


def _taps_matrix(taps: jax.Array) -> jax.Array:
    """(2, 2, C, O) -> (C, 4*O), columns ordered (k, l, o)."""
    return taps.transpose(2, 0, 1, 3).reshape(taps.shape[2], -1)


def _conv_transpose_2x2_fwd(x, taps):
    return conv_transpose_2x2(x, taps), (x, taps)


def _conv_transpose_2x2_bwd(residuals, g):
    x, taps = residuals
    b, h, w, c = x.shape
    # (B, 2H, 2W, O) -> (B*H*W, 4*O), columns ordered (k, l, o) as in _taps_matrix.
    g = g.reshape(b, h, 2, w, 2, -1).transpose(0, 1, 3, 2, 4, 5).reshape(b * h * w, -1)
    dx = (g @ _taps_matrix(taps).T).reshape(x.shape)
    dtaps = (x.reshape(b * h * w, c).T @ g).reshape(c, 2, 2, -1).transpose(1, 2, 0, 3)
    return dx, dtaps


conv_transpose_2x2.defvjp(_conv_transpose_2x2_fwd, _conv_transpose_2x2_bwd)


class ConvTranspose2x2(nn.Module):
    """``ConvTranspose2d(in, out, kernel_size=2, stride=2)``: every input pixel becomes a 2x2 block.

    The kernel is stored as ``flax.linen.ConvTranspose(features, (2, 2), strides=(2, 2),
    padding="VALID")`` stores it (shape (2, 2, in, out)), so the two are interchangeable; the
    computation is ``conv_transpose_2x2``, one matrix product, whose kernel gradient XLA:CPU
    computes far faster than that of a strided transposed convolution.

    x: (B, H, W, in) -> (B, 2H, 2W, out).
    """

    features: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, return_bias: bool = False):
        in_features = x.shape[-1]
        # PyTorch's ConvTranspose2d default: U(+-1/sqrt(fan_in)) with its fan_in = out * 2 * 2.
        bound = 1.0 / np.sqrt(4 * self.features)
        kernel = self.param("kernel", uniform_init(bound), (2, 2, in_features, self.features))
        bias = self.param("bias", uniform_init(bound), (self.features,))
        # flax's (non-transposed) kernel layout is spatially flipped relative to the scatter taps.
        taps = kernel[::-1, ::-1].astype(self.dtype)
        y = conv_transpose_2x2(x.astype(self.dtype), taps)
        return (y, bias) if return_bias else y + bias.astype(self.dtype)


class DropPath(nn.Module):
    """Stochastic depth: zeroes a whole sample's residual branch with probability ``rate``.

    Active only when ``deterministic`` is False; draws from the ``dropout`` rng stream. Survivors
    are scaled by 1 / (1 - rate), as timm's ``drop_path``.
    """

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        if self.rate == 0.0 or deterministic:
            return x
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = jax.random.bernoulli(self.make_rng("dropout"), keep, shape)
        return jnp.where(mask, x / keep, jnp.zeros_like(x))


def avg_pool_half(x: jax.Array) -> jax.Array:
    """``AdaptiveAvgPool2d((H // 2, W // 2))`` for even H and W: the mean of each 2x2 block.

    x: (B, H, W, C) -> (B, H/2, W/2, C).
    """
    b, h, w, c = x.shape
    if h % 2 or w % 2:
        raise ValueError(f"avg_pool_half needs even spatial sizes, got {h}x{w}")
    return x.reshape(b, h // 2, 2, w // 2, 2, c).mean(axis=(2, 4))
