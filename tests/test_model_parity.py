"""Parity with the official PyTorch model on ``$TDCNET_REF_CASES/seed1_96x128_b2``.

The fixture holds a random-init official state_dict, inputs, the eval output with every
intermediate stage, and one train-mode step (output, gradients of a masked L2 loss, BatchNorm
buffers after the step), all made with the official code. Tolerances: max |ours - ref| / max |ref|.
"""

from __future__ import annotations

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from tdcnet_jax.checkpoints.convert import _to_flax_layout, from_torch_state_dict, torch_name
from tdcnet_jax.models import MFFM, Decoder, TDCNet, UpSampleBlock, create_model
from tdcnet_jax.models.swin import PatchEmbed, PatchMerging, SwinBlock
from tdcnet_jax.runtime import compiler_options

CASE = "seed1_96x128_b2"


def rel_err(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-30))


@pytest.fixture(scope="module")
def case(ref_cases_dir):
    root = ref_cases_dir / CASE
    state_dict = dict(np.load(root / "state_dict.npz"))
    inputs = np.load(root / "inputs.npz")
    return {
        "root": root,
        "state_dict": state_dict,
        "rgb": inputs["rgb"].transpose(0, 2, 3, 1),  # NCHW -> NHWC
        "depth": inputs["depth"],
        "variables": from_torch_state_dict(state_dict),
    }


def test_converted_parameter_count_matches_official(case):
    meta = json.loads((case["root"] / "state_dict.json").read_text())
    unused = set(json.loads((case["root"] / "meta.json").read_text())["train_step"][
        "params_without_grad"])
    official = sum(int(np.prod(k["shape"])) for k in meta["keys"]
                   if k["kind"] == "param" and k["key"] not in unused)
    ours = sum(x.size for x in jax.tree.leaves(case["variables"]["params"]))
    assert official == 6_360_086
    assert ours == official


def _fixture_name(path: str) -> str | None:
    """Our intermediate path (sown, or a module output captured by ``capture_intermediates``)
    -> the fixture's entry name."""
    rules = [
        (r"^resnet/stem$", "resnet.stem"),
        (r"^resnet/stage(\d)$", r"resnet.\1"),
        (r"^swin/patch_embed/__call__$", "swin.patch_embed"),
        (r"^swin/layers_(\d)_downsample/__call__$", r"swin.layers.\1.downsample"),
        (r"^swin/layers_(\d)_blocks_(\d)/__call__$", r"swin.layers.\1.blocks.\2"),
        (r"^fused_(\d)$", r"fused.\1"),
        (r"^fusion/MFFM(\d)/pooled$", r"decoder.MFFM\1.pooled"),
        (r"^fusion/MFFM(\d)/(ca|sa|pa)_out$", r"decoder.MFFM\1.\2"),
        (r"^fusion/MFFM(\d)/__call__$", r"decoder.MFFM\1"),
        (r"^decoder/up(\d)/net$", r"decoder.up\1.net"),
        (r"^decoder/up(\d)/__call__$", r"decoder.up\1"),
        (r"^decoder/__call__$", "decoder"),
        (r"^final/pre_relu$", "final.pre_relu"),
    ]
    for pattern, repl in rules:
        if re.match(pattern, path):
            return re.sub(pattern, repl, path)
    return None


def _to_nhwc(ref: np.ndarray, like: np.ndarray) -> np.ndarray:
    if ref.ndim == 3:  # Swin tokens (B, H*W, C)
        return ref.reshape(like.shape)
    return ref.transpose(0, 2, 3, 1)


def _captured(module, method: str) -> bool:
    """The module outputs the fixture holds (the decoder's last block is the decoder's)."""
    if method != "__call__":
        return False
    if isinstance(module, UpSampleBlock):
        return module.name != "up4"
    return isinstance(module, (PatchEmbed, PatchMerging, SwinBlock, Decoder, MFFM))


def test_eval_output_and_every_intermediate(case):
    ref = np.load(case["root"] / "eval_outputs.npz")
    model = TDCNet()
    out, state = jax.jit(lambda v, r, d: model.apply(v, r, d, train=False,
                                                     capture_intermediates=_captured,
                                                     mutable=["intermediates"]))(
        case["variables"], case["rgb"], case["depth"])
    assert rel_err(out, ref["out"][:, 0]) < 1e-4

    flat = traverse_util.flatten_dict(state["intermediates"], sep="/")
    compared = {"out"}
    for path, value in flat.items():
        name = _fixture_name(path)
        assert name is not None, f"unmapped intermediate {path}"
        ours = np.asarray(value[0])
        err = rel_err(ours, _to_nhwc(ref[name], ours))
        assert err < 1e-4, f"{name}: relative error {err:.2e}"
        compared.add(name)
    # The Swin stage outputs swin.<i> are the last block of each stage.
    for i, last in enumerate((1, 1, 5, 1)):
        ours = np.asarray(flat[f"swin/layers_{i}_blocks_{last}/__call__"][0])
        assert rel_err(ours, _to_nhwc(ref[f"swin.{i}"], ours)) < 1e-4
        compared.add(f"swin.{i}")
    assert compared == set(ref.files)


# Conv biases feeding a train-mode BatchNorm: their true gradient is exactly zero.
BN_FED_BIASES = {f"decoder.up{k}._net.{i}.bias" for k in range(1, 5) for i in (0, 3)} | {
    f"decoder.up{k}.up_net.0.bias" for k in range(1, 5)} | {"final.0.bias"}
# The fixture's gradients are float32. The official code run in float64 on the same state and
# inputs puts them up to 4.8e-2 (max-abs, of max |g|; 7.5e-3 Frobenius) away from exact, upstream
# of decoder.up2.up_net.1, a BatchNorm with eps = 128 (the official quirk) whose backward pass
# cancels about three digits on this fixture, and within 2e-4 on the 24 tensors below. Upstream of
# it any float32 rounding is amplified, so how far a float32 gradient lands there depends on the
# CPU and the compiler's kernels (on a 2-core Zen 3 VM, jaxlib 0.10.2: 2.7e-1 max-abs, 2.4e-2
# Frobenius with the trainer's compiler options; 1.4e-2 and 3.6e-3 without YNNPACK). So the model
# is held to the fixture in float64 (our float64 gradients reproduce the official float64 ones to
# 3.3e-7), and the float32 gradients, compiled with the trainer's options, to our float64 ones.
ACCURATE_FIXTURE_PREFIXES = ("final.", "decoder.up4.", "decoder.up3.",
                             "decoder.up2.up_net.1.weight")


def _train_mode_step(case, ref, dtype, xla_options):
    """Masked L2 loss of one train-mode forward on the fixture in ``dtype`` -> (loss, output,
    new batch stats, flat gradients by official name)."""
    model = create_model(drop_path_rate=0.0, dtype=dtype)  # how the fixture was made
    variables = jax.tree.map(lambda a: jnp.asarray(a, dtype), case["variables"])
    rgb, depth, gt = (jnp.asarray(a, dtype) for a in (case["rgb"], case["depth"], ref["gt"]))
    mask = jnp.asarray(ref["loss_mask"])

    def loss_fn(params):
        out, updates = model.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                   rgb, depth, train=True, mutable=["batch_stats"])
        err = jnp.where(mask, (out - gt) ** 2, 0.0)
        return err.sum() / mask.sum(), (out, updates["batch_stats"])

    params = variables["params"]
    step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True)).trace(params).lower()
    (loss, (out, new_stats)), grads = step.compile(xla_options)(params)
    by_name = {torch_name(p): (p, np.asarray(g, np.float64))
               for p, g in traverse_util.flatten_dict(grads).items()}
    return loss, out, new_stats, by_name


def _fro(ours, ref) -> float:
    return float(np.linalg.norm(ours - ref) / np.linalg.norm(ref))


@pytest.mark.default_xla
def test_train_mode_output_gradients_and_batch_stats(case):
    ref = np.load(case["root"] / "train_step.npz")
    # With the library fusions steps.make_train_step compiles with (its memory-optimized
    # scheduler gave the same gradients). XLA's defaults, which give both convolutions and
    # reductions to YNNPACK, computed decoder.up4._net.3.weight 1.0e-2 away from float64 on a Zen
    # 3 VM, jaxlib 0.10.2; these options, 1.7e-6 at most on the 24 strict tensors.
    loss, out, new_stats, grads = _train_mode_step(case, ref, jnp.float32,
                                                   compiler_options.for_platform())
    assert rel_err(out, ref["out"][:, 0]) < 1e-4
    assert abs(float(loss) - float(ref["loss"])) <= 1e-4 * abs(float(ref["loss"]))
    assert len(grads) == sum(k.startswith("grad/") for k in ref.files)
    for name in BN_FED_BIASES:
        weight = grads[name.replace(".bias", ".weight")][1]
        assert np.abs(grads[name][1]).max() < 1e-6 * np.abs(weight).max(), name

    with jax.enable_x64(True):
        _, _, _, grads64 = _train_mode_step(case, ref, jnp.float64, {})
    n_strict = 0
    for name, (path, g64) in grads64.items():
        if name in BN_FED_BIASES:
            continue
        want = _to_flax_layout(path, ref[f"grad/{name}"], g64.shape).astype(np.float64)
        g32 = grads[name][1]
        if name.startswith(ACCURATE_FIXTURE_PREFIXES):
            n_strict += 1
            assert rel_err(g64, want) < 1e-3, f"float64 gradient of {name} vs the fixture"
            assert rel_err(g32, g64) < 1e-4, f"float32 gradient of {name} vs float64"
        else:
            err, fro = rel_err(g64, want), _fro(g64, want)
            assert err < 5e-2 and fro < 1e-2, (
                f"float64 gradient of {name} vs the fixture: {err:.2e} max, {fro:.2e} fro")
        assert _fro(g32, g64) < 5e-2, f"float32 gradient of {name} vs float64 (Frobenius)"
    assert n_strict == 24

    flat_stats = traverse_util.flatten_dict(new_stats)
    # mean, var and num_batches_tracked per BatchNorm in the fixture; mean and var here.
    assert len(flat_stats) // 2 * 3 == sum(k.startswith("buffer_after/") for k in ref.files)
    for path, value in flat_stats.items():
        want = ref[f"buffer_after/{torch_name(path)}"]
        err = rel_err(value, want)
        assert err < 1e-4, f"{torch_name(path)} after the step: relative error {err:.2e}"


def test_bfloat16_compute_close_to_float32(case):
    ref = np.load(case["root"] / "eval_outputs.npz")["out"][:, 0]
    model = create_model(dtype=jnp.bfloat16)
    out = jax.jit(lambda v, r, d: model.apply(v, r, d))(case["variables"], case["rgb"],
                                                         case["depth"])
    assert out.dtype == jnp.float32
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(case["variables"]))
    err = rel_err(out, ref)
    assert 0 < err < 5e-2  # bf16 really ran (not bit-equal) and stays close
