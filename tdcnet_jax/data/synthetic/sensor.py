"""What an RGB-D camera records of a rendered view: raw depth and RGB with sensor artefacts.

Raw depth (metres, 0 = missing), from a :class:`~tdcnet_jax.data.synthetic.render.Render`:
- opaque surfaces: the true z-depth plus depth-dependent Gaussian noise (sigma = a + b z^2, as
  for active stereo) with a spatially smooth component, a few random dropouts, and dropouts at
  depth discontinuities (D435: stereo shadow on the left of foreground edges; L515: mixed
  "flying" pixels between foreground and background, and dropouts on dark surfaces);
- transparent objects, by the failure kind ``glass`` (``GLASS_KINDS``):
  - ``"holes"`` (default; active stereo such as the D435): a hole over at least
    ``hole_fraction[0]`` (>= 1/2) of every object's pixels, biased towards its silhouette and
    shaped by a smooth random field; the remaining pixels read the depth of the opaque surface
    *behind* the glass along the same ray (the sensor looks through it), with the same noise;
  - ``"see_through"`` (time-of-flight or LiDAR through clear glass): no holes, every pixel of
    the object reads the surface behind it;
  - ``"refracted"``: no holes, the object's pixels read the surface behind it lengthened by
    ``REFRACTION_BIAS`` (a smooth field between 1/2 and 3/2 of it), and a band of
    ``REFRACTION_BAND`` pixels around the object by half of that;
  - ``"partial"`` (partial returns): in smooth random blobs, an object pixel reads its own front
    surface (the glass, ``PARTIAL_FRONT`` of the pixels), the surface behind it
    (``PARTIAL_BEHIND``) or nothing (the rest).
RGB: per-view gain, Gaussian noise, 8-bit quantisation.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from tdcnet_jax.data.synthetic import render as sr


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """One camera of the TransCG rig.

    camera_id: TransCG's file suffix (1 = D435, 2 = L515). depth_scale: PNG units per metre.
    intrinsics: (3, 3) pixels at the native 1280 x 720. offset: (3,) camera centre in the rig
    frame (the D435's camera frame), metres. noise: (a, b) of sigma(z) = a + b z^2, metres.
    """

    name: str
    camera_id: int
    depth_scale: float
    intrinsics: np.ndarray
    offset: np.ndarray
    noise: tuple[float, float] = (0.0008, 0.002)
    speckle_dropout: float = 0.002
    edge_dropout: float = 0.5
    stereo_shadow: int = 2  # pixels dropped left of a foreground edge (0: none)
    flying_pixels: float = 0.0  # probability an edge pixel mixes foreground and background
    dark_dropout: float = 0.0  # probability of losing depth on albedo luma < 0.1
    hole_fraction: tuple[float, float] = (0.6, 0.95)
    rgb_noise: float = 0.012

    def __post_init__(self):
        if not 0.5 <= self.hole_fraction[0] <= self.hole_fraction[1] <= 1.0:
            raise ValueError(f"SensorModel {self.name}: hole_fraction must satisfy "
                             f"0.5 <= lo <= hi <= 1, got {self.hole_fraction}")


NATIVE_SIZE = (720, 1280)  # (H, W) of TransCG's images, the reference of the intrinsics
D435 = SensorModel(
    name="D435", camera_id=1, depth_scale=1000.0,
    intrinsics=np.array([[922.6, 0.0, 641.6], [0.0, 923.1, 357.9], [0.0, 0.0, 1.0]]),
    offset=np.zeros(3), noise=(0.0008, 0.002), speckle_dropout=0.002, edge_dropout=0.5,
    stereo_shadow=2, hole_fraction=(0.6, 0.95))
L515 = SensorModel(
    name="L515", camera_id=2, depth_scale=4000.0,
    intrinsics=np.array([[914.4, 0.0, 637.4], [0.0, 914.7, 366.9], [0.0, 0.0, 1.0]]),
    offset=np.array([-0.055, -0.012, 0.004]), noise=(0.0005, 0.001), speckle_dropout=0.001,
    edge_dropout=0.3, stereo_shadow=0, flying_pixels=0.4, dark_dropout=0.3,
    hole_fraction=(0.5, 0.9))
SENSORS = (D435, L515)


def smooth_field(rng: np.random.Generator, shape: tuple[int, int], periods=(0.05, 0.25),
                 waves: int = 5) -> np.ndarray:
    """(H, W) float32, a sum of random plane waves with periods (fractions of the image width)
    in ``periods``, scaled to unit standard deviation."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32) / np.float32(w)
    field = np.zeros(shape, np.float32)
    for _ in range(waves):
        angle = rng.uniform(0, np.pi)
        freq = 1.0 / rng.uniform(*periods)
        field += np.sin(np.float32(2 * np.pi * freq)
                        * (u * np.float32(np.cos(angle)) + v * np.float32(np.sin(angle)))
                        + np.float32(rng.uniform(0, 2 * np.pi)))
    return field / np.float32(np.sqrt(waves / 2))


def depth_edges(depth: np.ndarray, rel: float = 0.03, floor: float = 0.01):
    """Discontinuities of a (H, W) depth map: pixels with a 4-neighbour more than
    max(floor, rel * z) metres away. Returns (edges, left_of_foreground): bool (H, W); the second
    marks pixels whose right neighbour is much closer (where a stereo pair's shadow falls)."""
    pad = np.pad(depth, 1, mode="edge")
    thr = np.maximum(floor, rel * depth)
    edges = np.zeros(depth.shape, bool)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        edges |= np.abs(pad[dv:dv + depth.shape[0], du:du + depth.shape[1]] - depth) > thr
    left_of_fg = (depth - pad[1:-1, 2:]) > thr
    return edges, left_of_fg


def transparent_holes(view: sr.Render, sensor: SensorModel, rng: np.random.Generator):
    """(H, W) bool holes over the transparent objects of ``view``: for each object, the
    ceil(f * n) of its n pixels with the lowest score, f ~ U(hole_fraction); the score is a smooth
    random field minus a bonus near the object's silhouette, so holes are blobs that hug edges."""
    holes = np.zeros(view.index.shape, bool)
    field = smooth_field(rng, view.index.shape, periods=(0.04, 0.15))
    for i in np.unique(view.index[view.transparent]):
        obj = view.index == i
        n = int(obj.sum())
        frac = rng.uniform(*sensor.hole_fraction)
        dist = cv2.distanceTransform(obj.astype(np.uint8), cv2.DIST_L2, 3)
        score = field[obj] - 2.0 * np.exp(-dist[obj] / 2.0)
        order = np.argsort(score, kind="stable")
        chosen = np.zeros(n, bool)
        chosen[order[: int(np.ceil(frac * n))]] = True
        rows, cols = np.nonzero(obj)
        holes[rows[chosen], cols[chosen]] = True
    return holes


GLASS_KINDS = ("holes", "see_through", "refracted", "partial")
REFRACTION_BIAS = 0.06  # relative lengthening of the depth read through the glass
REFRACTION_BAND = 3  # pixels around the object (at 240 x 320) biased by half of it
PARTIAL_FRONT, PARTIAL_BEHIND = 0.3, 0.4  # shares of an object's pixels; the rest: no return


def check_glass(glass: str, where: str = "glass") -> str:
    if glass not in GLASS_KINDS:
        raise ValueError(f"{where} {glass!r}: expected one of {GLASS_KINDS}")
    return glass


def _object_ranks(view: sr.Render, field: np.ndarray) -> np.ndarray:
    """(H, W) float in [0, 1): each transparent pixel's rank of ``field`` within its object."""
    ranks = np.zeros(view.index.shape, np.float32)
    for i in np.unique(view.index[view.transparent]):
        obj = view.index == i
        order = np.argsort(np.argsort(field[obj], kind="stable"), kind="stable")
        ranks[obj] = order / max(1, int(obj.sum()))
    return ranks


def noise_sigma(sensor: SensorModel, depth: np.ndarray) -> np.ndarray:
    """Standard deviation (metres) of the depth noise at ``depth`` (metres)."""
    a, b = sensor.noise
    return (a + b * depth * depth).astype(np.float32)


def raw_depth(view: sr.Render, sensor: SensorModel, rng: np.random.Generator,
              glass: str = "holes") -> np.ndarray:
    """(H, W) float32 metres, 0 = missing: the sensor's reading of ``view`` (see module doc);
    ``glass``: the failure kind over the transparent objects (``GLASS_KINDS``)."""
    check_glass(glass)
    shape = view.depth.shape
    seen = np.where(view.transparent, view.background_depth, view.depth).astype(np.float32)
    if glass == "refracted":
        bias = np.float32(REFRACTION_BIAS) * np.clip(
            1 + 0.5 * smooth_field(rng, shape, periods=(0.04, 0.15)), 0.5, 1.5)
        band = cv2.dilate(view.transparent.astype(np.uint8),
                          np.ones((2 * REFRACTION_BAND + 1,) * 2, np.uint8)).astype(bool)
        band &= ~view.transparent & (seen > 0)
        seen = np.where(view.transparent, seen * (1 + bias),
                        np.where(band, seen * (1 + bias / 2), seen)).astype(np.float32)
    partial = None
    if glass == "partial":
        ranks = _object_ranks(view, smooth_field(rng, shape, periods=(0.04, 0.15)))
        front = view.transparent & (ranks < PARTIAL_FRONT)
        behind = view.transparent & ~front & (ranks < PARTIAL_FRONT + PARTIAL_BEHIND)
        seen = np.where(front, view.depth, seen).astype(np.float32)
        partial = view.transparent & ~front & ~behind
    sigma = noise_sigma(sensor, seen)
    noise = 0.7 * rng.standard_normal(shape, dtype=np.float32) + 0.7 * smooth_field(rng, shape)
    depth = seen + sigma * noise
    missing = seen <= 0
    if glass == "holes":
        missing |= transparent_holes(view, sensor, rng)
    elif partial is not None:
        missing |= partial
    missing |= rng.random(shape) < sensor.speckle_dropout
    edges, left_of_fg = depth_edges(seen)  # what the sensor sees: glass makes no edge
    opaque_edges = edges & ~view.transparent
    draws = rng.random(shape)
    missing |= opaque_edges & (draws < sensor.edge_dropout)
    if sensor.stereo_shadow:
        shadow = left_of_fg.copy()
        for k in range(1, sensor.stereo_shadow):
            shadow[:, :-k] |= left_of_fg[:, k:]
        missing |= shadow & ~view.transparent & (rng.random(shape) < 0.7)
    if sensor.flying_pixels:
        flying = opaque_edges & (draws >= sensor.edge_dropout) & (
            draws < sensor.edge_dropout + sensor.flying_pixels)
        blurred = cv2.blur(seen, (3, 3), borderType=cv2.BORDER_REPLICATE)
        depth = np.where(flying, blurred, depth)
    if sensor.dark_dropout:
        dark = ~view.transparent & (view.albedo_luma < 0.1)
        missing |= dark & (rng.random(shape) < sensor.dark_dropout)
    return np.where(missing, 0, np.maximum(depth, 0)).astype(np.float32)


def to_png_units(depth: np.ndarray, sensor: SensorModel) -> np.ndarray:
    """Metres -> uint16 PNG units of ``sensor`` (rounded; 0 stays 0)."""
    return np.clip(np.round(depth * sensor.depth_scale), 0, 65535).astype(np.uint16)


def camera_rgb(view: sr.Render, sensor: SensorModel, rng: np.random.Generator,
               gain: float = 1.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the rendered colour times ``gain`` plus Gaussian noise."""
    noisy = view.rgb * np.float32(gain) + np.float32(sensor.rgb_noise) * rng.standard_normal(
        view.rgb.shape, dtype=np.float32)
    return np.clip(np.round(noisy * 255), 0, 255).astype(np.uint8)
