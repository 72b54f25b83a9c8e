"""Input-pipeline throughput: samples/s at 320x240 with augmentation, native vs resized storage.

Writes synthetic 1280 x 720 frames in the TransCG layout to a temporary folder (smooth colour
fields with sensor-like noise, so PNG sizes are of the order of real frames), prepares them as
``transcg/native`` and ``transcg/resized``, and times the training loader (flips + RGB jitter and
noise with p 0.8, optionally the depth augmentation) over ``--workers`` grain processes. Prints
samples/s and the train steps/s of batch ``--batch_size`` that this feeds; the last line is the
JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``input_pipeline``) with these
figures.

    python benchmarks/input_pipeline.py [--frames 48] [--batches 12] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import cv2
import numpy as np

from tdcnet_jax.configs.default import get_config
from tdcnet_jax.data import layouts, pipeline, prepare
from tdcnet_jax.runtime import benchmarking

NATIVE_HW = (720, 1280)


def synthetic_frame(rng: np.random.Generator, unit: int):
    h, w = NATIVE_HW
    coarse = rng.uniform(0, 255, (9, 16, 3)).astype(np.float32)
    rgb = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    rgb = np.clip(rgb + rng.normal(0, 4, (h, w, 3)), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    metres = 0.6 + 0.4 * yy / h + 0.1 * np.sin(xx / 97.0)
    mask = np.zeros((h, w), np.uint8)
    for _ in range(3):
        centre = (int(rng.integers(200, w - 200)), int(rng.integers(150, h - 150)))
        axes = (int(rng.integers(40, 160)), int(rng.integers(40, 160)))
        cv2.ellipse(mask, centre, axes, float(rng.integers(0, 180)), 0, 360, 1, -1)
    gt = np.round((metres + rng.normal(0, 0.001, (h, w))) * unit).astype(np.uint16)
    raw = np.where(mask > 0, 0, gt + rng.normal(0, 3, (h, w))).clip(0, 65535).astype(np.uint16)
    raw[rng.random((h, w)) < 0.05] = 0  # sensor dropouts
    return rgb, raw, gt, mask.astype(bool)


def write_dataset(root: pathlib.Path, frames: int) -> None:
    rng = np.random.default_rng(0)
    k = np.array([[910.0, 0, 640.0], [0, 910.0, 360.0], [0, 0, 1]])
    layouts.write_transcg_intrinsics(root, 1, k)
    layouts.write_transcg_intrinsics(root, 2, k)
    per_scene = 8
    scenes = {}
    for i in range(frames):
        scene, view = 1 + i // per_scene, i % per_scene
        camera = 1 + view % 2
        info = scenes.setdefault(scene, {"split": "train", "D435": [], "L515": []})
        info["D435" if camera == 1 else "L515"].append(view)
        rgb, raw, gt, mask = synthetic_frame(rng, 1000 if camera == 1 else 4000)
        layouts.write_transcg_frame(root, scene, view, camera, rgb=rgb, depth=raw, depth_gt=gt,
                                    mask=mask)
    layouts.write_transcg_metadata(root, scenes)


def folder_mb(path: pathlib.Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def time_loader(data_dir: str, store_resized: bool, args) -> float:
    cfg = get_config().data
    cfg.data_dir = data_dir
    cfg.store_resized = store_resized
    cfg.val_fraction = 0.0
    cfg.num_workers = args.workers
    cfg.use_aug = True
    cfg.use_depth_aug = args.depth_aug
    loader = pipeline.make_train_loader(cfg, args.batch_size, 0, num_epochs=1000,
                                        process_index=0, process_count=1)
    last = {}

    def next_batch():
        last["batch"] = next(loader)

    # Warm-up: worker start-up and the first batches.
    timing = benchmarking.time_calls(next_batch, args.warmup, args.batches)
    loader.close()
    assert last["batch"]["rgb"].shape == (args.batch_size, 240, 320, 3)
    return args.batches * args.batch_size / timing.total


def per_sample_ms(data_dir: str, config: str, n: int) -> tuple[float, float]:
    """Single-process ms per sample: (read + decode, preprocess with augmentation)."""
    import tensorflow_datasets as tfds  # noqa: PLC0415

    from tdcnet_jax.data import preprocess  # noqa: PLC0415

    source = tfds.data_source(f"transcg/{config}", split="train", data_dir=data_dir)
    n = min(n, len(source))
    start = time.perf_counter()
    examples = [source[i] for i in range(n)]
    read = time.perf_counter() - start
    cfg = preprocess.ProcessConfig(augment=True, rgb_aug_prob=0.8)
    start = time.perf_counter()
    for i, ex in enumerate(examples):
        preprocess.process_example(ex, cfg, preprocess.sample_rng(0, 0, 0, i))
    return 1000 * read / n, 1000 * (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--batches", type=int, default=12, help="timed batches per storage")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--depth_aug", action="store_true", help="also the depth augmentation")
    args = parser.parse_args()
    figures = {"frames": args.frames, "batch_size": args.batch_size, "workers": args.workers,
               "depth_aug": args.depth_aug, "prepare": {}, "per_sample_ms": {},
               "loader_samples_per_s": {}, "loader_train_steps_per_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        t = time.perf_counter()
        write_dataset(tmp / "src", args.frames)
        figures["write_s"] = time.perf_counter() - t
        figures["source_mb_per_frame"] = folder_mb(tmp / "src") / args.frames
        print(f"wrote {args.frames} frames of 1280x720 ({figures['source_mb_per_frame']:.2f}"
              f" MB/frame on disk) in {figures['write_s']:.1f} s")
        for config in ("native", "resized"):
            t = time.perf_counter()
            prepare.prepare("transcg", manual_dir=tmp / "src", data_dir=tmp / "tfds",
                            config=config, num_threads=2)
            seconds = time.perf_counter() - t
            size = folder_mb(tmp / "tfds" / "transcg" / config) / args.frames
            figures["prepare"][config] = {"seconds": seconds, "mb_per_example": size}
            print(f"prepared transcg/{config}: {seconds:.1f} s, {size:.2f} MB/example")
        for config in ("native", "resized"):
            read, process = per_sample_ms(str(tmp / "tfds"), config, 16)
            figures["per_sample_ms"][config] = {"read_decode": read, "preprocess_augment": process}
            print(f"one process, per sample from {config:7s}: read + decode {read:5.1f} ms, "
                  f"preprocess + augment {process:5.1f} ms")
        print(f"loader: batch {args.batch_size}, {args.workers} worker processes, flips + RGB "
              f"jitter/noise (p 0.8){' + depth augmentation' if args.depth_aug else ''}, "
              f"output 240x320")
        for config, resized in (("native 1280x720", False), ("resized 320x240", True)):
            rate = time_loader(str(tmp / "tfds"), resized, args)
            storage = "resized" if resized else "native"
            figures["loader_samples_per_s"][storage] = rate
            figures["loader_train_steps_per_s"][storage] = rate / args.batch_size
            print(f"  from {config:16s}: {rate:7.1f} samples/s = {rate / args.batch_size:5.2f}"
                  f" train steps/s of batch {args.batch_size}")
        print(f"load average (1, 5, 15 min) at the end: {os.getloadavg()}, "
              f"{os.cpu_count()} CPUs")
    benchmarking.emit("input_pipeline", figures)


if __name__ == "__main__":
    main()
