"""Throughput of ``python -m tdcnet_jax.predict --bag``: frames per second through a ROS bag.

    python benchmarks/bag_throughput.py [--frames 24] [--hw 480,640] [--model official|narrow]
        [--ros 2] [--batch_size 1]

Writes a ROS bag (``--ros 2``: a ROS 2 folder, ``1``: a ROS 1 .bag) of rendered synthetic
frames at ``--hw`` (bgr8 colour, 16UC1 depth aligned to it, camera info, 30 Hz), then completes
it with ``tdcnet_jax.predict.ros_bags.complete_bag`` and a ``DepthCompleter`` (random weights of the
``--model`` architecture at its 240 x 320 / 96 x 128 input; throughput does not depend on the
weights' values), after a warm-up call so that compilation is not timed. Prints frames/s of the
whole bag pass and of the model calls alone on the same frames (the difference is bag reading,
decoding, resizing and writing), with the load average; the last line is the JSON line of
``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``bag_throughput``) with these figures.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import numpy as np
from flax import traverse_util

from tdcnet_jax import checkpoints
from tdcnet_jax.data.synthetic import scenes as sc
from tdcnet_jax.data.synthetic import sensor as ss
from tdcnet_jax.models import abstract_variables, create_model, model_config_dict
from tdcnet_jax.predict import DepthCompleter, ros_bags
from tdcnet_jax.runtime import benchmarking, host_memory

MODELS = {
    "official": (dict(), (240, 320)),
    "narrow": (dict(embed_dim=8, depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1),
                    decoder_features=32), (96, 128)),
}


def render_frames(n: int, hw: tuple[int, int]):
    """n D435 views of synthetic scenes at (H, W) (rendered at 240 x 320, resized)."""
    import cv2  # noqa: PLC0415

    gen = sc.GeneratorConfig(num_scenes=max(n, 2), seed=5)
    out = []
    for i in range(n):
        scene, rigs, rngs = sc.scene_plan(gen, "train", i)
        a = sc.view_arrays(scene, rigs[0], ss.D435, rngs[0][0], (240, 320))
        rgb = cv2.resize(a["rgb"], hw[::-1], interpolation=cv2.INTER_LINEAR)
        depth = cv2.resize(a["depth"], hw[::-1], interpolation=cv2.INTER_NEAREST)
        out.append((rgb, depth))
    return out


def write_bag(path: pathlib.Path, frames, ros1: bool) -> None:
    from rosbags.rosbag1 import Writer as Writer1  # noqa: PLC0415
    from rosbags.rosbag2 import Writer as Writer2  # noqa: PLC0415
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    image, header_t, time_t = (ts.types[ros_bags.IMAGE], ts.types["std_msgs/msg/Header"],
                               ts.types["builtin_interfaces/msg/Time"])

    def header(t):
        stamp = time_t(sec=t // 10**9, nanosec=t % 10**9)
        extra = {"seq": 0} if ros1 else {}
        return header_t(stamp=stamp, frame_id="camera_color_optical_frame", **extra)

    with (Writer1(path) if ros1 else Writer2(path, version=8)) as writer:
        c = writer.add_connection("/camera/color/image_raw", ros_bags.IMAGE, typestore=ts)
        d = writer.add_connection("/camera/aligned_depth_to_color/image_raw", ros_bags.IMAGE,
                                  typestore=ts)
        for k, (rgb, depth) in enumerate(frames):
            t = 10**9 + k * 33_333_333
            h, w = depth.shape
            bgr = np.ascontiguousarray(rgb[..., ::-1])
            writer.write(c, t, ser(image(header=header(t), height=h, width=w, encoding="bgr8",
                                         is_bigendian=0, step=3 * w,
                                         data=bgr.reshape(-1)), ros_bags.IMAGE))
            writer.write(d, t, ser(image(header=header(t), height=h, width=w, encoding="16UC1",
                                         is_bigendian=0, step=2 * w,
                                         data=depth.view(np.uint8).reshape(-1)), ros_bags.IMAGE))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--hw", default="480,640")
    parser.add_argument("--model", default="official", choices=sorted(MODELS))
    parser.add_argument("--ros", type=int, default=2, choices=[1, 2])
    parser.add_argument("--batch_size", type=int, default=1)
    args = parser.parse_args()
    host_memory.retain_freed_memory()
    hw = tuple(int(v) for v in args.hw.split(","))
    attrs, image_size = MODELS[args.model]
    model = create_model(**attrs)
    rng = np.random.default_rng(0)
    variables = traverse_util.unflatten_dict({
        p: (rng.standard_normal(leaf.shape) * 0.02).astype(np.float32) if p[-1] != "var"
        else np.ones(leaf.shape, np.float32)
        for p, leaf in traverse_util.flatten_dict(abstract_variables(model)).items()})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        ckpt = checkpoints.save_model(tmp / "ckpt", variables, {
            "model": model_config_dict(model),
            "data": {"image_size": list(image_size), "depth_min": 0.0, "depth_max": 10.0}})
        completer = DepthCompleter.from_checkpoint(ckpt)
        frames = render_frames(args.frames, hw)
        src = tmp / ("in.bag" if args.ros == 1 else "in")
        write_bag(src, frames, args.ros == 1)
        metres = [(rgb, depth.astype(np.float32) / 1000) for rgb, depth in frames]

        def complete(rgbs, depths):
            return completer(list(rgbs), list(depths), depth_scale=1.0,
                             batch_size=args.batch_size)

        complete([metres[0][0]] * args.batch_size, [metres[0][1]] * args.batch_size)  # compile
        start = time.perf_counter()
        for i in range(0, len(metres), args.batch_size):
            chunk = metres[i:i + args.batch_size]
            complete([m[0] for m in chunk], [m[1] for m in chunk])
        model_s = time.perf_counter() - start
        dst = tmp / ("out.bag" if args.ros == 1 else "out")
        summary = ros_bags.complete_bag(complete, src, dst, batch_size=args.batch_size,
                                        log=lambda s: None)
    print(f"load average {os.getloadavg()}; {args.model} model at {image_size[1]}x"
          f"{image_size[0]}, frames {hw[1]}x{hw[0]}, ROS {args.ros}, batch {args.batch_size}")
    print(f"bag: {summary.pairs} frames in {summary.seconds:.2f} s = "
          f"{summary.frames_per_second:.2f} frames/s (read, decode, complete, write)")
    print(f"model calls alone: {len(metres) / model_s:.2f} frames/s")
    benchmarking.emit("bag_throughput", {
        "model": args.model, "model_size": list(image_size), "frame_size": list(hw),
        "ros": args.ros, "batch_size": args.batch_size, "frames": summary.pairs,
        "bag_s": summary.seconds, "bag_frames_per_s": summary.frames_per_second,
        "model_frames_per_s": len(metres) / model_s})


if __name__ == "__main__":
    main()
