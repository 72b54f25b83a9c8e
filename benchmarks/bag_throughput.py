"""Throughput of ``python -m tdcnet_jax.predict --bag`` and of predict on folders: frames per
second through a ROS bag and through a folder of PNG frames, one at a time and pipelined.

    python benchmarks/bag_throughput.py [--frames 24] [--hw 480,640] [--model official|narrow]
        [--ros 2] [--batch_size 1] [--pipeline_depths 0 2] [--rounds 3]

Writes a ROS bag (``--ros 2``: a ROS 2 folder, ``1``: a ROS 1 .bag) of rendered synthetic
frames at ``--hw`` (bgr8 colour, 16UC1 depth aligned to it, camera info, 30 Hz), then completes
it with ``tdcnet_jax.predict.ros_bags.complete_bag`` and a ``DepthCompleter`` (random weights of the
``--model`` architecture at its 240 x 320 / 96 x 128 input; throughput does not depend on the
weights' values), after a warm-up call so that compilation is not timed. Prints frames/s of the
whole bag pass at each ``--pipeline_depths`` (``complete_bag``'s ``pipeline_depth``: 0 reads,
completes and writes one batch after the other, 2 is what predict uses) and of the model calls
alone on the same frames (the difference is bag reading, decoding, resizing and writing), with
the load average. The folder rows run the predict command itself (``tdcnet_jax.commands.predict
.main``, its ``PIPELINE_DEPTH`` set to each depth) on the frames written as 8-bit colour and
16-bit millimetre PNGs (the preview at its default width, the model's input width, and once
at the frames' own width, ``--preview_width 0``): the frames per second of one more frame,
(N - 1) / (time of N frames - time of 1 frame), so that loading and compiling are not counted.
Every row is measured once per ``--rounds`` round and the medians printed, each ratio the median
of its rounds' ratios.
The last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark
``bag_throughput``) with these figures.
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
    parser.add_argument("--pipeline_depths", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--rounds", type=int, default=3)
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
        folder = write_folder(tmp / "frames", frames)
        deepest = max(args.pipeline_depths)
        rounds = []
        for r in range(args.rounds):  # each row once per round: a slow spell hits one round
            row = {"model": model_throughput(complete, metres, args.batch_size)}
            for depth in args.pipeline_depths:
                dst = tmp / (f"out{r}_{depth}.bag" if args.ros == 1 else f"out{r}_{depth}")
                row[f"bag_{depth}"] = ros_bags.complete_bag(
                    complete, src, dst, batch_size=args.batch_size, log=lambda s: None,
                    pipeline_depth=depth).frames_per_second
            for depth in args.pipeline_depths:
                row[f"folder_{depth}"] = folder_throughput(
                    ckpt, folder, tmp / f"folder_out{r}_{depth}", depth, args.batch_size)
            # the preview at the frames' own width (--preview_width 0), deepest pipeline
            row["folder_full_preview"] = folder_throughput(
                ckpt, folder, tmp / f"folder_out{r}_full", deepest, args.batch_size,
                ["--preview_width", "0"])
            rounds.append(row)
            print(f"round {r}: " + ", ".join(
                f"{k} {v:.2f}" + ("" if k == "model" else f" ({100 * v / row['model']:.0f} %)")
                for k, v in row.items()) + " frames/s", flush=True)
    median = {k: float(np.median([row[k] for row in rounds])) for k in rounds[0]}
    ratio = {k: float(np.median([row[k] / row["model"] for row in rounds])) for k in rounds[0]}
    print(f"load average {os.getloadavg()}; {args.model} model at {image_size[1]}x"
          f"{image_size[0]}, frames {hw[1]}x{hw[0]}, ROS {args.ros}, batch {args.batch_size}, "
          f"medians of {args.rounds} rounds (the ratio: the median of each round's ratio)")
    print(f"model calls alone: {median['model']:.2f} frames/s")
    for depth in args.pipeline_depths:
        print(f"pipeline_depth {depth}: bag {median[f'bag_{depth}']:.2f} frames/s "
              f"({100 * ratio[f'bag_{depth}']:.0f} % of the model calls), folder "
              f"{median[f'folder_{depth}']:.2f} frames/s ({100 * ratio[f'folder_{depth}']:.0f} %)")
    print(f"pipeline_depth {deepest}, folder with --preview_width 0 (preview panels at the "
          f"frames' {hw[1]} px): {median['folder_full_preview']:.2f} frames/s "
          f"({100 * ratio['folder_full_preview']:.0f} %)")
    model_fps = median["model"]
    bag_fps = {d: median[f"bag_{d}"] for d in args.pipeline_depths}
    folder_fps = {d: median[f"folder_{d}"] for d in args.pipeline_depths}
    full_preview_fps = median["folder_full_preview"]
    benchmarking.emit("bag_throughput", {
        "model": args.model, "model_size": list(image_size), "frame_size": list(hw),
        "ros": args.ros, "batch_size": args.batch_size, "frames": len(frames),
        "bag_frames_per_s": bag_fps, "folder_frames_per_s": folder_fps,
        "folder_full_preview_frames_per_s": full_preview_fps,
        "model_frames_per_s": model_fps, "ratios_to_model": ratio, "rounds": rounds})


def model_throughput(complete, metres, batch_size: int) -> float:
    """Frames per second of the model calls alone (preprocessing and upsampling included)."""
    start = time.perf_counter()
    for i in range(0, len(metres), batch_size):
        chunk = metres[i:i + batch_size]
        complete([m[0] for m in chunk], [m[1] for m in chunk])
    return len(metres) / (time.perf_counter() - start)


def write_folder(root: pathlib.Path, frames) -> pathlib.Path:
    """The frames as a camera recorder writes them: rgb/NNN.png (8-bit), depth/NNN.png (mm)."""
    import cv2  # noqa: PLC0415

    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True)
    for i, (rgb, depth) in enumerate(frames):
        cv2.imwrite(str(root / "rgb" / f"{i:03d}.png"), np.ascontiguousarray(rgb[..., ::-1]))
        cv2.imwrite(str(root / "depth" / f"{i:03d}.png"), depth)
    return root


def folder_throughput(ckpt, folder: pathlib.Path, out: pathlib.Path, depth: int,
                      batch_size: int, flags: list[str] | None = None) -> float:
    """Frames per second of one more frame through the predict command at ``depth`` (with
    the extra command-line ``flags``)."""
    import contextlib  # noqa: PLC0415
    import io  # noqa: PLC0415
    import shutil  # noqa: PLC0415

    from tdcnet_jax.commands import predict as predict_command  # noqa: PLC0415

    one = folder.with_name(folder.name + "_one")
    for sub in ("rgb", "depth"):
        (one / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(folder / sub / "000.png", one / sub / "000.png")
    predict_command.PIPELINE_DEPTH = depth
    seconds = {}
    for name, src in (("one", one), ("all", folder)):
        dst = out / name
        argv = ["--ckpt", str(ckpt), "--rgb", str(src / "rgb"), "--depth", str(src / "depth"),
                "--out", str(dst), "--depth_scale", "0.001", "--batch_size", str(batch_size),
                "--compile_cache", str(out.parent / "jax_cache"), *(flags or [])]
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            status = predict_command.main(argv)
        seconds[name] = time.perf_counter() - start
        assert status == 0, f"predict {argv} ended with status {status}"
    n = len(list((folder / "rgb").iterdir()))
    return (n - 1) / (seconds["all"] - seconds["one"])


if __name__ == "__main__":
    main()
