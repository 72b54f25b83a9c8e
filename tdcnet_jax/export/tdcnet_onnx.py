"""TDCNet's eval-mode forward pass as an ONNX graph, built from its flax variables.

The graph mirrors the flax modules one to one (``tdcnet_jax.models``): every function below
reads the variables of the module of the same name and emits the same computation, in NCHW
(what ONNX convolutions take) for the convolutional parts and channels-last inside the Swin
blocks. Eval-mode BatchNorms are folded into the convolution before them (in float64, then
stored as float32), the attention scale into the query weights, and the relative-position bias
and shifted-window masks become constants. Every ablation option of ``TDCNet`` is supported;
a subclass (e.g. with its own ``make_fusion``) is not, and is refused.

Graph: inputs ``rgb`` (B, H, W, 3) float32 in [0, 1] and ``depth`` (B, H, W) float32 (already
divided by the checkpoint's depth_norm), output ``depth_out`` (B, H, W) float32, as
``TDCNet.apply(variables, rgb, depth, train=False)``; B is free, (H, W) fixed at export. Sizes
that are not multiples of 16 are edge-padded and cropped back inside the graph, as the model does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import onnx

from tdcnet_jax.export.graph import Graph
from tdcnet_jax.models.swin import LN_EPS, relative_position_index, shifted_window_mask
from tdcnet_jax.models.tdcnet import PAD_MULTIPLE, TDCNet, branch_scopes

BN_EPS = 1e-5


def _f64(x) -> np.ndarray:
    return np.asarray(x, np.float64)


def _bn_fold(bn_p: Mapping, bn_s: Mapping, eps: float, input_bias=None):
    """Eval BatchNorm of ``conv + input_bias`` as (mul, shift) per channel (layers.BatchNorm)."""
    mean = _f64(bn_s["mean"]) - (0.0 if input_bias is None else _f64(input_bias))
    mul = _f64(bn_p["scale"]) / np.sqrt(_f64(bn_s["var"]) + eps)
    return mul, _f64(bn_p["bias"]) - mean * mul


def _oihw(kernel) -> np.ndarray:
    return _f64(kernel).transpose(3, 2, 0, 1)  # flax HWIO -> ONNX OIHW


class _Exporter:
    def __init__(self, model: TDCNet, variables: Mapping[str, Any], g: Graph):
        self.m = model
        self.p = variables["params"]
        self.s = variables.get("batch_stats", {})
        self.g = g
        self._masks: dict[tuple[int, int, int, int], str] = {}
        self.cnn = model.branch_options("cnn")
        self.swin_opts = model.branch_options("swin")
        self.window = int(self.swin_opts["window_size"])
        self.depth_input = ""  # the graph's depth input, set by network()
        self._tiles: str | None = None

    # ------------------------------------------------------------------ shared layers
    def conv_bn(self, x: str, conv_p: Mapping, bn_p: Mapping, bn_s: Mapping, *, stride: int = 1,
                pad: int = 0, eps: float = BN_EPS) -> str:
        """Conv2d (bias, if any, handed to the BatchNorm as ``input_bias``) + eval BatchNorm."""
        mul, shift = _bn_fold(bn_p, bn_s, eps, conv_p.get("bias"))
        w = _oihw(conv_p["kernel"]) * mul[:, None, None, None]
        return self.g.conv(x, w, shift, stride=stride, pads=pad)

    def conv(self, x: str, conv_p: Mapping, *, stride: int = 1, pad: int = 0) -> str:
        bias = conv_p.get("bias")
        return self.g.conv(x, _oihw(conv_p["kernel"]), None if bias is None else _f64(bias),
                           stride=stride, pads=pad)

    def pointwise(self, x: str, dense_p: Mapping) -> str:
        """A Dense over the channels of NCHW ``x`` as a 1x1 convolution."""
        w = _f64(dense_p["kernel"]).T[:, :, None, None]
        return self.g.conv(x, w, _f64(dense_p["bias"]))

    def linear(self, x: str, dense_p: Mapping) -> str:
        w = _f64(dense_p["kernel"])
        b = _f64(dense_p["bias"]) if "bias" in dense_p else None
        y = self.g.matmul(x, self.g.const(w, "dense_w"))
        return y if b is None else self.g.add(y, self.g.const(b, "dense_b"))

    def layer_norm(self, x: str, ln_p: Mapping) -> str:
        return self.g.layer_norm(x, _f64(ln_p["scale"]), _f64(ln_p["bias"]), LN_EPS)

    def reflect_pad(self, x: str, pad: int) -> str:
        return self.g.pad(x, [0, 0, pad, pad, 0, 0, pad, pad], mode="reflect")

    # ------------------------------------------------------------------ CNN branch
    def resnet(self, x: str, p: Mapping, s: Mapping) -> list[str]:
        x = self.g.relu(self.conv_bn(x, p["conv1"], p["bn1"], s["bn1"], stride=2, pad=3))
        features = []
        for stage, n_blocks in enumerate(self.cnn["blocks_per_stage"]):
            for block in range(n_blocks):
                stride = 2 if (stage > 0 and block == 0) else 1
                name = f"layer{stage + 1}_{block}"
                x = self.basic_block(x, p[name], s[name], stride)
            features.append(x)
        return features

    def basic_block(self, x: str, p: Mapping, s: Mapping, stride: int) -> str:
        y = self.g.relu(self.conv_bn(x, p["conv1"], p["bn1"], s["bn1"], stride=stride, pad=1))
        y = self.conv_bn(y, p["conv2"], p["bn2"], s["bn2"], pad=1)
        if "downsample_conv" in p:
            x = self.conv_bn(x, p["downsample_conv"], p["downsample_bn"], s["downsample_bn"],
                             stride=stride)
        return self.g.relu(self.g.add(y, x))

    # ------------------------------------------------------------------ Swin branch
    def swin(self, x: str, p: Mapping, hw: tuple[int, int]) -> list[str]:
        g, patch = self.g, int(self.swin_opts["patch_size"])
        h, w = hw
        if h % patch or w % patch:
            x = g.pad(x, [0, 0, 0, 0, 0, 0, (-h) % patch, (-w) % patch])
        x = g.transpose(self.conv(x, p["patch_embed"]["proj"], stride=patch), (0, 2, 3, 1))
        x = self.layer_norm(x, p["patch_embed"]["norm"])
        h, w = -(-h // patch), -(-w // patch)
        features = []
        for stage, (depth, heads) in enumerate(zip(self.swin_opts["depths"],
                                                   self.swin_opts["num_heads"])):
            if stage > 0:
                x, h, w = self.patch_merging(x, p[f"layers_{stage}_downsample"], h, w)
            for i in range(depth):
                shift = 0 if i % 2 == 0 else self.window // 2
                x = self.swin_block(x, p[f"layers_{stage}_blocks_{i}"], heads, shift, h, w)
            features.append(g.transpose(x, (0, 3, 1, 2)))
        return features

    def patch_merging(self, x: str, p: Mapping, h: int, w: int):
        g = self.g
        if h % 2 or w % 2:
            x = g.pad(x, [0, 0, 0, 0, 0, h % 2, w % 2, 0])
            h, w = h + h % 2, w + w % 2
        parts = [g.slice(x, [dy, dx], [h, w], [1, 2], [2, 2])
                 for dy, dx in ((0, 0), (1, 0), (0, 1), (1, 1))]
        x = self.layer_norm(g.concat(parts, -1), p["norm"])
        return self.linear(x, p["reduction"]), h // 2, w // 2

    def _roll(self, x: str, shift: int, sizes: tuple[int, int]) -> str:
        """jnp.roll(x, (shift, shift), axis=(1, 2)) for 0 < |shift| < size."""
        for axis, size in zip((1, 2), sizes):
            cut = (-shift) % size
            head = self.g.slice(x, [cut], [size], [axis])
            tail = self.g.slice(x, [0], [cut], [axis])
            x = self.g.concat([head, tail], axis)
        return x

    def swin_block(self, x: str, p: Mapping, heads: int, shift: int, h: int, w: int) -> str:
        g, m = self.g, self.window
        y = self.layer_norm(x, p["norm1"])
        pad_b, pad_r = (-h) % m, (-w) % m
        if pad_b or pad_r:
            y = g.pad(y, [0, 0, 0, 0, 0, pad_b, pad_r, 0])
        hp, wp = h + pad_b, w + pad_r
        if shift:
            y = self._roll(y, -shift, (hp, wp))
        c = int(np.shape(p["norm1"]["scale"])[0])
        windows = g.reshape(g.transpose(g.reshape(y, [-1, hp // m, m, wp // m, m, c]),
                                        (0, 1, 3, 2, 4, 5)), [-1, m * m, c])
        y = self.window_attention(windows, p["attn"], heads, (hp, wp), shift)
        y = g.reshape(g.transpose(g.reshape(y, [-1, hp // m, wp // m, m, m, c]),
                                  (0, 1, 3, 2, 4, 5)), [-1, hp, wp, c])
        if shift:
            y = self._roll(y, shift, (hp, wp))
        if pad_b or pad_r:
            y = g.slice(y, [0, 0], [h, w], [1, 2])
        x = g.add(x, y)
        y = g.relu(self.linear(self.layer_norm(x, p["norm2"]), p["fc1"]))
        return g.add(x, self.linear(y, p["fc2"]))

    def window_attention(self, x: str, p: Mapping, heads: int, padded: tuple[int, int],
                         shift: int) -> str:
        """Windows (B * nW, N, C) -> (B * nW, N, C), as swin.WindowAttention.

        Written for OpenVINO's fused attention (MatMul, Add, Softmax, MatMul in one kernel,
        float or INT8): q, k and v are three projections, k's written transposed, so no split
        sits between them and the attention; a shifted block adds one (B * nW, heads, N, N)
        bias + mask, tiled from constants that the runtime folds once the batch size is set,
        rather than a second add on a 5-D reshape, which kept the attention unfused.
        """
        g, m = self.g, self.window
        n = m * m
        c = int(np.shape(p["proj"]["kernel"])[0])
        hd = c // heads
        kernel, bias = _f64(p["qkv"]["kernel"]), _f64(p["qkv"]["bias"])

        def heads_of(i: int, perm: tuple[int, ...], scale: float = 1.0) -> str:
            part = slice(i * c, (i + 1) * c)
            dense = {"kernel": kernel[:, part] * scale, "bias": bias[part] * scale}
            return g.transpose(g.reshape(self.linear(x, dense), [-1, n, heads, hd]), perm)

        q = heads_of(0, (0, 2, 1, 3), hd ** -0.5)  # (B', heads, N, hd), the scale folded in
        k_t = heads_of(1, (0, 2, 3, 1))  # (B', heads, hd, N)
        v = heads_of(2, (0, 2, 1, 3))
        table = _f64(p["relative_position_bias_table"])
        rel_bias = table[relative_position_index(m).reshape(-1)].reshape(n, n, heads)
        rel_bias = g.const(rel_bias.transpose(2, 0, 1), "rel_bias")  # (heads, N, N)
        if shift:
            per_window = g.add(rel_bias, self._mask(*padded, shift))  # (nW, heads, N, N)
            rel_bias = g.op("Tile", [per_window, self._batch_tiles()])
        logits = g.add(g.matmul(q, k_t), rel_bias)  # (B', heads, N, N)
        out = g.matmul(g.softmax(logits, -1), v)  # (B', heads, N, hd)
        out = g.reshape(g.transpose(out, (0, 2, 1, 3)), [-1, n, c])
        return self.linear(out, p["proj"])

    def _batch_tiles(self) -> str:
        """[B, 1, 1, 1] (int64), B the graph's batch size: Tile's repeats for a per-window
        constant (nW, ...) -> (B * nW, ...), windows batch-major as in swin_block."""
        if self._tiles is None:
            batch = self.g.op("Gather", [self.g.op("Shape", [self.depth_input]),
                                         self.g.ints([0], "first")], axis=0)
            self._tiles = self.g.concat([batch, self.g.ints([1, 1, 1], "ones")], 0)
        return self._tiles

    def _mask(self, hp: int, wp: int, shift: int) -> str:
        key = (hp, wp, self.window, shift)
        if key not in self._masks:  # one constant per stage geometry, shared by its blocks
            mask = shifted_window_mask(hp, wp, self.window, shift)
            n = mask.shape[-1]
            self._masks[key] = self.g.const(mask.reshape(-1, 1, n, n), "window_mask")
        return self._masks[key]

    # ------------------------------------------------------------------ fusion
    def fusion(self, f_add: Sequence[str], p: Mapping) -> list[str]:
        """fusion.MultiScaleFusion."""
        method = self.m.fusion
        if method == "none":
            return list(f_add)
        fused = [f_add[0]]
        for i in range(1, len(f_add)):
            if method == "ffm":
                weight = self.g.average_pool_half(self.g.reduce_mean(fused[-1], [1]))
                fused.append(self.g.mul(f_add[i], weight))
            else:
                fused.append(self.mffm(f_add[i], fused[-1], p[f"MFFM{i}"]))
        return fused

    def mffm(self, f_add: str, f_prev: str, p: Mapping) -> str:
        """fusion.MFFM."""
        g = self.g
        official = self.m.mffm_variant == "official"
        pooled = g.average_pool_half(f_prev)
        pooled = g.concat([pooled, pooled], 1)
        x = g.add(pooled, f_add)
        ca = g.reduce_mean(x, [2, 3])
        ca = self.pointwise(g.relu(self.pointwise(ca, p["ca"]["fc1"])), p["ca"]["fc2"])
        mean, mx = g.reduce_mean(x, [1]), g.reduce_max(x, [1])
        stats = [mean, mx] if official else [mx, mean]
        sa = self.conv(self.reflect_pad(g.concat(stats, 1), 3), p["sa"]["conv"])
        attention = g.add(sa, ca)
        one = g.const(1.0, "one")
        if official:
            w = g.sigmoid(g.sigmoid(self.paired_group_conv(x, attention, p["pa"])))
            out = g.add(g.add(x, g.mul(w, pooled)), g.mul(g.sub(one, w), f_add))
            return self.pointwise(out, p["conv"])
        w = g.sigmoid(self.paired_group_conv(attention, x, p["pa"]))
        return g.add(self.pointwise(g.mul(w, f_add), p["conv_a"]),
                     self.pointwise(g.mul(g.sub(one, w), pooled), p["conv_b"]))

    def paired_group_conv(self, a: str, b: str, p: Mapping) -> str:
        """layers.PairedGroupConv: a grouped conv (one group per channel) over the interleave
        [a_0, b_0, a_1, b_1, ...] with reflection padding, written as the sum of a depthwise conv
        of ``a`` and one of ``b``: the same sums, but OpenVINO has fast depthwise kernels (float
        and INT8) and none for groups of two channels, which ran about ten times slower."""
        g = self.g
        kernel = _f64(p["kernel"])  # (k, k, 2, C)
        k, _, _, c = kernel.shape
        weight_a, weight_b = (kernel[:, :, i, :].transpose(2, 0, 1)[:, None] for i in (0, 1))
        conv_a = g.conv(self.reflect_pad(a, k // 2), weight_a, _f64(p["bias"]), group=c)
        return g.add(conv_a, g.conv(self.reflect_pad(b, k // 2), weight_b, None, group=c))

    # ------------------------------------------------------------------ decoder and head
    def decoder(self, pyramid: Sequence[str], p: Mapping, s: Mapping) -> str:
        f1, f2, f3, f4 = pyramid
        x = self.up_block(f4, None, p["up1"], s["up1"])
        x = self.up_block(x, f3, p["up2"], s["up2"])
        x = self.up_block(x, f2, p["up3"], s["up3"])
        return self.up_block(x, f1, p["up4"], s["up4"])

    def up_block(self, x: str, skip: str | None, p: Mapping, s: Mapping) -> str:
        g = self.g
        if skip is not None:
            x = g.concat([x, skip], 1)
        y = g.leaky_relu(self.conv_bn(x, p["conv1"], p["bn1"], s["bn1"], pad=1), 0.01)
        y = g.leaky_relu(self.conv_bn(y, p["conv2"], p["bn2"], s["bn2"], pad=1), 0.01)
        if self.m.residual:
            y = g.add(y, x)
        kernel = _f64(p["up"]["kernel"])  # (2, 2, in, out), flax ConvTranspose layout
        features = kernel.shape[-1]
        eps = float(features) if self.m.bn_eps_quirk else BN_EPS
        mul, shift = _bn_fold(p["up_bn"], s["up_bn"], eps, p["up"]["bias"])
        # ConvTranspose2x2's taps are the spatially flipped kernel; ONNX wants (in, out, kh, kw).
        weight = kernel[::-1, ::-1].transpose(2, 3, 0, 1) * mul[None, :, None, None]
        return g.relu(g.conv_transpose(y, weight, shift, 2))

    def head(self, x: str, p: Mapping, s: Mapping) -> str:
        channels = int(np.shape(p["conv1"]["kernel"])[2])
        eps = float(channels) if self.m.bn_eps_quirk else BN_EPS
        y = self.g.relu(self.conv_bn(x, p["conv1"], p["bn"], s["bn"], pad=1, eps=eps))
        return self.g.relu(self.conv(y, p["conv2"], pad=1))

    # ------------------------------------------------------------------ the network
    def branch_input(self, kind: str, rgb: str, depth: str) -> str:
        if kind == "depth":
            return depth
        if kind == "rgb":
            return rgb
        return self.g.concat([rgb, depth], 1)

    def branch(self, backbone: str, scope: str, x: str, hw: tuple[int, int]) -> list[str]:
        if backbone == "cnn":
            return self.resnet(x, self.p[scope], self.s[scope])
        return self.swin(x, self.p[scope], hw)

    def network(self, image_size: tuple[int, int]) -> None:
        g, m = self.g, self.m
        h, w = image_size
        rgb = g.transpose(g.input("rgb", ["batch", h, w, 3]), (0, 3, 1, 2))
        self.depth_input = g.input("depth", ["batch", h, w])
        depth = g.reshape(self.depth_input, [-1, 1, h, w])
        ph, pw = (-h) % PAD_MULTIPLE, (-w) % PAD_MULTIPLE
        if ph or pw:
            rgb = g.pad(rgb, [0, 0, 0, 0, 0, 0, ph, pw], mode="edge")
            depth = g.pad(depth, [0, 0, 0, 0, 0, 0, ph, pw], mode="edge")
        hw = (h + ph, w + pw)
        scope_a, scope_b = branch_scopes(m.backbone_a, m.backbone_b)
        f_a = self.branch(m.backbone_a, scope_a, self.branch_input(m.input_a, rgb, depth), hw)
        f_b = self.branch(m.backbone_b, scope_b, self.branch_input(m.input_b, rgb, depth), hw)
        f_add = [g.add(a, b) for a, b in zip(f_a, f_b)]
        fused = self.fusion(f_add, self.p.get("fusion", {}))
        x = self.decoder(fused, self.p["decoder"], self.s["decoder"])
        out = self.head(x, self.p["final"], self.s["final"])  # (B, 1, H + ph, W + pw)
        if ph or pw:
            out = g.slice(out, [0, 0], [h, w], [2, 3])
        g.output(g.reshape(out, [-1, h, w]), "depth_out", ["batch", h, w])


def tdcnet_to_onnx(model: TDCNet, variables: Mapping[str, Any], image_size: Sequence[int],
                   metadata: Mapping[str, str] | None = None) -> onnx.ModelProto:
    """The eval-mode forward of ``model`` with ``variables`` at ``image_size`` = (H, W).

    metadata: string key/values stored in the model (``metadata_props``). Raises ValueError for
    a TDCNet subclass, invalid options or a size below 16.
    """
    if type(model) is not TDCNet:
        raise ValueError(f"export: only tdcnet_jax.models.TDCNet itself is supported, got "
                         f"{type(model).__name__} (a subclass may compute something else)")
    model.check_options()
    unknown = {model.backbone_a, model.backbone_b} - {"cnn", "swin"}
    if unknown:
        raise ValueError(f"export: backbone {sorted(unknown)[0]!r} is not one the exporter "
                         f"mirrors (cnn, swin)")
    h, w = (int(s) for s in image_size)
    # The MFFM's 7x7 reflection padding needs 4 pixels at 1/16 (as the official model does;
    # jnp.pad reflects repeatedly, ONNX does not).
    least = 4 * PAD_MULTIPLE if model.fusion == "mffm" else PAD_MULTIPLE
    if h < least or w < least:
        raise ValueError(f"export: image size {h}x{w}; expected at least {least}x{least} "
                         f"for fusion={model.fusion!r}")
    graph = Graph("tdcnet")
    _Exporter(model, variables, graph).network((h, w))
    proto = graph.model(dict(metadata or {}))
    onnx.checker.check_model(proto)
    return proto
