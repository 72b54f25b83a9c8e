"""Seeded procedural table-top scenes with transparent objects, written in the TransCG layout.

One scene = one random layout (a textured table, 3-7 boxes, cylinders and spheres resting on it,
1-3 of them transparent, a light) seen from ``perspectives`` random rig poses; each pose gives
one view per camera: the D435 (camera 1, depth PNG in mm) and the L515 (camera 2, depth PNG in
quarter-mm), mounted 5.5 cm apart on the rig as in TransCG. Files (docs/datasets.md, written by
``tdcnet_jax.data.layouts``)::

    raw_dir/metadata.json                  total_scenes, perspective_num, train, test, *_samples
    raw_dir/camera_intrinsics/{1-camIntrinsics-D435,2-camIntrinsics-L515}.npy   3x3 at 1280x720
    raw_dir/scene{k}/metadata.json         type, split, {D435,L515}_valid_perspective_list
    raw_dir/scene{k}/{p}/rgb{c}.png, depth{c}.png, depth{c}-gt.png, depth{c}-gt-mask.png

Resolution. Images are written at TransCG's native 1280 x 720, with the intrinsics files for
that size, so the TransCG builder, the "geometric" rule (K x (W/W0, H/H0)) and the official one
(K x (W/1280, H/720)) all hold without a special case. Rays are cast only on a coarser
``render_size`` grid (default 240 x 320, the model's input): the ray of grid pixel (i, j) passes
through the centre of native pixel (i * 720/H, j * 1280/W) (integer coordinates = pixel centres),
and its values fill that pixel's (720/H) x (1280/W) block. OpenCV's nearest resize to 240 x 320
gathers native pixel (3i, 4j) and its bilinear RGB resize averages pixels (3i+1, 4j+1) and
(3i+1, 4j+2), all in block (i, j): the stored 240 x 320 example is the rendered grid, bit for bit,
and the scaled TransCG intrinsics are exactly the grid's. (Nearest resizing to a size that
divides the grid, e.g. 120 x 160, also lands on rendered rays.) Rendering 1280 x 720 rays would
cost 12 times as much for detail the 240 x 320 pipeline never sees; writing 240 x 320 files
instead would need intrinsics files at that size, which breaks the official rule. The price is
decoding blocky 1280 x 720 PNGs at build time (``benchmarks/synthetic_generation.py`` times it).

Splits. The first ``num_scenes - num_test`` scenes are "train", drawn from seeds
(seed, 0, i); the rest are "test", drawn from (seed, 1, i): disjoint seed sequences, so the
splits share no layout. A perspective is listed as valid for a camera only if at least
``min_transparent_pixels`` grid pixels of transparent objects are in view.

Determinism. Every scene has its own ``numpy.random.SeedSequence``; PNGs are written with
fixed zlib settings; so the same arguments give the same bytes whatever the number of workers.
"""

from __future__ import annotations

import colorsys
import concurrent.futures
import dataclasses
import multiprocessing
import os
import pathlib

import cv2
import numpy as np

from tdcnet_jax.data import SYNTHETIC_DEFAULTS, files, layouts
from tdcnet_jax.data.synthetic import render as sr
from tdcnet_jax.data.synthetic import sensor as ss
from tdcnet_jax.errors import UserError
from tdcnet_jax.runtime import progress

_F = np.float32
# Fast zlib level and the "up" filter (2 of every 3 rows of a blocky image repeat the row above);
# fixed, so the bytes are reproducible.
PNG_PARAMS = (cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP)


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Arguments of :func:`generate_raw`; stored in metadata.json to recognise existing data."""

    num_scenes: int = SYNTHETIC_DEFAULTS["num_scenes"]
    seed: int = SYNTHETIC_DEFAULTS["seed"]
    perspectives: int = 1
    test_fraction: float = 0.2
    render_size: tuple[int, int] = (240, 320)  # (H, W) grid of rays
    min_transparent_pixels: int = 150  # on the render grid
    # Which sensor models record each view (names of sensor.SENSORS). Each sensor's views are
    # the same whichever others are chosen (every sensor has its own random stream).
    sensors: tuple[str, ...] = tuple(s.name for s in ss.SENSORS)
    # What every sensor reads over the transparent objects (sensor.GLASS_KINDS): holes (the
    # stereo cameras of the real datasets), see_through, refracted or partial returns.
    glass: str = "holes"

    def __post_init__(self):
        h, w = self.render_size
        nh, nw = ss.NATIVE_SIZE
        if nh % h or nw % w:
            raise UserError(f"GeneratorConfig.render_size {self.render_size} must divide the "
                             f"native size {ss.NATIVE_SIZE}")
        if self.num_scenes < 2:
            raise UserError(f"GeneratorConfig.num_scenes must be >= 2 (one train, one test "
                             f"scene), got {self.num_scenes}")
        if self.perspectives < 1:
            raise UserError(f"GeneratorConfig.perspectives must be >= 1, got {self.perspectives}")
        known = [s.name for s in ss.SENSORS]
        if not self.sensors or set(self.sensors) - set(known) or len(set(self.sensors)) != len(
                self.sensors):
            raise UserError(f"GeneratorConfig.sensors {self.sensors}: expected distinct names "
                             f"among {known}")
        if self.glass not in ss.GLASS_KINDS:
            raise UserError(f"GeneratorConfig.glass {self.glass!r}: expected one of "
                            f"{ss.GLASS_KINDS}")

    @property
    def num_test(self) -> int:
        return min(self.num_scenes - 1, max(1, round(self.num_scenes * self.test_fraction)))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["render_size"] = list(self.render_size)
        if self.sensors == GeneratorConfig.sensors:
            del d["sensors"]  # the default: data generated before the option stays recognised
        else:
            d["sensors"] = list(self.sensors)
        if self.glass == GeneratorConfig.glass:
            del d["glass"]  # the default, as above
        return d


# ---------------------------------------------------------------------------------------------
# Sampling.


def _color(rng: np.random.Generator, sat=(0.1, 0.9), val=(0.25, 0.95)) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(*sat), rng.uniform(*val)), _F)


def sample_material(rng: np.random.Generator, patterns, weights, scale) -> sr.Material:
    """A random procedural material: two contrasting colours, a pattern, a specular lobe."""
    c0 = _color(rng)
    if rng.uniform() < 0.5:
        c1 = _color(rng)
    else:  # same hue family, clearly lighter or darker
        c1 = np.clip(c0 * _F(rng.choice([0.45, 1.7])), 0, 1).astype(_F)
    waves = np.concatenate([
        rng.normal(size=(4, 3)) * rng.uniform(8, 40, size=(4, 1)) / np.sqrt(3),
        rng.uniform(0, 2 * np.pi, size=(4, 1))], 1).astype(_F)
    return sr.Material(colors=np.stack([c0, c1]),
                       pattern=str(rng.choice(patterns, p=np.asarray(weights) / sum(weights))),
                       scale=float(rng.uniform(*scale)), waves=waves,
                       specular=float(rng.uniform(0.0, 0.5)),
                       shininess=float(rng.uniform(8, 64)))


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], _F)


_LYING = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], _F)  # local z (the axis) -> world -y


def sample_shape(rng: np.random.Generator, kind: str, xy: np.ndarray, transparent: bool):
    """A solid of ``kind`` resting on the table at ``xy``; returns (shape, footprint radius)."""
    yaw = rng.uniform(0, 2 * np.pi)
    if kind == "sphere":
        r = rng.uniform(0.025, 0.06)
        size, rot, z, foot = np.array([r, r, r]), np.eye(3, dtype=_F), r, r
    elif kind == "box":
        a, b, c = rng.uniform(0.02, 0.07), rng.uniform(0.02, 0.07), rng.uniform(0.015, 0.08)
        size, rot, z, foot = np.array([a, b, c]), _rot_z(yaw), c, np.hypot(a, b)
    else:
        r, c = rng.uniform(0.02, 0.05), rng.uniform(0.03, 0.10)
        size = np.array([r, r, c])
        if rng.uniform() < 0.7:  # upright
            rot, z, foot = np.eye(3, dtype=_F), c, r
        else:  # lying on its side
            rot, z, foot = _rot_z(yaw) @ _LYING, r, np.hypot(r, c)
    material = sample_material(rng, sr.PATTERNS, (3, 2, 2, 2, 1), (0.015, 0.04))
    tint = (1 - rng.uniform(0, 0.5, size=3) ** 3).astype(_F)  # nearly clear, a faint colour
    shape = sr.Shape(kind=kind, center=np.array([xy[0], xy[1], z], _F), rotation=rot.astype(_F),
                     size=size.astype(_F), material=material, transparent=transparent,
                     ior=float(rng.uniform(1.3, 1.55)), tint=tint,
                     edge_glow=float(rng.uniform(0.25, 0.6)))
    return shape, float(foot)


def sample_scene(rng: np.random.Generator) -> sr.Scene:
    """A random layout: table texture, 3-7 non-overlapping solids (1-3 transparent), lighting."""
    n = int(rng.integers(3, 8))
    n_transparent = int(rng.integers(1, min(3, n) + 1))
    transparent = np.zeros(n, bool)
    transparent[rng.choice(n, n_transparent, replace=False)] = True
    placed: list[tuple[np.ndarray, float]] = []
    shapes = []
    for i in range(n):
        kind = str(rng.choice(sr.KINDS))
        for _ in range(50):
            radius, angle = 0.18 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            xy = np.array([radius * np.cos(angle), radius * np.sin(angle)])
            shape, foot = sample_shape(rng, kind, xy, bool(transparent[i]))
            if all(np.linalg.norm(xy - q) > foot + f + 0.01 for q, f in placed):
                placed.append((xy, foot))
                shapes.append(shape)
                break
    if not any(s.transparent for s in shapes):  # placement failed for every transparent one
        shapes[0] = dataclasses.replace(shapes[0], transparent=True)
    # Periods >= 2.5 cm stay above ~5 grid pixels even 1.2 m away (no moire).
    table = sample_material(rng, sr.PATTERNS, (1, 2, 3, 3, 3), (0.025, 0.07))
    elevation, azimuth = np.radians(rng.uniform(35, 80)), rng.uniform(0, 2 * np.pi)
    light_dir = np.array([np.cos(elevation) * np.cos(azimuth),
                          np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], _F)
    tint = 1 + rng.uniform(-0.08, 0.08, size=3)
    lighting = sr.Lighting(
        direction=light_dir,
        color=(rng.uniform(0.6, 0.95) * tint).astype(_F),
        ambient=(rng.uniform(0.2, 0.4) * tint).astype(_F),
        env_floor=(rng.uniform(0.15, 0.4) * (1 + rng.uniform(-0.1, 0.1, 3))).astype(_F),
        env_ceiling=(rng.uniform(0.6, 0.95) * (1 + rng.uniform(-0.05, 0.05, 3))).astype(_F))
    return sr.Scene(shapes=tuple(shapes), table=table, lighting=lighting)


def look_at_pose(target, distance: float, tilt: float, azimuth: float, roll: float = 0.0):
    """Camera rotation (world-from-camera, OpenCV axes) and position looking at ``target``
    from ``distance`` metres, ``tilt`` radians away from straight down, from ``azimuth``."""
    back = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth),
                     np.cos(tilt)])
    z = -back
    x = np.array([-np.sin(azimuth), np.cos(azimuth), 0.0])
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], 1), np.asarray(target, np.float64) + distance * back


def sample_rig_pose(rng: np.random.Generator, scene: sr.Scene):
    """The D435's pose: looking at the objects' centroid (jittered) from 0.45-0.8 m, tilted
    0-40 degrees from vertical, any azimuth, rolled by up to 8 degrees."""
    centroid = np.mean([s.center[:2] for s in scene.shapes], 0)
    target = np.array([*(centroid + rng.normal(0, 0.03, 2)), 0.0])
    return look_at_pose(target, rng.uniform(0.45, 0.8), np.radians(rng.uniform(0, 40)),
                        rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-8, 8)))


def render_intrinsics(sensor: ss.SensorModel, render_size) -> np.ndarray:
    """K of the ray grid: grid pixel (i, j) is native pixel (i * 720/H, j * 1280/W)."""
    sy, sx = ss.NATIVE_SIZE[0] / render_size[0], ss.NATIVE_SIZE[1] / render_size[1]
    return np.diag([1 / sx, 1 / sy, 1.0]) @ np.asarray(sensor.intrinsics, np.float64)


def sensor_camera(sensor: ss.SensorModel, rig_rotation, rig_position, render_size) -> sr.Camera:
    return sr.Camera(intrinsics=render_intrinsics(sensor, render_size), rotation=rig_rotation,
                     position=np.asarray(rig_position) + rig_rotation @ sensor.offset,
                     height=render_size[0], width=render_size[1])


# ---------------------------------------------------------------------------------------------
# Writing.


def _seed_sequence(seed: int, split: str, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, {"train": 0, "test": 1}[split], index])


def _upsample(a: np.ndarray, render_size) -> np.ndarray:
    sy, sx = ss.NATIVE_SIZE[0] // render_size[0], ss.NATIVE_SIZE[1] // render_size[1]
    return np.repeat(np.repeat(a, sy, 0), sx, 1)


def view_arrays(scene: sr.Scene, rig, sensor: ss.SensorModel, rng: np.random.Generator,
                render_size, glass: str = "holes") -> dict[str, np.ndarray]:
    """One camera's recording at render size: rgb (H, W, 3) uint8, depth / depth_gt (H, W)
    uint16 in the sensor's PNG units, mask (H, W) uint8 (255 = transparent); ``glass``: the
    failure kind over the transparent objects (``sensor.GLASS_KINDS``)."""
    view = sr.render(scene, sensor_camera(sensor, *rig, render_size))
    return dict(
        rgb=ss.camera_rgb(view, sensor, rng, gain=float(rng.uniform(0.9, 1.1))),
        depth=ss.to_png_units(ss.raw_depth(view, sensor, rng, glass), sensor),
        depth_gt=ss.to_png_units(view.depth, sensor),
        mask=(view.transparent * 255).astype(np.uint8))


def scene_plan(config: GeneratorConfig, split: str, index: int):
    """The layout, the rig poses and the per-view random generators of scene ``index`` of
    ``split``: (scene, [(rotation, position)] * perspectives, [[rng per sensor]] * perspectives).
    A pure function of its arguments (what :func:`generate_scene` renders)."""
    seq = _seed_sequence(config.seed, split, index)
    layout_seq, *view_seqs = seq.spawn(1 + config.perspectives * len(ss.SENSORS))
    layout_rng = np.random.default_rng(layout_seq)
    scene = sample_scene(layout_rng)
    rigs = [sample_rig_pose(layout_rng, scene) for _ in range(config.perspectives)]
    n = len(ss.SENSORS)
    rngs = [[np.random.default_rng(q) for q in view_seqs[p * n:(p + 1) * n]]
            for p in range(config.perspectives)]
    return scene, rigs, rngs


def generate_scene(raw_dir: str, scene_id: int, split: str, index: int,
                   config: GeneratorConfig) -> dict:
    """Renders and writes scene{scene_id}; returns its metadata (also written to disk)."""
    scene, rigs, rngs = scene_plan(config, split, index)
    valid = {s.name: [] for s in ss.SENSORS}
    for p, rig in enumerate(rigs):
        for sensor, rng in zip(ss.SENSORS, rngs[p]):
            if sensor.name not in config.sensors:
                continue
            arrays = view_arrays(scene, rig, sensor, rng, config.render_size, config.glass)
            if int((arrays["mask"] > 0).sum()) >= config.min_transparent_pixels:
                valid[sensor.name].append(p)
            layouts.write_transcg_frame(
                raw_dir, scene_id, p, sensor.camera_id, png_params=PNG_PARAMS,
                **{key: _upsample(a, config.render_size) for key, a in arrays.items()})
    return layouts.write_transcg_scene_metadata(raw_dir, scene_id, split, valid)


def write_rgbd_folder(root: str | os.PathLike, sensor: ss.SensorModel, num_scenes: int,
                      seed: int, glass: str = "holes", render_size=(240, 320),
                      min_transparent_pixels: int = 150) -> int:
    """Scenes 0..num_scenes-1 of seed ``seed`` seen by ``sensor`` only, reading ``glass`` over
    the transparent objects, in the ``rgbd_folder`` layout (one view per scene, named
    scene<NNNN>/…/0.png, and camera.json; scenes with fewer transparent pixels in view than
    ``min_transparent_pixels`` are skipped): a set to fine-tune on. Returns the frames written.
    """
    ss.check_glass(glass, "glass")
    gen = GeneratorConfig(num_scenes=max(num_scenes, 2), seed=seed)
    index = ss.SENSORS.index(sensor)
    written = 0
    for i in range(num_scenes):
        scene, rigs, rngs = scene_plan(gen, "train", i)
        arrays = view_arrays(scene, rigs[0], sensor, rngs[0][index], render_size, glass)
        if int((arrays["mask"] > 0).sum()) < min_transparent_pixels:
            continue
        layouts.write_rgbd_folder_frame(root, f"scene{i:04d}", "0", rgb=arrays["rgb"],
                                        depth=arrays["depth"], depth_gt=arrays["depth_gt"],
                                        mask=arrays["mask"] > 0)
        written += 1
    layouts.write_rgbd_folder_camera(root, render_intrinsics(sensor, render_size),
                                     (render_size[1], render_size[0]), 1.0 / sensor.depth_scale,
                                     sensor.name)
    return written


def _generate_scene_star(args):
    return generate_scene(*args)


def available_cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def generate_raw(raw_dir: str | os.PathLike, config: GeneratorConfig = GeneratorConfig(),
                 workers: int | None = None) -> dict:
    """Writes ``config.num_scenes`` scenes under ``raw_dir`` in the TransCG layout.

    Returns the dataset metadata. If ``raw_dir/metadata.json`` already exists (it is written
    last, so it marks a complete run) and was made with the same config, nothing is done; if it
    was made with another config a ValueError says so. ``workers``: processes (default: the
    available cores, at most 8; 1 = in this process); the output does not depend on it.
    """
    raw = pathlib.Path(raw_dir).expanduser()
    meta_path = raw / layouts.METADATA_FILE
    if meta_path.exists():
        existing = files.read_json(meta_path)
        if existing.get("generator") != config.to_json():
            raise UserError(f"{meta_path} was generated with {existing.get('generator')}, not "
                             f"{config.to_json()}; use another data_dir or delete {raw}")
        return existing
    raw.mkdir(parents=True, exist_ok=True)
    for sensor in ss.SENSORS:
        layouts.write_transcg_intrinsics(raw, sensor.camera_id, sensor.intrinsics)
    n_train = config.num_scenes - config.num_test
    jobs = [(str(raw), k + 1, "train", k, config) for k in range(n_train)]
    jobs += [(str(raw), n_train + k + 1, "test", k, config) for k in range(config.num_test)]
    if workers is None:
        workers = min(8, available_cores())
    bar = {"total": len(jobs), "desc": "generate scenes", "unit": "scene"}
    if workers <= 1:
        metas = [generate_scene(*job) for job in progress.bar(jobs, **bar)]
    else:
        # "spawn", never "fork": a fork of a process that runs JAX, TensorFlow or OpenCV threads
        # can deadlock on a lock some thread held (it did, under pytest). The workers only use
        # numpy and OpenCV, one OpenCV thread each.
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx,
                                                    initializer=cv2.setNumThreads,
                                                    initargs=(1,)) as pool:
            metas = list(progress.bar(pool.map(_generate_scene_star, jobs, chunksize=4), **bar))
    meta = layouts.transcg_root_metadata(
        {job[1]: m for job, m in zip(jobs, metas)}, config.perspectives,
        generator=config.to_json())
    layouts.write_transcg_root_metadata(raw, meta)
    return meta
