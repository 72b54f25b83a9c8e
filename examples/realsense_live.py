"""Live depth completion from an Intel RealSense camera (needs a camera and pyrealsense2).

    pip install -e ".[camera]"
    python examples/realsense_live.py --ckpt checkpoints/transcg_official --out live/ --frames 100
    python examples/realsense_live.py --backend openvino --precision int8 --ckpt exported

Streams colour (bgr8) and depth (z16) at 640 x 480, aligns depth to colour with ``rs.align``
(the model needs depth registered to the colour image), completes each frame with
``DepthCompleter`` using the device's own depth scale, and prints the latency; with ``--out``
every ``--save_every``-th frame is written as ``<n>.png`` (16-bit mm), ``<n>.npy`` (float32
metres) and ``<n>_preview.png``. :func:`frames_to_arrays` is the SDK -> arrays conversion.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from tdcnet_jax.data import camera


def _format_name(profile) -> str:
    """``rs.format.bgr8`` -> "bgr8" (pyrealsense2 prints formats as ``format.bgr8``)."""
    return str(profile.format()).rsplit(".", 1)[-1].lower()


def frames_to_arrays(frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An aligned ``rs.composite_frame`` -> (rgb (H, W, 3) uint8 R, G, B; depth (H, W) uint16
    in the device's units; K (3, 3) of the colour stream).

    ``frames`` needs ``get_color_frame()`` and ``get_depth_frame()``, each with ``get_data()``
    and ``get_profile()`` (``format()``; the colour one also
    ``as_video_stream_profile().get_intrinsics()`` with fx, fy, ppx, ppy, width, height).
    """
    color, depth = frames.get_color_frame(), frames.get_depth_frame()
    if not color or not depth:
        raise ValueError("realsense: the frameset lacks a colour or a depth frame")
    fmt = _format_name(color.get_profile())
    if fmt not in ("bgr8", "rgb8", "bgra8", "rgba8"):
        raise ValueError(f"realsense: colour format {fmt}; configure rs.format.bgr8 or rgb8")
    image = np.asanyarray(color.get_data())[..., :3]
    rgb = camera.to_rgb(image, "bgr" if fmt.startswith("bgr") else "rgb")
    if _format_name(depth.get_profile()) != "z16":
        raise ValueError("realsense: depth format is not z16")
    depth_units = np.asanyarray(depth.get_data()).astype(np.uint16, copy=True)
    if depth_units.shape != rgb.shape[:2]:
        raise ValueError(f"realsense: depth {depth_units.shape} and colour {rgb.shape[:2]} "
                         f"differ; align depth to colour (rs.align(rs.stream.color))")
    intr = color.get_profile().as_video_stream_profile().get_intrinsics()
    k, _ = camera.intrinsics_from_mapping(
        {key: getattr(intr, key) for key in ("fx", "fy", "ppx", "ppy", "width", "height")},
        "realsense colour intrinsics")
    return np.ascontiguousarray(rgb), depth_units, k


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--frames", type=int, default=0, help="stop after N frames (0: never)")
    parser.add_argument("--out", default=None, help="folder for saved frames")
    parser.add_argument("--save_every", type=int, default=10)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--backend", default="jax", choices=("jax", "openvino", "onnxruntime"),
                        help="jax: --ckpt a checkpoint; openvino / onnxruntime: an exported model "
                             "(python -m tdcnet_jax.export)")
    parser.add_argument("--precision", default=None, choices=("f32", "bf16", "int8"),
                        help="an exported model's precision (int8: export --int8's model, "
                             "--backend openvino)")
    args = parser.parse_args()
    if args.precision and args.backend == "jax":
        parser.error("--precision is an exported model's: give --backend openvino")
    try:
        import pyrealsense2 as rs  # noqa: PLC0415
    except ImportError:
        raise SystemExit("this example needs pyrealsense2: pip install -e '.[camera]'") from None
    from tdcnet_jax.data import preprocess  # noqa: PLC0415
    from tdcnet_jax.evaluation import visualize  # noqa: PLC0415
    from tdcnet_jax.predict import DepthCompleter  # noqa: PLC0415
    from tdcnet_jax.runtime import host_memory  # noqa: PLC0415

    host_memory.retain_freed_memory()
    completer = DepthCompleter.from_checkpoint(args.ckpt, backend=args.backend,
                                               precision=args.precision)  # None: the file's
    print(f"backend {completer.backend}, precision {completer.precision}", flush=True)
    out = pathlib.Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    pipeline, config = rs.pipeline(), rs.config()
    config.enable_stream(rs.stream.color, args.width, args.height, rs.format.bgr8, args.fps)
    config.enable_stream(rs.stream.depth, args.width, args.height, rs.format.z16, args.fps)
    try:
        profile = pipeline.start(config)
    except RuntimeError as e:
        raise SystemExit(f"realsense: cannot start the camera ({e}); is one connected?") from None
    scale = profile.get_device().first_depth_sensor().get_depth_scale()
    print(f"depth scale {scale:g} m per unit (from the device)")
    align = rs.align(rs.stream.color)
    n = 0
    try:
        while not args.frames or n < args.frames:
            rgb, depth, _ = frames_to_arrays(align.process(pipeline.wait_for_frames()))
            start = time.perf_counter()
            completed = completer(rgb, depth, depth_scale=scale)
            ms = 1000 * (time.perf_counter() - start)
            print(f"frame {n}: {ms:.0f} ms, completed {float(completed.min()):.3f}-"
                  f"{float(completed.max()):.3f} m", flush=True)
            if out is not None and n % args.save_every == 0:
                visualize.write_png(out / f"{n}.png", preprocess.metres_to_units(completed,
                                                                                 0.001))
                np.save(out / f"{n}.npy", completed.astype(np.float32))
                lo, hi = visualize.depth_range(completed)
                visualize.write_png(out / f"{n}_preview.png", visualize.side_by_side(
                    rgb, visualize.colorize_depth(depth * np.float32(scale), lo, hi),
                    visualize.colorize_depth(completed, lo, hi)))
            n += 1
    finally:
        pipeline.stop()


if __name__ == "__main__":
    main()
