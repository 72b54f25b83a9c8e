"""TDCNet: the whole network (paper, "METHOD"; official ``models/model.py: TDCNet``).

    raw depth ---> ResNetBranch (A) --> F_cnn(1..4) --+
                                                      +-> F_add(i) -> MFFM chain -> Decoder -> head
    RGB ++ depth -> SwinBranch (B) ---> F_trans(1..4)-+

Each branch's backbone and input, and the multi-scale fusion, are options (the paper's ablations;
see ``TDCNet``). Inputs are NHWC; the official model is NCHW, and
``tdcnet_jax.checkpoints.convert`` maps its weights.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.core import FrozenDict

from tdcnet_jax.models.decoder import Decoder, DepthHead
from tdcnet_jax.models.fusion import METHODS, MultiScaleFusion, dual_branch_sum
from tdcnet_jax.models.layers import Dtype
from tdcnet_jax.models.mffm import VARIANTS
from tdcnet_jax.models.remat import check_policy
from tdcnet_jax.models.resnet import ResNetBranch
from tdcnet_jax.models.swin import SwinBranch

PAD_MULTIPLE = 16  # four stride-2 levels: the decoder's skips line up only at multiples of 16

BRANCH_INPUTS = ("depth", "rgb", "rgbd")


@dataclasses.dataclass(frozen=True)
class Branch:
    """A registered backbone.

    make(widths, options, dtype, name) -> a module mapping a (B, H, W, Cin) image to four
      feature maps (B, H/2^(i+1), W/2^(i+1), widths[i]), i = 0..3, called as ``module(x, train)``.
    scope: its parameter scope ("_a" / "_b" is added when both branches use it).
    defaults: its options (the model's ``branches[<name>]`` group overrides them).
    """

    make: Callable[..., nn.Module]
    scope: str
    defaults: FrozenDict


BRANCHES: dict[str, Branch] = {}


def register_branch(name: str, make: Callable[..., nn.Module], *, scope: str | None = None,
                    defaults: Mapping[str, Any] | None = None) -> Branch:
    """Adds backbone ``name`` (``TDCNet.backbone_a`` / ``backbone_b``); see ``Branch``."""
    BRANCHES[name] = Branch(make, scope or name, _freeze(defaults or {}))
    return BRANCHES[name]


def _freeze(options: Mapping[str, Any]) -> FrozenDict:
    # Hashable options (lists -> tuples), so equal models compare and hash equal.
    return FrozenDict({k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})


register_branch(
    "cnn", lambda widths, options, dtype, name: ResNetBranch(widths, dtype=dtype, name=name,
                                                             **options),
    scope="resnet", defaults=dict(blocks_per_stage=(2, 2, 2, 2), stem_features=64))
register_branch(
    "swin", lambda widths, options, dtype, name: SwinBranch(widths[0], dtype=dtype, name=name,
                                                            **options),
    defaults=dict(depths=(2, 2, 6, 2), num_heads=(3, 6, 12, 24), window_size=7, patch_size=2,
                  mlp_ratio=4.0, drop_path_rate=0.1))
# The flat model-config keys of checkpoints written before the per-branch groups: key ->
# (backbone, option).
LEGACY_BRANCH_KEYS = {"resnet_blocks": ("cnn", "blocks_per_stage"),
                      "stem_features": ("cnn", "stem_features"),
                      **{k: ("swin", k) for k in ("depths", "num_heads", "window_size",
                                                  "patch_size", "mlp_ratio", "drop_path_rate")}}


def branch_input(kind: str, rgb: jax.Array, depth: jax.Array) -> jax.Array:
    """A branch's input image.

    rgb: (B, H, W, 3); depth: (B, H, W, 1). kind: "depth" -> (B, H, W, 1), "rgb" -> (B, H, W, 3),
    "rgbd" -> (B, H, W, 4), channels [R, G, B, depth] (the official order).
    """
    if kind == "depth":
        return depth
    if kind == "rgb":
        return rgb
    if kind == "rgbd":
        return jnp.concatenate([rgb, depth], axis=-1)
    raise ValueError(f"unknown branch input {kind!r}; expected one of {BRANCH_INPUTS}")


def branch_scopes(backbone_a: str, backbone_b: str) -> tuple[str, str]:
    """Parameter scope names of branches A and B: ("resnet", "swin") for TDCNet."""
    a, b = BRANCHES[backbone_a].scope, BRANCHES[backbone_b].scope
    return (a + "_a", b + "_b") if a == b else (a, b)


class TDCNet(nn.Module):
    """Depth completion of transparent objects from RGB and raw depth.

    Call: ``TDCNet().apply(variables, rgb, depth, train=False)``.
      rgb: (B, H, W, 3) float32 in [0, 1], RGB order.
      depth: (B, H, W) float32 metres, 0 = missing.
      returns: (B, H, W) float32 metres (non-negative).
    ``train=True`` uses batch statistics in BatchNorm (pass ``mutable=["batch_stats"]`` to get the
    updated running statistics) and stochastic depth, which needs a ``dropout`` rng.

    H and W that are multiples of 16 give exactly the official result. Other sizes are padded on
    the bottom and right to the next multiple of 16 by edge replication (``jnp.pad(mode="edge")``)
    of both RGB and depth, and the output is cropped back; the official code crashes on them.

    The defaults are the official architecture (C = 24, Swin depths (2, 2, 6, 2), heads
    (3, 6, 12, 24), window 7, decoder width 128): 6,360,086 parameters.

    Ablation options (defaults = TDCNet). Branch A is the paper's "backboneA", branch B its
    "backboneB"; their features are summed at each scale (F_add), so both give widths C * 2^i.
      backbone_a, backbone_b: a name of ``BRANCHES``: "cnn" (``ResNetBranch``) or "swin"
        (``SwinBranch``), or one added with ``register_branch``. Each backbone's options are
        its group of ``branches`` ({"cnn": {"blocks_per_stage", "stem_features"}, "swin":
        {"depths", "num_heads", "window_size", ...}}; a group overrides the registered
        defaults). Parameter scopes: "resnet" / "swin", or "resnet_a" and "resnet_b" (resp.
        "swin_a", "swin_b") when both branches use the same backbone.
      input_a, input_b: "depth" (1 channel), "rgb" (3) or "rgbd" (4, [R, G, B, depth]).
      fusion: multi-scale fusion, "mffm" (with ``mffm_variant`` "official" or "paper"), "ffm"
        (ToDE-Trans's, ``tdcnet_jax.models.fusion.ffm``) or "none" (F_fuse = F_add).

    The paper's ablation rows (A / B; unlisted options at their defaults):
      Table "dual-branch backbone selection" (inputs depth / RGB-D):
        1 CNN + CNN:    backbone_a="cnn",  backbone_b="cnn"
        2 Swin + Swin:  backbone_a="swin", backbone_b="swin"
        3 Swin + CNN:   backbone_a="swin", backbone_b="cnn"
        4 ours:         backbone_a="cnn",  backbone_b="swin"
      Table "dual-branch input selection" (backbones CNN / Swin):
        1 RGB-D / RGB-D: input_a="rgbd",  input_b="rgbd"
        2 depth / RGB:   input_a="depth", input_b="rgb"
        3 RGB-D / RGB:   input_a="rgbd",  input_b="rgb"
        4 ours:          input_a="depth", input_b="rgbd"
      Table "MFFM module":
        ours (no multi-scale fusion): fusion="none"
        ours + FFM:                   fusion="ffm"
        ours + MFFM:                  fusion="mffm" (mffm_variant="official"; the paper's formula
                                      is mffm_variant="paper")
      Table "loss function": training options (``config.loss``), not model options.

    Memory: ``remat`` names a per-block rematerialisation policy (``models/remat.py``:
    "none", "nothing_saveable", "dots_saveable", ...); the function and parameters are the same.
    """

    embed_dim: int = 24
    branches: Mapping[str, Mapping[str, Any]] = FrozenDict(
        {name: branch.defaults for name, branch in BRANCHES.items()})
    decoder_features: int = 128
    mffm_variant: str = "official"
    residual: bool = True
    bn_eps_quirk: bool = True
    backbone_a: str = "cnn"
    input_a: str = "depth"
    backbone_b: str = "swin"
    input_b: str = "rgbd"
    fusion: str = "mffm"
    dtype: Dtype = jnp.float32
    remat: str = "none"

    @property
    def widths(self) -> tuple[int, ...]:
        return tuple(self.embed_dim * 2 ** i for i in range(4))

    def branch_options(self, backbone: str) -> dict[str, Any]:
        """The options of ``backbone``: its registered defaults, then ``branches[backbone]``."""
        return {**BRANCHES[backbone].defaults, **(self.branches or {}).get(backbone, {})}

    def check_options(self) -> None:
        """Raises ValueError naming the first ablation option with a value outside its choices."""
        backbones = tuple(BRANCHES)
        choices = {"backbone_a": backbones, "backbone_b": backbones, "input_a": BRANCH_INPUTS,
                   "input_b": BRANCH_INPUTS, "fusion": METHODS, "mffm_variant": VARIANTS}
        for field, allowed in choices.items():
            if getattr(self, field) not in allowed:
                raise ValueError(f"TDCNet.{field} = {getattr(self, field)!r}; expected one of "
                                 f"{allowed}")
        if self.fusion != "mffm" and self.mffm_variant != "official":
            raise ValueError(f"TDCNet.mffm_variant = {self.mffm_variant!r} applies only to "
                             f"fusion='mffm', got fusion={self.fusion!r}")
        check_policy(self.remat)

    def make_fusion(self) -> nn.Module:
        """The multi-scale fusion: a module mapping [F_add(1..4)] to [F_fuse(1..4)] (same shapes).

        A research variant can subclass TDCNet and return its own module here (README, "Write
        your own variant"); everything else stays as it is.
        """
        return MultiScaleFusion(self.fusion, self.mffm_variant, dtype=self.dtype,
                                remat=self.remat, name="fusion")

    def make_branch(self, backbone: str, name: str) -> nn.Module:
        """Branch ``backbone`` (a ``BRANCHES`` entry) with its options, as scope ``name``."""
        options = self.branch_options(backbone)
        if self.remat != "none":  # the built-in branches take it (a ``remat`` field)
            options = {**options, "remat": self.remat}
        return BRANCHES[backbone].make(self.widths, options, self.dtype, name)

    @nn.compact
    def __call__(self, rgb: jax.Array, depth: jax.Array, train: bool = False) -> jax.Array:
        self.check_options()
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be (B, H, W, 3), got shape {rgb.shape}")
        if depth.shape != rgb.shape[:3]:
            raise ValueError(f"depth must be (B, H, W) = {rgb.shape[:3]} to match rgb, "
                             f"got shape {depth.shape}")
        h, w = depth.shape[1:]
        pad = ((0, 0), (0, (-h) % PAD_MULTIPLE), (0, (-w) % PAD_MULTIPLE))
        rgb = jnp.pad(rgb, pad + ((0, 0),), mode="edge")
        depth = jnp.pad(depth, pad, mode="edge")[..., None]

        scope_a, scope_b = branch_scopes(self.backbone_a, self.backbone_b)
        x_a, x_b = branch_input(self.input_a, rgb, depth), branch_input(self.input_b, rgb, depth)
        f_a = self.make_branch(self.backbone_a, scope_a)(x_a, train)
        f_b = self.make_branch(self.backbone_b, scope_b)(x_b, train)
        f_add = dual_branch_sum(f_a, f_b)
        for i, f in enumerate(f_add):
            self.sow("intermediates", f"fused_{i}", f)
        fused = self.make_fusion()(f_add)
        x = Decoder(self.decoder_features, self.residual, self.bn_eps_quirk, dtype=self.dtype,
                    remat=self.remat, name="decoder")(fused, train)
        out = DepthHead(self.bn_eps_quirk, dtype=self.dtype, name="final")(x, train)
        return out[:, :h, :w, 0].astype(jnp.float32)


def create_model(model_config: Mapping[str, Any] | None = None, **overrides) -> TDCNet:
    """Builds a TDCNet from a config mapping (``config.model``); ``dtype`` may be a string.

    A ``branches`` group overrides only the options it names. The flat branch keys of older
    checkpoint configs (``depths``, ``window_size``, ``resnet_blocks``, ...: ``LEGACY_BRANCH_KEYS``)
    are read into their backbone's group.
    """
    kwargs = dict(model_config or {})
    kwargs.update(overrides)
    if isinstance(kwargs.get("dtype"), str):
        kwargs["dtype"] = jnp.dtype(kwargs["dtype"])
    groups = {name: dict(group) for name, group in dict(kwargs.pop("branches", None) or {}).items()}
    for key, (backbone, option) in LEGACY_BRANCH_KEYS.items():
        if key in kwargs:
            groups.setdefault(backbone, {})[option] = kwargs.pop(key)
    unknown = set(kwargs) - set(TDCNet.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown model options {sorted(unknown)}")
    for backbone, group in groups.items():
        if backbone not in BRANCHES:
            raise ValueError(f"model branches: unknown backbone {backbone!r}; expected one of "
                             f"{tuple(BRANCHES)}")
        extra = set(group) - set(BRANCHES[backbone].defaults)
        if extra:
            raise ValueError(f"unknown model options branches.{backbone}.{sorted(extra)}")
    merged = {name: _freeze({**BRANCHES[name].defaults, **groups.get(name, {})})
              for name in BRANCHES if name in groups or name in ("cnn", "swin")}
    model = TDCNet(branches=FrozenDict(merged), **kwargs)
    model.check_options()
    return model


def model_config_dict(model: TDCNet) -> dict:
    """TDCNet's attributes as JSON-able values (dtype as its name, tuples as lists); what a
    checkpoint stores and ``create_model`` reads back."""
    def jsonable(value):
        if isinstance(value, Mapping):
            return {k: jsonable(v) for k, v in value.items()}
        if isinstance(value, tuple):
            return [jsonable(v) for v in value]
        return value

    out = {}
    for field in dataclasses.fields(model):
        if field.name in ("parent", "name"):
            continue
        value = getattr(model, field.name)
        if field.name == "branches":
            value = {name: model.branch_options(name) for name in BRANCHES
                     if name in (value or {}) or name in ("cnn", "swin")}
        out[field.name] = jnp.dtype(value).name if field.name == "dtype" else jsonable(value)
    return out


def abstract_variables(model: TDCNet | None = None) -> dict:
    """Shapes of ``model``'s variables without computing anything (``jax.eval_shape``)."""
    model = model or TDCNet()
    rgb = jnp.zeros((1, 32, 32, 3), jnp.float32)
    depth = jnp.zeros((1, 32, 32), jnp.float32)
    return jax.eval_shape(lambda: model.init({"params": jax.random.PRNGKey(0)}, rgb, depth))
