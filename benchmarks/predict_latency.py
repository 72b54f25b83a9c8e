"""Latency of DepthCompleter per frame: a 640x480 RGB-D frame in, completed depth out.

The full default TDCNet (the official architecture, 6.36 M parameters) at the official model size
240x320, with random weights of the right shapes (the timing does not depend on their values).
The frame is a synthetic D435 view (uint16 millimetres); each call includes validation, units,
the range cut, the resize to 240x320 (bilinear RGB, nearest depth), the jitted model and the
bilinear upsampling back to 640x480. Prints the median over ``--reps`` calls after ``--warmup``
calls (the first compiles), and the median of each stage.

    python benchmarks/predict_latency.py [--reps 20] [--warmup 3] [--batch 1]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import jax
import numpy as np
from flax import traverse_util

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from tdcnet_jax.checkpoints.convert import OFFICIAL_DATA_CONFIG  # noqa: E402
from tdcnet_jax.data.synthetic import scenes as synthetic_scenes  # noqa: E402
from tdcnet_jax.data.synthetic import sensor as synthetic_sensor  # noqa: E402
from tdcnet_jax.models import TDCNet, abstract_variables  # noqa: E402
from tdcnet_jax.predict import DepthCompleter  # noqa: E402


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
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    args = parser.parse_args()

    model = TDCNet()
    completer = DepthCompleter(model, random_variables(model), **OFFICIAL_DATA_CONFIG)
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
    for _ in range(args.warmup - 1):
        call()
    total = median_ms(call, args.reps)

    frames = [completer.prepare(r, d, 0.001) for r, d in zip(rgb, depth)]
    inputs = [completer.model_inputs(f) for f in frames]
    rgb_in, depth_in = np.stack([i[0] for i in inputs]), np.stack([i[1] for i in inputs])
    prep = median_ms(lambda: [completer.model_inputs(completer.prepare(r, d, 0.001))
                              for r, d in zip(rgb, depth)], args.reps)
    net = median_ms(lambda: completer.predict_model_size(rgb_in, depth_in), args.reps)

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{os.cpu_count()} CPU cores visible, load average {os.getloadavg()[0]:.2f}")
    print(f"input {args.width}x{args.height}, model {OFFICIAL_DATA_CONFIG['image_size'][1]}x"
          f"{OFFICIAL_DATA_CONFIG['image_size'][0]}, batch {args.batch}, {args.reps} reps after "
          f"{args.warmup} warm-up calls (first call incl. compile: {first:.1f} s)")
    print(f"  validate + units + resize in : {prep:8.1f} ms")
    print(f"  model (jitted)               : {net:8.1f} ms")
    print(f"  end to end (incl. upsample)  : {total:8.1f} ms per call, "
          f"{total / args.batch:.1f} ms per frame")


if __name__ == "__main__":
    main()
