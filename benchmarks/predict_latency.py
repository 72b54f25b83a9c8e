"""Latency of DepthCompleter per frame: a 640x480 RGB-D frame in, completed depth out.

The full default TDCNet (the official architecture, 6.36 M parameters) at the official model size
240x320 (``--model_size``), with random weights of the right shapes (the timing does not depend
on their values).
The frame is a synthetic D435 view (uint16 millimetres); each call includes validation, units,
the range cut, the resize to 240x320 (bilinear RGB, nearest depth), the jitted model and the
bilinear upsampling back to 640x480. Prints the median over ``--reps`` calls after ``--warmup``
calls (the first compiles), and the median of each stage; the last line is the JSON line of
``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``predict_latency``) with these figures.

    python benchmarks/predict_latency.py [--reps 20] [--warmup 3] [--batch 1]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from flax import traverse_util

from tdcnet_jax.checkpoints.convert import OFFICIAL_DATA_CONFIG
from tdcnet_jax.data.synthetic import scenes as synthetic_scenes
from tdcnet_jax.data.synthetic import sensor as synthetic_sensor
from tdcnet_jax.models import TDCNet, abstract_variables
from tdcnet_jax.predict import DepthCompleter
from tdcnet_jax.runtime import benchmarking


def random_variables(model: TDCNet, seed: int = 0) -> dict:
    """Random variables of the model's shapes; model.init's RNG graph takes minutes to compile
    on a CPU, and the weights' values do not change the latency."""
    rng = np.random.default_rng(seed)
    out = {}
    for path, leaf in traverse_util.flatten_dict(abstract_variables(model)).items():
        if path[-1] == "var":
            value = rng.uniform(0.5, 1.5, leaf.shape)
        elif path[-1] == "kernel":
            value = rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
        else:
            value = 0.05 * rng.standard_normal(leaf.shape) + (path[-1] == "scale")
        out[path] = jax.device_put(np.asarray(value, np.float32))
    return traverse_util.unflatten_dict(out)


def median_ms(fn, reps: int) -> float:
    return benchmarking.time_calls(fn, 0, reps).median_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--model_size", default="240,320",
                        help="H,W the model runs at (default: the official 240,320; e.g. 64,64 "
                             "for a quick check of the script)")
    args = parser.parse_args()
    model_hw = [int(v) for v in args.model_size.split(",")]

    model = TDCNet()
    completer = DepthCompleter(model, random_variables(model),
                               **{**OFFICIAL_DATA_CONFIG, "image_size": model_hw})
    rng = np.random.default_rng(0)
    scene = synthetic_scenes.sample_scene(rng)
    view = synthetic_scenes.view_arrays(scene, synthetic_scenes.sample_rig_pose(rng, scene),
                                        synthetic_sensor.D435, rng, (args.height, args.width))
    rgb = np.stack([view["rgb"]] * args.batch)
    depth = np.stack([view["depth"]] * args.batch)

    def call():
        return completer(rgb, depth, depth_scale=0.001)

    start = time.perf_counter()
    call()
    first = time.perf_counter() - start
    total = benchmarking.time_calls(call, args.warmup - 1, args.reps).median_ms

    frames = [completer.prepare(r, d, 0.001) for r, d in zip(rgb, depth)]
    inputs = [completer.model_inputs(f) for f in frames]
    rgb_in, depth_in = np.stack([i[0] for i in inputs]), np.stack([i[1] for i in inputs])
    prep = median_ms(lambda: [completer.model_inputs(completer.prepare(r, d, 0.001))
                              for r, d in zip(rgb, depth)], args.reps)
    net = median_ms(lambda: completer.predict_model_size(rgb_in, depth_in), args.reps)

    machine = benchmarking.machine()
    print(f"device: {machine['device_kind']} ({machine['backend']}), "
          f"{machine['cores']} CPU cores visible, load average {machine['load_average']:.2f}")
    print(f"input {args.width}x{args.height}, model {model_hw[1]}x{model_hw[0]}, batch "
          f"{args.batch}, {args.reps} reps after {args.warmup} warm-up calls (first call incl. "
          f"compile: {first:.1f} s)")
    print(f"  validate + units + resize in : {prep:8.1f} ms")
    print(f"  model (jitted)               : {net:8.1f} ms")
    print(f"  end to end (incl. upsample)  : {total:8.1f} ms per call, "
          f"{total / args.batch:.1f} ms per frame")
    benchmarking.emit("predict_latency", {
        "input_size": [args.height, args.width], "model_size": model_hw, "batch": args.batch,
        "reps": args.reps, "warmup": args.warmup, "first_call_s": first,
        "prepare_ms": prep, "model_ms": net, "end_to_end_ms": total,
        "end_to_end_ms_per_frame": total / args.batch}, machine_info=machine)


if __name__ == "__main__":
    main()
