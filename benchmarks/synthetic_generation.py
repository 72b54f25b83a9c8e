"""Time of the synthetic dataset: per-view rendering, raw scene generation, the TFDS build.

    python benchmarks/synthetic_generation.py [--num_scenes 300] [--workers 1 2] [--build]

Prints, for each worker count, the wall time of ``generate_raw`` (scenes in the TransCG layout)
and its size on disk; with --build also the time of ``synthetic.prepare`` (generation + the
TransCG builder writing ArrayRecords) into a fresh folder. Figures depend on how busy the cores
are; the load average is printed alongside. The last line is the JSON line of
``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``synthetic_generation``) with these figures.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np

from tdcnet_jax.data.synthetic import render as sr
from tdcnet_jax.data.synthetic import scenes as sc
from tdcnet_jax.data.synthetic import sensor as ss
from tdcnet_jax.runtime import benchmarking


def _size_mb(folder: pathlib.Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num_scenes", type=int, default=300)
    parser.add_argument("--perspectives", type=int, default=1)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--build", action="store_true", help="also time synthetic.prepare")
    args = parser.parse_args()
    print(f"cores available: {sc.available_cores()}, load average: {os.getloadavg()}")

    rng = np.random.default_rng(0)
    views = [(s, sc.sample_rig_pose(rng, s)) for s in (sc.sample_scene(rng) for _ in range(10))]
    cpu, wall = time.process_time(), time.perf_counter()
    for scene, rig in views:
        sr.render(scene, sc.sensor_camera(ss.D435, *rig, (240, 320)))
    figures = {"num_scenes": args.num_scenes, "perspectives": args.perspectives,
               "cores_available": sc.available_cores(),
               "render_ms_per_view_wall": (time.perf_counter() - wall) / len(views) * 1e3,
               "render_ms_per_view_cpu": (time.process_time() - cpu) / len(views) * 1e3,
               "generate_raw": []}
    print(f"render 240x320: {figures['render_ms_per_view_wall']:.0f} ms/view wall, "
          f"{figures['render_ms_per_view_cpu']:.0f} ms/view CPU")

    config = sc.GeneratorConfig(num_scenes=args.num_scenes, perspectives=args.perspectives)
    with tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            out = pathlib.Path(tmp) / f"raw_w{workers}"
            start = time.perf_counter()
            meta = sc.generate_raw(out, config, workers=workers)
            seconds = time.perf_counter() - start
            row = {"workers": workers, "seconds": seconds,
                   "ms_per_scene": seconds / args.num_scenes * 1e3,
                   "train_samples": meta["train_samples"], "test_samples": meta["test_samples"],
                   "mib": _size_mb(out), "load_average": os.getloadavg()[0]}
            figures["generate_raw"].append(row)
            print(f"generate_raw {args.num_scenes} scenes, workers={workers}: {seconds:.1f} s "
                  f"({row['ms_per_scene']:.0f} ms/scene), "
                  f"{meta['train_samples']} train + {meta['test_samples']} test samples, "
                  f"{row['mib']:.0f} MiB; load average {row['load_average']:.1f}")
            shutil.rmtree(out)
        if args.build:
            from tdcnet_jax.data import synthetic  # noqa: PLC0415

            start = time.perf_counter()
            path = synthetic.prepare(pathlib.Path(tmp) / "tfds", num_scenes=args.num_scenes,
                                     perspectives=args.perspectives,
                                     workers=max(args.workers))
            seconds = time.perf_counter() - start
            figures["prepare"] = {"workers": max(args.workers), "seconds": seconds,
                                  "mib": _size_mb(path), "load_average": os.getloadavg()[0]}
            print(f"synthetic.prepare {args.num_scenes} scenes (generate + TFDS build): "
                  f"{seconds:.1f} s, dataset {figures['prepare']['mib']:.0f} MiB; "
                  f"load average {figures['prepare']['load_average']:.1f}")
    benchmarking.emit("synthetic_generation", figures)


if __name__ == "__main__":
    main()
