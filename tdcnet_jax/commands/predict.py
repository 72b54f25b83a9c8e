"""The predict command line: ``python -m tdcnet_jax.predict`` (``main``).

    python -m tdcnet_jax.predict --ckpt DIR --rgb A.png --depth B.png --out C.png
    python -m tdcnet_jax.predict --ckpt DIR --rgb rgb/ --depth depth/ --out out/ \\
        --depth_scale l515 --intrinsics camera.json
    python -m tdcnet_jax.predict --ckpt DIR --bag recording.bag --out completed.bag
    python -m tdcnet_jax.predict --backend openvino --precision bf16 --ckpt exported/model.onnx \\
        --rgb A.png --depth B.png --out C.png
    python -m tdcnet_jax.predict --backend onnxruntime --ckpt exported --rgb A.png ...

Inputs as in ``tdcnet_jax.predict.frames``. Every input is read and checked before anything is
written; bad input ends with one ``error: ...`` line and exit status 2
(``tdcnet_jax.commands.cli``).

Outputs, beside ``--out``: ``C.png`` the completed depth as a 16-bit PNG in the input's units
(millimetres for float-metre input; values that do not fit 16 bits are written as 0),
``C_preview.png`` (``visualize.preview_figure``, each panel at most ``--preview_width`` pixels
wide, default the model's input width: titled panels RGB | raw depth | completed
depth | |completed - raw| where the raw depth is valid, the two depth panels on one colour range
with a colour bar in metres, the difference with its own, missing depth in grey), and ``C.ply`` a
coloured point cloud (metres, camera frame: x right, y down, z forward) when ``--intrinsics``
is given. With folders, frames are paired by file stem and the outputs are named after it;
progress is a bar on a terminal, a line per 10 % in a log, nothing with ``--quiet``.

``C.npy`` is the same depth as float32 metres; the ``.ply`` is nearest-upsampled, without
"flying pixels" between surfaces (``--clip`` keeps a depth range). The depth scale used is
printed with where it came from (``--depth_scale``, the ``--intrinsics`` camera file's
``depth_scale``, the RealSense model its ``name`` / ``camera_name`` names, or the default), and
NaN/inf depth pixels (read as missing) are counted in one line per frame. A model name sets the
scale of integer depth only: float depth (EXR, float .npy/.tiff) is metres unless
``--depth_scale`` or the file's ``depth_scale`` states a scale. A camera file's image size
(``width``/``height``, ...) that differs from the frames' is scaled to them when the aspect
ratio is the same (one line says so) and refused otherwise.

Folders and bags run as a pipeline (``predict.pipelined``, ``PIPELINE_DEPTH`` batches deep):
the next frames are read and the last ones written while the model runs, with the outputs,
order and lines of the one-at-a-time loop. A frame's files are written under temporary names
and renamed once all are, so an error leaves nothing of the frame it stopped at.
``--bag IN --out OUT``: a ROS 1 (.bag) or ROS 2 (folder) bag is completed into a new bag of
the same kind (``predict.ros_bags``; the ``[ros]`` extra). The compiled model is kept in JAX's
persistent compilation cache (``--compile_cache``, default ``$JAX_COMPILATION_CACHE_DIR`` or
``~/.cache/tdcnet_jax/jax_cache``): later runs with the same checkpoint and batch size load it.

``--backend openvino`` (every mode; the ``[openvino]`` extra, checked before anything is read):
``--ckpt`` is a model of ``python -m tdcnet_jax.export`` (the file, or its folder), run on the
CPU at ``--precision`` f32 (default), bf16 (AMX or AVX512-BF16 units) or int8 (``export
--int8``'s OpenVINO model, a folder's ``model_int8.xml``); with ``--backend jax`` a precision is
refused (the JAX model computes in the checkpoint's ``model.dtype``). ``--backend onnxruntime``
(the ``[onnxruntime]`` extra, or ``onnxruntime-gpu``) runs the .onnx model on TensorRT or CUDA
where installed, else the CPU, in f32 only. What ran (backend, provider, precision) is printed.

Top to bottom: ``PredictOptions`` (a typed field per flag) and ``parse_options``; the checks
made before any work (backend, frames, every output writable by a real write); the model; the
modes (frames, ``--bag``). The library (``tdcnet_jax.predict``) never gets the options.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import sys
from collections.abc import Sequence
from typing import Literal, get_args

import jax
import numpy as np

from tdcnet_jax import checkpoints, inference
from tdcnet_jax.commands import cli
from tdcnet_jax.data import camera, preprocess
from tdcnet_jax.evaluation import visualize
from tdcnet_jax.export import onnxruntime_runtime, openvino_runtime
from tdcnet_jax.predict import (
    EXPORTED_NAME,
    INT8_NAME,
    DepthCompleter,
    compile_cache,
    completer_options,
    exported_file,
    frame_files,
)
from tdcnet_jax.predict.frames import (
    Frame,
    InputError,
    check_depth_scale,
    fit_intrinsics,
    hw_text,
    parse_camera,
)
from tdcnet_jax.predict.pipelined import atomic_path, pipelined
from tdcnet_jax.runtime import host_memory, progress

Backend = Literal["jax", "openvino", "onnxruntime"]
Precision = Literal["f32", "bf16", "int8"]  # int8: the model of export --int8
PlyUpsampling = Literal["nearest", "edge_aware"]
OutEncoding = Literal["32FC1", "16UC1"]
BACKENDS: tuple[str, ...] = get_args(Backend)
RUNTIMES = {"openvino": openvino_runtime, "onnxruntime": onnxruntime_runtime}  # exported models
PRECISIONS: tuple[str, ...] = get_args(Precision)
PLY_UPSAMPLINGS: tuple[str, ...] = get_args(PlyUpsampling)
OUT_ENCODINGS: tuple[str, ...] = get_args(OutEncoding)
PIPELINE_DEPTH = 2  # batches read ahead of the model and written behind it (0: one at a time)
CHECKED_FRAMES_BYTES = 1 << 29  # frames the check pass keeps for the run, instead of re-reading


# ---- the options

@dataclasses.dataclass(frozen=True)
class PredictOptions:
    """The command's options, one field per flag (``parse_options``; defaults as the flags').

    --ckpt, --depth_scale, --intrinsics and --compile_cache keep the text as typed (quoted in
    messages; not only paths). --clip and --preview_range are parsed to (MIN, MAX) metres.
    """

    ckpt: str
    out: pathlib.Path
    # the model
    step: int | None = None
    backend: Backend = "jax"
    precision: Precision | None = None  # None: f32, said as "the default"
    compile_cache: str | None = None
    batch_size: int = 1
    # the frames (--rgb and --depth: files or folders), or a bag
    rgb: pathlib.Path | None = None
    depth: pathlib.Path | None = None
    mask: pathlib.Path | None = None
    bag: pathlib.Path | None = None
    bgr: bool = False
    depth_scale: str | None = None
    intrinsics: str | None = None
    compose: str = inference.DEFAULT_COMPOSE  # inference.COMPOSE_RULES
    # the outputs
    clip: tuple[float, float] | None = None  # metres
    ply_upsampling: PlyUpsampling = "nearest"
    preview_range: tuple[float, float] | None = None  # metres
    preview_width: int | None = None  # pixels per panel; None: the model's input width
    quiet: bool = False
    # --bag mode
    color_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None
    tolerance: float = 0.02  # seconds
    out_topic: str | None = None
    out_encoding: OutEncoding = "32FC1"
    copy_input: bool = False

    @property
    def color_order(self) -> str:
        return "bgr" if self.bgr else "rgb"


def parse_options(argv: Sequence[str] | None) -> PredictOptions:
    """The options of the command line; wrong use ends with one ``error:`` line (status 2)."""
    parser = cli.ArgumentParser(
        prog="python -m tdcnet_jax.predict",
        description="Complete the depth of RGB-D frames with a TDCNet checkpoint. Writes the "
                    "completed depth as a 16-bit PNG in the input's units (mm for float-metre "
                    "input), a colourised preview beside it and, with --intrinsics, a .ply.")
    parser.add_argument("--ckpt", required=True,
                        help="model checkpoint, checkpoints/ folder or training workdir; with "
                             "--backend openvino or onnxruntime the exported model (.onnx file "
                             "or a folder holding model.onnx)")
    parser.add_argument("--step", type=int, default=None,
                        help="training step (default: the run's best by validation RMSE, else the "
                             "latest; --backend jax)")
    parser.add_argument("--backend", default="jax", choices=BACKENDS,
                        help="jax (default): the checkpoint run by JAX; openvino: a model "
                             "exported by python -m tdcnet_jax.export, run by OpenVINO on the "
                             "CPU (needs the [openvino] extra); onnxruntime: the same exported "
                             "model run by ONNX Runtime, on its TensorRT or CUDA provider where "
                             "installed (onnxruntime-gpu), else the CPU (the [onnxruntime] "
                             "extra), f32 only")
    parser.add_argument("--precision", default=None, choices=PRECISIONS,
                        help="the exported model's precision: f32 (default, the JAX model's "
                             "numbers), bf16 (--backend openvino: the CPU's bf16 units, AMX or "
                             "AVX512-BF16) or int8 (--backend openvino: the model of export "
                             "--int8, a folder's model_int8.xml)")
    parser.add_argument("--rgb", help="colour image (8-bit, 3 channels) or folder")
    parser.add_argument("--depth",
                        help="raw depth registered to the colour image: 16-bit PNG in sensor "
                             "units, .npy (integers in sensor units or floats in metres) or .exr "
                             "(float metres, R channel), or a folder of them (paired with --rgb "
                             "by file name); NaN/inf = missing")
    parser.add_argument("--bag", default=None,
                        help="a ROS 1 .bag file or ROS 2 bag folder with colour and depth "
                             "images, instead of --rgb/--depth: --out is then the new bag")
    parser.add_argument("--out", required=True,
                        help="output .png (or a folder for folders; the output bag for --bag)")
    parser.add_argument("--bgr", action="store_true",
                        help="the colour images hold B, G, R in their R, G, B channels")
    parser.add_argument("--depth_scale", default=None,
                        help="metres per depth unit (RealSense get_depth_scale()) or a "
                             "RealSense model: 0.001 or d435 for mm (default for integer depth), "
                             "0.0001 or d405, 0.00025 or l515; float depth is read as metres "
                             "unless given")
    parser.add_argument("--intrinsics", default=None,
                        help="fx,fy,cx,cy in pixels at the frames' resolution, or a .npy 3x3, or "
                             "a .json/.yaml camera file (pyrealsense2 keys, ROS CameraInfo, "
                             "Open3D intrinsic_matrix; may hold depth_scale, name and the image "
                             "size, K is scaled to frames of another size and the same aspect): "
                             "also write a .ply")
    parser.add_argument("--clip", default=None,
                        help="MIN,MAX metres: the .ply keeps only points in this depth range")
    parser.add_argument("--ply_upsampling", default="nearest", choices=PLY_UPSAMPLINGS,
                        help="model size -> frame size for the .ply (never blends two surfaces)")
    parser.add_argument("--compile_cache", default=None,
                        help="folder of JAX's persistent compilation cache, --backend jax "
                             "(default $JAX_COMPILATION_CACHE_DIR or "
                             "~/.cache/tdcnet_jax/jax_cache; 'none' to disable)")
    bag = parser.add_argument_group("--bag mode (tdcnet_jax.predict.ros_bags)")
    bag.add_argument("--color_topic", default=None)
    bag.add_argument("--depth_topic", default=None)
    bag.add_argument("--info_topic", default=None)
    bag.add_argument("--tolerance", type=float, default=0.02,
                     help="seconds between paired colour and depth stamps")
    bag.add_argument("--out_topic", default=None,
                     help="default <ns>/completed_depth/image_raw beside the depth topic")
    bag.add_argument("--out_encoding", default="32FC1", choices=OUT_ENCODINGS,
                     help="32FC1 metres (NaN = none) or 16UC1 millimetres (0 = none)")
    bag.add_argument("--copy_input", action="store_true",
                     help="also copy every input message into the output bag")
    parser.add_argument("--compose", default=None, choices=inference.COMPOSE_RULES,
                        help="the output from the model's and the measured depth: 'agreeing' "
                             "(default) keeps the measured depth where it is valid and agrees "
                             "with the model, 'measured' wherever it is valid, 'model' the "
                             "network's output alone (the official code's)")
    parser.add_argument("--keep_measured", action="store_true",
                        help="the same as --compose measured")
    parser.add_argument("--mask", default=None,
                        help="image (or folder) non-zero where the prediction must be used, "
                             "e.g. the transparent objects (not with --compose model)")
    parser.add_argument("--batch_size", type=int, default=1, help="frames per model call")
    parser.add_argument("--preview_range", default=None,
                        help="MIN,MAX metres of the preview's depth colours (default: per "
                             "frame, the 2nd-98th percentiles of the raw and completed depth, "
                             "widened to whole centimetres)")
    parser.add_argument("--preview_width", type=int, default=None,
                        help="pixels per preview panel, for wider frames (default: the model's "
                             "input width, where the depth is completed; 0: the frame's)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar or progress lines (the per-frame lines stay)")
    args = parser.parse_args(argv)
    if args.bag is None and (args.rgb is None or args.depth is None):
        parser.error("give --rgb and --depth (or --bag)")
    if args.bag is not None and (args.rgb or args.depth or args.mask):
        parser.error("--bag replaces --rgb, --depth and --mask")
    if args.keep_measured and args.compose not in (None, "measured"):
        parser.error(f"--keep_measured is --compose measured, not --compose {args.compose}")
    compose = "measured" if args.keep_measured else (args.compose or inference.DEFAULT_COMPOSE)
    if args.mask and compose == "model":
        parser.error("--mask marks where the measured depth is overridden: --compose model "
                     "uses the prediction everywhere")
    for flag, value, low in (("--batch_size", args.batch_size, 1),
                             ("--preview_width", args.preview_width or 0, 0)):
        if value < low:
            parser.error(f"{flag} {value}: expected >= {low}")
    if args.backend == "jax" and args.precision is not None:
        parser.error(f"--precision {args.precision} is an exported model's precision: give it "
                     f"with --backend openvino or onnxruntime (the JAX backend computes in the "
                     f"checkpoint's model.dtype)")
    if args.backend == "onnxruntime" and args.precision not in (None, "f32"):
        parser.error(f"--precision {args.precision}: --backend onnxruntime runs f32 only; "
                     f"--backend openvino runs {args.precision}")
    if args.backend != "jax" and args.step is not None:
        parser.error(f"--step picks a training step of a JAX checkpoint; an exported model "
                     f"(--backend {args.backend}) holds one set of weights")
    return PredictOptions(
        ckpt=args.ckpt, out=pathlib.Path(args.out), step=args.step, backend=args.backend,
        precision=args.precision, compile_cache=args.compile_cache, batch_size=args.batch_size,
        rgb=_path(args.rgb), depth=_path(args.depth),
        mask=pathlib.Path(args.mask) if args.mask else None, bag=_path(args.bag),
        bgr=args.bgr, depth_scale=args.depth_scale, intrinsics=args.intrinsics,
        compose=compose,
        clip=_metres_range("--clip", args.clip, non_negative=True),
        ply_upsampling=args.ply_upsampling,
        preview_range=_metres_range("--preview_range", args.preview_range, non_negative=False),
        preview_width=args.preview_width, quiet=args.quiet, color_topic=args.color_topic,
        depth_topic=args.depth_topic, info_topic=args.info_topic, tolerance=args.tolerance,
        out_topic=args.out_topic, out_encoding=args.out_encoding, copy_input=args.copy_input)


def _path(text: str | None) -> pathlib.Path | None:
    return None if text is None else pathlib.Path(text)


def _metres_range(flag: str, text: str | None, *,
                  non_negative: bool) -> tuple[float, float] | None:
    """``MIN,MAX`` in metres from ``flag``'s text (None if not given), InputError otherwise."""
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected MIN,MAX in metres") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and (lo >= 0 or not non_negative) and hi > lo):
        bound = "0 <= MIN < MAX" if non_negative else "MIN < MAX"
        raise InputError(f"{flag} {text!r}: expected finite {bound} in metres")
    return lo, hi


# ---- the checks before any work: the backend, the frames to read, every output

def check_backend(backend: Backend, ckpt: str, precision: Precision | None = None) -> None:
    """What --backend needs, before any input is read: its runtime installed and --ckpt an
    exported model; jax: --ckpt not an .onnx file (a folder may hold both)."""
    exported = _exported_file(ckpt, precision)
    if backend == "jax":
        if exported is not None and not pathlib.Path(ckpt).is_dir():
            raise InputError(f"--ckpt {ckpt}: an exported model; run it with --backend "
                             f"openvino (or onnxruntime), or give the checkpoint it came from")
        return
    runtime = RUNTIMES[backend]
    if not runtime.available():
        raise InputError(runtime.MISSING)
    if exported is not None and exported.suffix.lower() == ".xml" and backend != "openvino":
        raise InputError(f"--ckpt {ckpt}: an OpenVINO model ({exported.name}); run it with "
                         f"--backend openvino")
    if exported is None:
        path = pathlib.Path(ckpt)
        name = INT8_NAME if precision == "int8" else EXPORTED_NAME
        what = (f"no {name} in this folder" if path.is_dir() else
                "not an .onnx or OpenVINO .xml file" if path.exists() else
                "no such file or folder")
        raise InputError(f"--ckpt {ckpt}: {what}; --backend {backend} runs a model "
                         f"exported by python -m tdcnet_jax.export --ckpt CHECKPOINT --out "
                         f"exported/{EXPORTED_NAME}"
                         + (" --int8 --calibration SPEC" if precision == "int8" else ""))


def _exported_file(ckpt: str, precision: Precision | None = None) -> pathlib.Path | None:
    """The .onnx / OpenVINO .xml file ``ckpt`` names (or its folder holds), or None."""
    file = exported_file(ckpt, precision)
    return file if file.is_file() and file.suffix.lower() in (".onnx", ".xml") else None


def check_bag_output(src: pathlib.Path, dst: pathlib.Path) -> None:
    """The output bag: new, of the input's kind, in a folder proven writable by a real write."""
    from tdcnet_jax.predict import ros_bags  # noqa: PLC0415 (the [ros] extra, --bag only)

    ros_bags.check_output(src, dst)
    problem = cli.output_folder_problem(dst.parent)
    if problem:
        raise InputError(f"--out: {problem}")


# ---- the model

def load_completer(backend: Backend, ckpt: str, step: int | None,
                   precision: Precision | None) -> DepthCompleter:
    """The model --backend names (``check_backend`` first); reads it, compiles nothing."""
    if backend == "jax":
        return DepthCompleter.from_checkpoint(ckpt, step)
    try:
        return DepthCompleter.from_checkpoint(_exported_file(ckpt, precision), backend=backend,
                                              precision=precision)
    except (FileNotFoundError, ValueError) as e:  # the runtimes' one-line messages
        raise InputError(str(e)) from None


def _warm(completer: DepthCompleter, batch_size: int, precision: Precision | None, ckpt: str,
          cache: pathlib.Path | None) -> None:
    """Compiles the model for the batch size, then says which backend and precision run
    (``precision``: the --precision asked, None for the default)."""
    if completer.backend == "jax":
        with compile_cache.announce(lambda line: print(line, flush=True), cache):
            completer.warmup((batch_size,))
        print(f"backend jax on {jax.default_backend()}, precision {completer.precision} (the "
              f"checkpoint's model.dtype)", flush=True)
        return
    completer.warmup((batch_size,))
    ran = completer.precision
    asked = precision or ("int8" if ran == "int8" else "f32")  # None: the file's own
    source = f"--precision {precision}" if precision else "the default"
    if completer.backend == "onnxruntime":
        main, *fallback = completer.providers
        also = f", falling back to {', '.join(fallback)}" if fallback else ""
        print(f"backend onnxruntime on {main}, precision {ran} ({source}{also}; "
              f"{_exported_file(ckpt, precision)})", flush=True)
        return
    note = "" if ran == asked else f"; {asked} asked, this CPU has no {asked} units"
    print(f"backend openvino on the CPU, precision {ran} ({source}{note}; "
          f"{_exported_file(ckpt, precision)})", flush=True)


# ---- the modes: frames (a file each, or folders), then --bag

def run(options: PredictOptions) -> None:
    """Validates every input, then completes and writes every frame (InputError on bad input)."""
    check_backend(options.backend, options.ckpt, options.precision)
    cache = None
    if options.backend == "jax":
        cache = compile_cache.enable(compile_cache.resolve_dir(options.compile_cache))
    (run_bag if options.bag is not None else run_frames)(options, cache)


def run_frames(options: PredictOptions, cache: pathlib.Path | None) -> None:
    """--rgb and --depth files or folders: every frame is read and checked, every output
    checked writable, then the model runs and each frame's outputs are written."""
    completer = None
    if options.backend == "jax":  # only the config: inputs are checked before the weights load
        data = completer_options(checkpoints.load_config(options.ckpt, options.step),
                                 options.ckpt)
        depth_range = (data["depth_min"], data["depth_max"])
    else:  # the range is in the exported file
        completer = load_completer(options.backend, options.ckpt, options.step,
                                   options.precision)
        depth_range = completer.depth_range
    cam = parse_camera(options.intrinsics) if options.intrinsics else None
    scales = frame_files.scales_for(options.depth_scale, options.intrinsics, cam)
    jobs = frame_files.plan_jobs(options.rgb, options.depth, options.out, options.mask)
    frame_files.check_outputs(jobs, cam is not None)
    ks: dict[tuple[int, int], np.ndarray] = {}  # K at each frame size
    notes, checked, kept_bytes = [], {}, 0
    for i, job in enumerate(jobs):  # every frame is read and checked before anything is written
        frame, source = frame_files.load_frame(job, scales, depth_range, options.color_order)
        if kept_bytes + frame.nbytes <= CHECKED_FRAMES_BYTES:  # read once, not twice
            checked[i], kept_bytes = (frame, source), kept_bytes + frame.nbytes
        if cam is not None and frame.hw not in ks:
            ks[frame.hw], note = fit_intrinsics(cam, frame.hw, str(job.rgb))
            notes += [note] if note else []
    for note in notes:  # after the checks: wrong input ends with its one error line alone
        print(note)

    if completer is None:
        completer = load_completer(options.backend, options.ckpt, options.step,
                                   options.precision)
    jobs[0].out.parent.mkdir(parents=True, exist_ok=True)
    _warm(completer, options.batch_size, options.precision, options.ckpt, cache)
    said: set = set()
    batch_size, compose = options.batch_size, options.compose
    panel_width = (completer.image_size[1] if options.preview_width is None
                   else options.preview_width)

    def read(chunk: list[tuple[int, frame_files.Job]]) -> tuple[list, list[tuple[Frame, str]]]:
        return [job for _, job in chunk], [
            checked.pop(i, None) or frame_files.load_frame(job, scales, depth_range,
                                                           options.color_order)
            for i, job in chunk]

    def compute(read_: tuple[list, list[tuple[Frame, str]]]) -> tuple[list, list, list]:
        chunk, loaded = read_
        return chunk, loaded, completer.predict_frames([f for f, _ in loaded], batch_size)

    def write(done: tuple[list, list, list]) -> None:
        for job, (frame, source), p in zip(*done):
            _say_scale(frame, source, said)
            if frame.nonfinite:
                print(f"{job.depth}: {frame.nonfinite} NaN/inf pixels read as missing depth")
            depth = completer.finish(frame, p, compose)
            cloud = None
            if cam is not None:
                cloud = camera.point_cloud(
                    completer.finish(frame, p, compose, options.ply_upsampling),
                    frame.rgb, ks[frame.hw], options.clip)
            write_outputs(job, frame, depth, options.preview_range, cloud, panel_width)
            bar.write(f"{job.out}  ({hw_text(frame.hw)}, completed depth "
                      f"{float(depth.min()):.3f}-{float(depth.max()):.3f} m)")
            bar.update(1)

    # (no bar over the checks above: wrong input must end with its one error line alone)
    with progress.bar(total=len(jobs), desc="predict", unit="frame",
                      quiet=True if len(jobs) == 1 else None) as bar:
        # the next batch is read and the last one written while the model runs
        numbered = list(enumerate(jobs))
        pipelined([numbered[i:i + batch_size] for i in range(0, len(jobs), batch_size)],
                  read, compute, write, depth=PIPELINE_DEPTH)


def _say_scale(frame: Frame, source: str, said: set) -> None:
    if frame.unit == frame.scale:
        text = f"depth scale {frame.scale:g} m per unit ({source})"
    else:
        text = "depth scale 1 (float depth: metres)"
    if text not in said:
        said.add(text)
        print(text)


def write_outputs(job: frame_files.Job, frame: Frame, completed: np.ndarray,
                  preview_range: tuple[float, float] | None,
                  cloud: tuple[np.ndarray, np.ndarray] | None = None,
                  panel_width: int | None = None) -> dict:
    """Writes the frame's outputs; returns the preview's metadata (``preview_figure``, its
    panels at most ``panel_width`` pixels wide; None or 0: the frame's width).

    Each file is written under a temporary name beside it, and all are renamed once every one
    is written: an error leaves none of this frame's outputs (nor a partial file)."""
    with contextlib.ExitStack() as files:
        def tmp(path: pathlib.Path) -> pathlib.Path:
            return files.enter_context(atomic_path(path))

        visualize.write_png(tmp(job.out), preprocess.metres_to_units(completed, frame.unit))
        np.save(tmp(job.npy), completed.astype(np.float32))
        preview, info = visualize.preview_figure(frame.rgb, frame.depth, completed,
                                                 preview_range, panel_width=panel_width or None)
        visualize.write_png(tmp(job.preview), preview)
        if cloud is not None:
            camera.write_ply(tmp(job.ply), *cloud)
    return info


def run_bag(options: PredictOptions, cache: pathlib.Path | None) -> None:
    """--bag mode: completes the bag into a new bag of the same kind."""
    from tdcnet_jax.predict import ros_bags  # noqa: PLC0415

    scale = (check_depth_scale(options.depth_scale, "--depth_scale")
             if options.depth_scale is not None else None)
    src, dst = options.bag, options.out
    check_bag_output(src, dst)
    completer = load_completer(options.backend, options.ckpt, options.step, options.precision)
    _warm(completer, options.batch_size, options.precision, options.ckpt, cache)
    print(f"depth scale of 16-bit depth: {scale or ros_bags.DEFAULT_MM:g} m per unit ("
          + ("from --depth_scale" if scale else "REP 118 millimetres; pass --depth_scale "
             "if the driver differs") + "); 32FC1 depth is metres")

    def complete(rgbs, depths):
        return completer(list(rgbs), list(depths), batch_size=options.batch_size,
                         compose=options.compose)

    try:
        summary = ros_bags.complete_bag(
            complete, src, dst, color_topic=options.color_topic,
            depth_topic=options.depth_topic, info_topic=options.info_topic,
            tolerance_s=options.tolerance, out_topic=options.out_topic,
            out_encoding=options.out_encoding, copy_input=options.copy_input,
            depth_scale=scale, batch_size=options.batch_size, pipeline_depth=PIPELINE_DEPTH)
    except ros_bags.BagError as e:
        raise InputError(str(e)) from None
    if summary.missing_pixels:
        print(f"{src}: {summary.missing_pixels} NaN/inf depth pixels read as missing depth")
    print(f"{dst}: {summary.pairs} completed depth messages on {summary.out_topic} "
          f"({summary.frames_per_second:.2f} frames/s)")


def _main(argv: Sequence[str] | None) -> None:
    options = parse_options(argv)
    host_memory.retain_freed_memory()
    with progress.quiet_if(options.quiet):
        run(options)


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status (2 on bad input, with one line on stderr)."""
    return cli.run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
