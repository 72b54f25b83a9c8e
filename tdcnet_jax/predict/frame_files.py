"""Frames as files: the jobs of the predict command (one frame, or folders paired by file stem),
each checked before anything runs, and read with the depth scale that applies to it.

    jobs = plan_jobs(rgb, depth, out, mask)     # InputError naming the file or folder
    check_outputs(jobs, with_ply=True)           # nothing overwritten, every folder writable
    frame, source = load_frame(jobs[0], scales_for(depth_scale, intrinsics, cam), (0.0, 10.0))
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

import numpy as np

from tdcnet_jax.data import camera
from tdcnet_jax.predict.frames import (
    DEPTH_SUFFIXES,
    MASK_SUFFIXES,
    RGB_SUFFIXES,
    Frame,
    InputError,
    check_depth_scale,
    prepare_frame,
    read_image,
)
from tdcnet_jax.runtime.output_folder import output_folder_problem

PREVIEW_SUFFIX = "_preview.png"


@dataclasses.dataclass(frozen=True)
class Job:
    """The files of one frame: inputs and the outputs it will write."""

    rgb: pathlib.Path
    depth: pathlib.Path
    mask: pathlib.Path | None
    out: pathlib.Path

    @property
    def preview(self) -> pathlib.Path:
        return self.out.with_name(self.out.stem + PREVIEW_SUFFIX)

    @property
    def ply(self) -> pathlib.Path:
        return self.out.with_suffix(".ply")

    @property
    def npy(self) -> pathlib.Path:
        return self.out.with_suffix(".npy")


def plan_jobs(rgb: pathlib.Path, depth: pathlib.Path, out: pathlib.Path,
              mask: pathlib.Path | None) -> list[Job]:
    """The frames to process: one file each, or folders paired by file stem."""
    for p, what in ((rgb, "--rgb"), (depth, "--depth"), (mask, "--mask")):
        if p is not None and not p.exists():
            raise InputError(f"{p}: no such file or folder; check the {what} path")
    if rgb.is_dir() != depth.is_dir() or (mask is not None and mask.is_dir() != rgb.is_dir()):
        raise InputError(f"{rgb}, {depth}: give --rgb, --depth (and --mask) either all as "
                         f"files or all as folders")
    if not rgb.is_dir():
        if out.is_dir():
            out = out / (rgb.stem + ".png")
        elif out.suffix.lower() != ".png":
            raise InputError(f"{out}: the output must be a .png file (or an existing folder)")
        if not out.parent.is_dir():
            raise InputError(f"{out}: folder {out.parent} does not exist; create it first")
        return [Job(rgb, depth, mask, out)]
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; with --rgb and --depth folders "
                         f"--out is a folder")
    rgbs = _by_stem(rgb, RGB_SUFFIXES, "rgb")
    depths = _by_stem(depth, DEPTH_SUFFIXES, "depth")
    masks = _by_stem(mask, MASK_SUFFIXES, "mask") if mask is not None else {}
    for stem, p in list(rgbs.items()) + list(masks.items()):
        if stem not in depths:
            raise InputError(f"{p}: no depth file {stem}.* in {depth}; frames are paired by "
                             f"file name")
    for stem, p in depths.items():
        if stem not in rgbs:
            raise InputError(f"{p}: no rgb file {stem}.* in {rgb}; frames are paired by "
                             f"file name")
    if mask is not None:
        for stem, p in rgbs.items():
            if stem not in masks:
                raise InputError(f"{p}: no mask file {stem}.* in {mask}; give one per frame")
    return [Job(rgbs[s], depths[s], masks.get(s), out / f"{s}.png") for s in rgbs]


def _by_stem(folder: pathlib.Path, suffixes: tuple[str, ...], what: str) -> dict:
    files = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in suffixes:
            if p.stem in files:
                raise InputError(f"{p}: two {what} files named {p.stem!r} ({files[p.stem].name}, "
                                 f"{p.name}); keep one per frame")
            files[p.stem] = p
    if not files:
        raise InputError(f"{folder}: no {what} files ({', '.join(suffixes)}); check the folder")
    return files


def check_outputs(jobs: Sequence[Job], with_ply: bool) -> None:
    """No output may overwrite an input or another frame's output; their folders must be
    writable (a real write, before the model runs)."""
    for folder in sorted({job.out.parent for job in jobs}):
        problem = output_folder_problem(folder)
        if problem:
            raise InputError(f"--out: {problem}")
    inputs = {p.resolve() for j in jobs for p in (j.rgb, j.depth, j.mask) if p is not None}
    seen = set()
    for job in jobs:
        for p in (job.out, job.npy, job.preview) + ((job.ply,) if with_ply else ()):
            r = p.resolve()
            if r in inputs:
                raise InputError(f"{p}: this output would overwrite an input file; choose "
                                 f"another --out")
            if r in seen:
                raise InputError(f"{p}: two frames would write this file; rename one frame")
            seen.add(r)


@dataclasses.dataclass(frozen=True)
class Scales:
    """Where the frames' depth scale comes from: ``stated`` (--depth_scale or the camera file's
    depth_scale) applies to any depth, ``cam`` (a RealSense model in the camera file's name) only
    to integer depth; neither: 0.001 for integer depth, metres for float depth."""

    stated: float | None = None
    stated_from: str = ""  # for the log, e.g. "--depth_scale d435"
    stated_by: str = ""  # for a message, e.g. "--depth_scale", "depth_scale in cam.yaml"
    cam: camera.Camera | None = None

    def of(self, depth: np.ndarray) -> tuple[float | None, str, str]:
        """(the scale for this depth array, "where it came from" for the log, what stated it)."""
        integer = np.issubdtype(np.asarray(depth).dtype, np.integer)
        if self.stated is not None:
            return self.stated, f"from {self.stated_from}", self.stated_by
        if self.cam is not None and self.cam.scale_of(integer) is not None:
            origin = self.cam.scale_origin(integer)
            return self.cam.scale_of(integer), f"from {origin}", origin
        return None, "default for integer depth; pass --depth_scale if the sensor differs", ""


def scales_for(depth_scale: str | None, intrinsics: str | None,
            cam: camera.Camera | None) -> Scales:
    """The frames' depth scales: --depth_scale, else the --intrinsics camera file's (stated, or
    its model's for integer depth), else the defaults."""
    if depth_scale is not None:
        return Scales(check_depth_scale(depth_scale, "--depth_scale"),
                      f"--depth_scale {depth_scale}", "--depth_scale")
    if cam is not None and cam.depth_scale is not None:
        return Scales(check_depth_scale(cam.depth_scale, intrinsics),
                      f"the camera file {intrinsics}", cam.scale_origin(True), cam)
    return Scales(cam=cam)


def load_frame(job: Job, scales: Scales, depth_range: tuple[float, float],
               color_order: str = "rgb") -> tuple[Frame, str]:
    """Reads and validates one job's files (InputError naming the file if bad); returns the
    frame and where its depth scale came from."""
    rgb = read_image(job.rgb, "rgb")
    depth = read_image(job.depth, "depth")
    mask = read_image(job.mask, "mask") if job.mask is not None else None
    scale, source, stated_by = scales.of(depth)
    frame = prepare_frame(rgb, depth, scale, depth_range, mask,
                          (str(job.rgb), str(job.depth), str(job.mask)), color_order,
                          stated_by or "the depth scale")
    return frame, source
