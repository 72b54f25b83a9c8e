"""CPU inference for deployment: our model through JAX, OpenVINO (f32, bf16, INT8) and ONNX
Runtime against the official PyTorch model (fp32, bf16 autocast + channels_last) and the official
model converted by OpenVINO (``ov.convert_model``, f32 and bf16: a user's best alternative), same
machine, same run; and, with ``--ckpt``, the accuracy of every path of ours on a test split.

    python benchmarks/cpu_deployment.py [--batch_sizes 1 8] [--rounds 3] [--official_repo PATH]
        [--onednn]
        [--calibration synthetic_transparent:train --data_dir DIR] [--ckpt runs/synthetic]

Speed: all run the same weights (the official model's random init, converted) at 240x320
(``--height``, ``--width``). Every path has an ``end-to-end`` row: camera frames in (uint8 RGB
and uint16 depth at 480x640), the preprocessing of ``DepthCompleter`` (range cut, resizes,
scaling), the path's forward, and the resize back to 480x640 out; and a ``forward`` row
(prepared float arrays in, the network's depth out). Paths:
- ``jax fp32``: the jitted eval forward (``tdcnet_jax.runtime.compiler_options``); with ``--onednn``
  also with XLA's oneDNN convolution fusion (``compiler_options.ONEDNN_CONV_OPTION``).
- ``openvino f32`` / ``bf16`` / ``int8``: the exported graph (``tdcnet_jax.export``), INT8 as
  ``export --int8`` quantizes it (``tdcnet_jax.export.quantize``, calibrated on
  ``--calibration_frames`` frames of ``--calibration`` at this size), run by
  ``tdcnet_jax.export.openvino_runtime``.
- ``onnxruntime fp32``: the same exported graph under ONNX Runtime's CPU provider.
- ``official torch fp32`` / ``bf16-autocast+channels_last``: the official model's forward (eval,
  no_grad, all CPU threads).
- ``official openvino f32`` / ``bf16``: the official torch module converted by OpenVINO
  (``ov.convert_model``, converted and compiled per batch size), a user's best alternative.

Every row is measured once per round (``--rounds``, each a median of ``--iters`` calls after
``--warmup``), the rows one after another, so that a slow spell of the machine hits one round of
every row rather than all of one row's calls. Prints each row's median over the rounds and its
ratio to the fastest official row of its kind (end-to-end with end-to-end, forward with
forward): the median over the rounds of that round's fastest official time divided by the
row's.

Accuracy (``--ckpt``, a trained checkpoint or workdir): each path of ours on the checkpoint's
test sets at its own image size (INT8 calibrated on ``--calibration_frames`` frames of its
``data.train``), masked and whole-frame RMSE (official protocol) and the ratio to JAX fp32's.
The last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark
``cpu_deployment``) with the summary.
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


def official_openvino(official, hw, core):
    """The official torch module converted by OpenVINO (its NCHW rgb input), per precision and
    batch size. Converted at each batch size: the official Swin code turns shapes into Python
    numbers, which the trace freezes, so a model converted at batch 1 and reshaped to 8 computes
    a different function (1e-2 of the range off the torch output at 240x320)."""
    import openvino as ov
    import torch

    cache: dict = {}

    def runner(precision):
        def run(rgb, depth):
            key = (precision, rgb.shape[0])
            if key not in cache:
                example = (torch.zeros(rgb.shape[0], 3, *hw), torch.zeros(rgb.shape[0], *hw))
                cache[key] = core.compile_model(
                    ov.convert_model(official, example_input=example), "CPU",
                    {"INFERENCE_PRECISION_HINT": precision}).create_infer_request()
            out = cache[key].infer([np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)), depth])
            return out[0][:, 0]  # (B, 1, H, W) -> (B, H, W)
        return run

    return runner


def accuracy(ckpt: str, frames: int) -> dict:
    """{set: {path: {"masked_rmse", "whole_frame_rmse"}}} of each path of ours on ``ckpt``'s test
    sets, at its image size (INT8 calibrated on ``frames`` frames of its data.train)."""
    from tdcnet_jax import checkpoints, inference
    from tdcnet_jax.data import sources
    from tdcnet_jax.evaluation import evaluator, scoring
    from tdcnet_jax.export import onnx_file, quantize
    from tdcnet_jax.export.onnxruntime_runtime import OnnxRuntimeModel
    from tdcnet_jax.export.openvino_runtime import OpenVINOModel
    from tdcnet_jax.predict import calibration as calibration_frames

    checkpoint = checkpoints.resolve(ckpt)
    model, variables, config = checkpoints.load(checkpoint)
    data = checkpoints.eval_data_config(config.get("data"), config, str(checkpoint))
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="tdcnet_acc_"))
    f32 = onnx_file.export_checkpoint(checkpoint, tmp / "model.onnx")
    train = sources.parse_specs(str(data.train))[0]
    calibration = calibration_frames.calibration_inputs(f"{train.name}:{train.split}",
                                              tuple(data.image_size), float(data.depth_norm),
                                              data, frames)
    settings = quantize.quantize_int8(f32, tmp / "model_int8.xml", calibration, max_error=1.0)
    print(f"int8 of {checkpoint}: calibrated on {len(calibration)} frames of "
          f"{calibration.source}, error {100 * settings['int8_error']:.2f} % of the mean depth",
          flush=True)
    forward = inference.make_forward_fn(model)
    runners = {"openvino f32": OpenVINOModel(f32, "f32"),
               "openvino bf16": OpenVINOModel(f32, "bf16"),
               "openvino int8": OpenVINOModel(tmp / "model_int8.xml", "int8"),
               "onnxruntime fp32": OnnxRuntimeModel(f32, "f32", ["CPUExecutionProvider"])}
    paths = {"jax fp32": lambda b: forward(variables, b["rgb"], b["depth"])}
    for name, runner in runners.items():
        paths[name] = lambda b, r=runner: r(np.asarray(b["rgb"]), np.asarray(b["depth"])) * \
            np.float32(data.depth_norm)
    out = {}
    specs = sources.parse_eval_specs(data.get("eval") or "")
    for spec, loader in evaluator.make_test_loaders(data, specs, 8).items():
        rows = {}
        for name, fn in paths.items():
            scores = scoring.evaluate(fn, loader, protocol=config.get("eval_protocol", "official"),
                                      depth_norm=float(data.depth_norm), methods=("model",))
            rows[name] = {"masked_rmse": scores["model"]["rmse"],
                          "whole_frame_rmse": scores["whole_frame"]["model"]["rmse"]}
        base = rows["jax fp32"]
        print(f"\naccuracy on {spec} ({checkpoint}, {'x'.join(map(str, data.image_size))}): "
              f"RMSE m, ratio to jax fp32")
        for name, r in rows.items():
            m, w = r["masked_rmse"], r["whole_frame_rmse"]
            print(f"{name:20s} masked {m:.4f} ({m / base['masked_rmse']:.3f})  whole frame "
                  f"{w:.4f} ({w / base['whole_frame_rmse']:.3f})")
        out[spec] = rows
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch_sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=7)
    p.add_argument("--rounds", type=int, default=3,
                   help="times every row is measured, one after another; medians printed")
    p.add_argument("--official_repo", default=DEFAULT_OFFICIAL_REPO)
    p.add_argument("--onednn", action="store_true",
                   help="also time the JAX forward with XLA's oneDNN convolution fusion")
    p.add_argument("--skip_jax", action="store_true")
    p.add_argument("--calibration", default="synthetic_transparent:train",
                   help="the INT8 rows' calibration frames (export --calibration's forms)")
    p.add_argument("--calibration_frames", type=int, default=32)
    p.add_argument("--data_dir", default=None,
                   help="where --calibration is prepared (default: configs/synthetic.py's)")
    p.add_argument("--ckpt", default=None, help="a trained checkpoint: also the accuracy table")
    args = p.parse_args()
    hw = (args.height, args.width)

    import jax
    import onnx
    import openvino as ov
    import torch

    from tdcnet_jax.checkpoints.convert import from_torch_state_dict
    from tdcnet_jax.configs import synthetic
    from tdcnet_jax.export import quantize, tdcnet_to_onnx
    from tdcnet_jax.export.onnxruntime_runtime import OnnxRuntimeModel
    from tdcnet_jax.export.openvino_runtime import OpenVINOModel
    from tdcnet_jax.models import TDCNet
    from tdcnet_jax.predict import calibration as calibration_frames
    from tdcnet_jax.runtime import compiler_options

    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    official = official_model_class(args.official_repo)(lambda_val=1, res=True).eval()
    variables = from_torch_state_dict(official.state_dict())
    model = TDCNet()
    path = pathlib.Path(tempfile.mkdtemp(prefix="tdcnet_ov_")) / "tdcnet.onnx"
    onnx.save(tdcnet_to_onnx(model, variables, hw), path)
    data = synthetic.get_config().data
    if args.data_dir:
        data.data_dir = args.data_dir
    calibration = calibration_frames.calibration_inputs(args.calibration, hw, 1.0, data,
                                              args.calibration_frames)
    # Random weights: the output has no structure, the error no meaning; only speed is read.
    settings = quantize.quantize_int8(path, path.with_name("tdcnet_int8.xml"), calibration,
                                      max_error=float("inf"))
    print(f"int8: {len(calibration)} calibration frames of {calibration.source}, error "
          f"{100 * settings['int8_error']:.2f} % of the mean depth", flush=True)
    runners = {prec: OpenVINOModel(path, prec) for prec in ("f32", "bf16")}
    runners["int8"] = OpenVINOModel(path.with_name("tdcnet_int8.xml"), "int8")
    ort_model = OnnxRuntimeModel(path, "f32", ["CPUExecutionProvider"])
    official_ov = official_openvino(official, hw, ov.Core())
    print(f"{threads} CPUs, jax {jax.__version__}, torch {torch.__version__}, OpenVINO "
          f"{ov.__version__} execution precisions: " + ", ".join(
              f"{k}->{r.execution_precision}" for k, r in runners.items()), flush=True)

    jax_options = {"jax fp32": compiler_options.for_platform()}
    if args.onednn:
        jax_options["jax fp32 + oneDNN conv"] = {**compiler_options.for_platform(),
                                                 **compiler_options.ONEDNN_CONV_OPTION}
    if args.skip_jax:
        jax_options = {}
    official_cl = copy.deepcopy(official).to(memory_format=torch.channels_last)
    official_paths = ("official torch fp32", "official torch bf16-autocast+channels_last",
                      "official openvino f32", "official openvino bf16")

    def batch_rows(batch: int) -> dict:
        """{row: a call of one batch} for batch size ``batch`` (each compiled and checked): per
        path, an end-to-end row and its forward alone."""
        example = example_batch(batch, *hw)
        rgb, depth = example["rgb"], example["depth"]
        forwards, ref = {}, None  # path -> (rgb (B, H, W, 3), depth (B, H, W)) -> (B, H, W)
        for name, options in jax_options.items():
            fwd = jax.jit(lambda v, r, d: model.apply(v, r, d), compiler_options=options)
            compiled = fwd.lower(variables, jax.device_put(rgb), jax.device_put(depth)).compile()
            forwards[name] = lambda r, d, c=compiled: np.asarray(c(variables, r, d))
            ref = forwards[name](rgb, depth) if ref is None else ref
        for prec, runner in runners.items():
            forwards[f"openvino {prec}"] = runner
        forwards["onnxruntime fp32"] = ort_model

        def torch_fp32(r, d):
            with torch.no_grad():
                return official(torch.from_numpy(r).permute(0, 3, 1, 2),
                                torch.from_numpy(d))[:, 0].numpy()

        def torch_bf16(r, d):
            r_cl = torch.from_numpy(r).permute(0, 3, 1, 2).contiguous(
                memory_format=torch.channels_last)
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                return official_cl(r_cl, torch.from_numpy(d))[:, 0].float().numpy()

        forwards["official torch fp32"] = torch_fp32
        forwards["official torch bf16-autocast+channels_last"] = torch_bf16
        for prec in ("f32", "bf16"):
            forwards[f"official openvino {prec}"] = official_ov(prec)
        frames = camera_frames(batch)
        calls = {}
        for name, fn in forwards.items():
            out = fn(rgb, depth)
            if ref is not None:
                err = float(np.abs(out - ref).max() / (ref.max() - ref.min()))
                print(f"{name} batch {batch}: max |out - jax| / range {err:.2e}", flush=True)
            calls[f"{name} end-to-end"] = lambda f=fn: end_to_end(f, *frames, hw=hw)
            calls[f"{name} forward"] = lambda f=fn: f(rgb, depth)
        return calls

    def official_of(row: str) -> tuple[str, ...]:
        """The official rows a row is compared with: forward with forward, else end-to-end."""
        kind = "forward" if row.endswith("forward") else "end-to-end"
        return tuple(f"{n} {kind}" for n in official_paths)

    rows: dict[str, dict[int, float]] = {}  # row -> batch -> median over rounds, ms
    ratios: dict[str, dict[int, float]] = {}  # row -> batch -> median of the rounds' ratios
    rounds: dict[int, list[dict[str, float]]] = {}
    for batch in args.batch_sizes:
        calls = batch_rows(batch)
        rounds[batch] = []
        for r in range(args.rounds):  # every row once per round: a slow spell hits one round
            ms = {name: median_ms(call, args.warmup, args.iters) for name, call in calls.items()}
            rounds[batch].append(ms)
            print(f"batch {batch} round {r + 1}/{args.rounds}: " + ", ".join(
                f"{name} {ms[name]:.1f}" for name in calls), flush=True)
        for name in calls:
            per_round = [ms[name] for ms in rounds[batch]]
            rows.setdefault(name, {})[batch] = float(np.median(per_round))
            ratios.setdefault(name, {})[batch] = float(np.median(
                [min(ms[n] for n in official_of(name)) / ms[name] for ms in rounds[batch]]))

    best_name = {b: min(official_of("end-to-end"), key=lambda n: rows[n][b])
                 for b in args.batch_sizes}
    print(f"\nms per batch, medians of {args.rounds} rounds (ratio: the median over the rounds "
          f"of the round's fastest official row of the same kind, end-to-end or forward, / row; "
          f"> 1 is faster; fastest official end-to-end: "
          + ", ".join(f"b{b} {n}" for b, n in best_name.items()) + ")")
    for name, by_batch in rows.items():
        cells = "  ".join(f"b{b}: {ms:8.1f} ms ({ratios[name][b]:4.2f}x)" for b, ms in
                          by_batch.items())
        print(f"{name:54s} {cells}")
    summary = {"size": list(hw), "camera": list(CAMERA_HW), "threads": threads,
               "ms_per_batch": rows, "ratio_to_fastest_official": ratios,
               "fastest_official": best_name, "rounds": rounds,
               "int8_calibration": {"source": calibration.source, "frames": len(calibration),
                                    "error": settings["int8_error"]}}
    if args.ckpt:
        summary["accuracy"] = accuracy(args.ckpt, 100)
    benchmarking.emit("cpu_deployment", summary)


if __name__ == "__main__":
    main()
