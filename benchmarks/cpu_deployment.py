"""CPU inference for deployment: our model through JAX and through the OpenVINO path (fp32 and
bf16) against the official PyTorch model (fp32, and bf16 autocast + channels_last), same machine.

    python benchmarks/cpu_deployment.py [--batch_sizes 1 8] [--official_repo PATH] [--onednn]

All run the same weights (the official model's random init, converted) at 240x320
(``--height``, ``--width``). Rows:
- ``jax fp32``: the jitted eval forward (``tdcnet_jax.runtime.compiler_options``); with ``--onednn``
  also with XLA's oneDNN convolution fusion (``compiler_options.ONEDNN_CONV_OPTION``).
- ``openvino fp32`` / ``openvino bf16``: the exported graph (``tdcnet_jax.export``) run by
  ``tdcnet_jax.export.openvino_runtime``, forward only, and ``end-to-end``: camera frames in (uint8
  RGB and uint16 depth at 480x640), the preprocessing of ``DepthCompleter`` (range cut, resizes,
  scaling), the forward, and the resize back to 480x640 out.
- ``torch fp32`` / ``torch bf16-autocast+channels_last``: the official model's forward on
  prepared tensors (eval, no_grad, all CPU threads).

Prints the median ms per batch after warm-up and each row's ratio to the official bf16 row; the
last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark
``cpu_deployment``) with the summary. OpenVINO's error against the JAX output is printed as a
check.
"""

from __future__ import annotations

import argparse
import copy
import os
import pathlib
import tempfile

import numpy as np

from tdcnet_jax.batch import example_batch
from tdcnet_jax.runtime import benchmarking
from tdcnet_jax.runtime.benchmarking import DEFAULT_OFFICIAL_REPO, official_model_class

CAMERA_HW = (480, 640)


def median_ms(fn, warmup, iters) -> float:
    return benchmarking.time_calls(fn, warmup, iters).median_ms


def camera_frames(batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (batch, *CAMERA_HW, 3), dtype=np.uint8)
    depth = rng.integers(300, 1500, (batch, *CAMERA_HW)).astype(np.uint16)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0
    return rgb, depth


def end_to_end(runner, rgb_u8, depth_u16, hw, depth_scale=0.001, depth_range=(0.0, 10.0)):
    """Frames in, metres out at the frames' size: what DepthCompleter does around the model."""
    import cv2

    from tdcnet_jax.data import preprocess

    rgbs, depths = [], []
    for rgb, raw in zip(rgb_u8, depth_u16):
        metres = raw.astype(np.float32) * np.float32(depth_scale)
        metres[(metres < depth_range[0]) | (metres > depth_range[1])] = 0.0
        rgbs.append(preprocess.resize_rgb(rgb, hw) / np.float32(255.0))
        depths.append(preprocess.resize_nearest(metres, hw))
    pred = runner(np.stack(rgbs).astype(np.float32), np.stack(depths).astype(np.float32))
    h, w = CAMERA_HW
    return [np.maximum(cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR), 0) for p in pred]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch_sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=7)
    p.add_argument("--official_repo", default=DEFAULT_OFFICIAL_REPO)
    p.add_argument("--onednn", action="store_true",
                   help="also time the JAX forward with XLA's oneDNN convolution fusion")
    p.add_argument("--skip_jax", action="store_true")
    args = p.parse_args()
    hw = (args.height, args.width)

    import jax
    import onnx
    import torch

    from tdcnet_jax.checkpoints.convert import from_torch_state_dict
    from tdcnet_jax.export import tdcnet_to_onnx
    from tdcnet_jax.export.openvino_runtime import OpenVINOModel
    from tdcnet_jax.models import TDCNet
    from tdcnet_jax.runtime import compiler_options

    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    official = official_model_class(args.official_repo)(lambda_val=1, res=True).eval()
    variables = from_torch_state_dict(official.state_dict())
    model = TDCNet()
    path = pathlib.Path(tempfile.mkdtemp(prefix="tdcnet_ov_")) / "tdcnet.onnx"
    onnx.save(tdcnet_to_onnx(model, variables, hw), path)
    runners = {prec: OpenVINOModel(path, prec) for prec in ("f32", "bf16")}
    print(f"{threads} CPUs, jax {jax.__version__}, torch {torch.__version__}, OpenVINO "
          f"execution precisions: " + ", ".join(
              f"{k}->{r.execution_precision}" for k, r in runners.items()), flush=True)

    jax_options = {"jax fp32": compiler_options.for_platform()}
    if args.onednn:
        jax_options["jax fp32 + oneDNN conv"] = {**compiler_options.for_platform(),
                                                 **compiler_options.ONEDNN_CONV_OPTION}
    if args.skip_jax:
        jax_options = {}
    official_cl = copy.deepcopy(official).to(memory_format=torch.channels_last)
    rows: dict[str, dict[int, float]] = {}

    def one_batch(batch: int) -> None:
        example = example_batch(batch, *hw)
        rgb, depth = example["rgb"], example["depth"]
        rgb_j, depth_j = jax.device_put(rgb), jax.device_put(depth)
        ref = None
        for name, options in jax_options.items():
            fwd = jax.jit(lambda v, r, d: model.apply(v, r, d), compiler_options=options)
            compiled = fwd.lower(variables, rgb_j, depth_j).compile()
            out = compiled(variables, rgb_j, depth_j)
            ref = np.asarray(out) if ref is None else ref
            rows.setdefault(name, {})[batch] = median_ms(
                lambda c=compiled: c(variables, rgb_j, depth_j).block_until_ready(),
                args.warmup, args.iters)
        frames = camera_frames(batch)
        for prec, runner in runners.items():
            out = runner(rgb, depth)
            if ref is not None:
                err = float(np.abs(out - ref).max() / (ref.max() - ref.min()))
                print(f"openvino {prec} batch {batch}: max |ov - jax| / range {err:.2e}")
            rows.setdefault(f"openvino {prec} forward", {})[batch] = median_ms(
                lambda r=runner: r(rgb, depth), args.warmup, args.iters)
            rows.setdefault(f"openvino {prec} end-to-end", {})[batch] = median_ms(
                lambda r=runner: end_to_end(r, *frames, hw=hw), args.warmup, args.iters)
        rgb_t = torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous()
        depth_t = torch.from_numpy(depth)
        rgb_cl = rgb_t.contiguous(memory_format=torch.channels_last)

        def torch_fp32():
            with torch.no_grad():
                official(rgb_t, depth_t)

        def torch_bf16():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                official_cl(rgb_cl, depth_t)

        rows.setdefault("torch fp32", {})[batch] = median_ms(torch_fp32, args.warmup,
                                                             args.iters)
        rows.setdefault("torch bf16-autocast+channels_last", {})[batch] = median_ms(
            torch_bf16, args.warmup, args.iters)
        for name, by_batch in rows.items():
            if batch in by_batch:
                print(f"batch {batch}  {name:36s} {by_batch[batch]:9.1f} ms", flush=True)

    for batch in args.batch_sizes:
        one_batch(batch)

    base = rows["torch bf16-autocast+channels_last"]
    print("\nms per batch (ratio official-bf16 / row: > 1 is faster than it)")
    for name, by_batch in rows.items():
        cells = "  ".join(f"b{b}: {ms:8.1f} ms ({base[b] / ms:4.2f}x)" for b, ms in
                          by_batch.items())
        print(f"{name:36s} {cells}")
    benchmarking.emit("cpu_deployment", {"size": list(hw), "camera": list(CAMERA_HW),
                                         "threads": threads, "ms_per_batch": rows})


if __name__ == "__main__":
    main()
