"""Per-sample processing as the official code does it (docs/preprocessing.md), in numpy and OpenCV.

One stored example (as ``tfds.data_source`` returns it) becomes one sample of the Batch contract:
``rgb`` (H, W, 3) float32 in [0, 1], R, G, B order; ``depth``, ``depth_gt`` (H, W) float32 metres,
0 = missing; ``mask``, ``loss_mask``, ``loss_mask_dilated`` (H, W) bool; ``intrinsics`` (3, 3)
float32 at (H, W); ``valid`` () bool.

Order of the steps (the official order, docs/preprocessing.md section 10): Omniverse training-mask
redraw at native resolution -> resize to the model size -> units to metres with the strict range
cut -> RGB augmentation (gate, chromatic jitter, noise) -> depth augmentation -> flips ->
(optional) rotation -> masks. Every random draw comes from one ``numpy.random.Generator`` made by
``sample_rng(seed, epoch, dataset_tag, index)``, so a sample is a pure function of those four
numbers and the stored example.

Where we differ from the official code on purpose (and say so where it happens):
- chromatic jitter runs on uint8 R, G, B (the official code runs OpenCV's HLS conversion on
  float32 pixels in [0, 255] and greys out most images; see ``chromatic_jitter``);
- flips and rotations keep the intrinsics consistent (the official code leaves K unchanged);
- Omniverse stays in R, G, B order (the official loader hands it to the network as B, G, R).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

# GT below this is "invalid" for the loss masks (the official zero_mask threshold), metres.
MIN_VALID_GT_M = 0.01
# The native size the official code assumes for every dataset when it rescales intrinsics.
OFFICIAL_REFERENCE_HW = (720, 1280)
INTRINSICS_RULES = ("geometric", "official")
# Omniverse: opaque objects contribute a row-major run of int(n * r) pixels, r ~ U(0.3, 0.7).
OMNIVERSE_OPAQUE_RATIO = (0.3, 0.7)
# The ellipse refill of the official depth augmentation (handle_depth).
DEPTH_AUG_ELLIPSE_FRACTION = 0.004
DEPTH_AUG_GAMMA = (3.0, 2.0)  # shape, scale of the semi-axes in pixels
MOTION_BLUR_SIZES = (3, 5, 7, 9, 11, 15)


@dataclasses.dataclass(frozen=True)
class ProcessConfig:
    """What ``process_example`` does to one example.

    image_size: (H, W) of the model input. depth_min, depth_max: metres; depth outside, NaN or inf
    becomes 0 (strict comparisons, so exactly depth_max survives). depth_norm: depth is divided by
    it. intrinsics_rule: "geometric" scales K by (W/W0, H/H0) of the example's native size,
    "official" by (W/1280, H/720) whatever the native size (they agree for TransCG).
    augment: flips and RGB jitter/noise (training only). rgb_aug_prob: probability of the RGB
    jitter + noise pair. depth_aug: the official ``handle_depth``. rotation_deg: the paper's
    rotation, angle ~ U(-rotation_deg, rotation_deg); 0 = off (the official code has none).
    redraw_omniverse_mask: draw a fresh Omniverse training mask (training split only).
    """

    image_size: tuple[int, int] = (240, 320)
    depth_min: float = 0.0
    depth_max: float = 10.0
    depth_norm: float = 1.0
    intrinsics_rule: str = "geometric"
    augment: bool = False
    rgb_aug_prob: float = 0.8
    depth_aug: bool = False
    rotation_deg: float = 0.0
    redraw_omniverse_mask: bool = False

    def __post_init__(self):
        if self.intrinsics_rule not in INTRINSICS_RULES:
            raise ValueError(
                f"intrinsics_rule {self.intrinsics_rule!r}: expected one of {INTRINSICS_RULES}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size {self.image_size}: expected (H, W) of positive ints")

    @classmethod
    def from_data_config(cls, data_config: Any, *, train: bool) -> ProcessConfig:
        """From ``config.data``; training gets the augmentations, evaluation none."""
        return cls(
            image_size=tuple(int(s) for s in data_config.image_size),
            depth_min=float(data_config.depth_min),
            depth_max=float(data_config.depth_max),
            depth_norm=float(data_config.depth_norm),
            intrinsics_rule=str(data_config.intrinsics_rule),
            augment=bool(train and data_config.use_aug),
            rgb_aug_prob=float(data_config.rgb_aug_prob),
            depth_aug=bool(train and data_config.use_depth_aug),
            rotation_deg=float(data_config.rotation_deg) if train else 0.0,
            redraw_omniverse_mask=bool(train),
        )


def sample_rng(seed: int, epoch: int, dataset_tag: int, index: int) -> np.random.Generator:
    """The generator of all random draws for one sample: a pure function of its four arguments."""
    return np.random.default_rng([int(seed), int(epoch), int(dataset_tag), int(index)])


# ------------------------------------------------------------------------------------- resizing


def resize_nearest(array: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """OpenCV nearest resize (source index = floor(dst * S_in / S_out)) of a 2-D array to hw.

    Bool arrays stay bool; other dtypes are kept. A no-op when the size already matches.
    """
    if array.shape[:2] == tuple(hw):
        return array
    if array.dtype == np.bool_:
        return cv2.resize(array.view(np.uint8), (hw[1], hw[0]),
                          interpolation=cv2.INTER_NEAREST).astype(bool)
    return cv2.resize(array, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)


def resize_rgb(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H0, W0, 3) -> (H, W, 3) float32 in [0, 255]: OpenCV bilinear on float32, as official.

    No antialiasing and no rounding (the official loaders hold RGB as float32 before resizing).
    """
    rgb = rgb.astype(np.float32, copy=False)
    if rgb.shape[:2] == tuple(hw):
        return rgb
    return cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)


def resize_rgb_uint8(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The stored form of the model-size RGB: ``resize_rgb`` rounded to uint8 (halves up).

    Differs from the official float32 value by at most half a level (0.5/255).
    """
    return np.floor(resize_rgb(rgb, hw) + 0.5).clip(0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------- intrinsics


def scale_intrinsics(k_native: np.ndarray, native_hw: tuple[int, int], out_hw: tuple[int, int],
                     rule: str = "geometric") -> np.ndarray:
    """K (3, 3) for native_hw -> K (3, 3) float32 for out_hw.

    "geometric": fx, cx scaled by W/W0 and fy, cy by H/H0. "official": by W/1280 and H/720
    whatever the native size (docs/datasets.md section 6).
    """
    if rule not in INTRINSICS_RULES:
        raise ValueError(f"intrinsics rule {rule!r}: expected one of {INTRINSICS_RULES}")
    ref_h, ref_w = OFFICIAL_REFERENCE_HW if rule == "official" else native_hw
    k = np.array(k_native, np.float64).reshape(3, 3).copy()
    k[0, :] *= out_hw[1] / float(ref_w)
    k[1, :] *= out_hw[0] / float(ref_h)
    k[0, 1] = k[1, 0] = 0.0
    k[2] = (0.0, 0.0, 1.0)
    return k.astype(np.float32)


def flip_intrinsics(k: np.ndarray, hw: tuple[int, int], axis: int) -> np.ndarray:
    """K after flipping the image along ``axis`` (0 up-down, 1 left-right).

    With 0-based integer pixel coordinates (the back-projection of docs/protocol.md section 2),
    a left-right flip maps u -> W - 1 - u, so cx -> W - 1 - cx (cy likewise for up-down).
    """
    k = np.array(k, np.float32, copy=True)
    if axis == 1:
        k[0, 2] = hw[1] - 1 - k[0, 2]
    elif axis == 0:
        k[1, 2] = hw[0] - 1 - k[1, 2]
    else:
        raise ValueError(f"flip axis {axis}: expected 0 or 1")
    return k


# ---------------------------------------------------------------------------------------- depth


def units_per_metre(depth_scale: float) -> float:
    """The integer number of stored units per metre behind ``depth_scale`` (metres per unit).

    Builders only use scales 1/k for an integer k (1000, 4000, 5000); ``depth_scale`` is stored as
    float32, so k is recovered by rounding, which keeps the metric values bit-identical to the
    official ``units / k`` in float32.
    """
    k = round(1.0 / float(depth_scale))
    if k < 1 or abs(k * float(depth_scale) - 1.0) > 1e-5:
        raise ValueError(f"depth_scale {depth_scale}: expected 1/k metres for an integer k")
    return float(k)


def units_to_metres(units: np.ndarray, depth_scale: float) -> np.ndarray:
    """Stored units of ``depth_scale`` (= 1/k) metres -> float32 metres, ``units / k`` in float32
    as the official code divides (a product with float32(1/k) differs in the last bit)."""
    return units.astype(np.float32) / np.float32(units_per_metre(depth_scale))


def metres_to_units(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metric depth -> uint16 units of ``depth_scale`` metres, rounded to nearest.

    NaN, inf, values <= 0 and values that do not fit in uint16 become 0 (missing), never 65535.
    """
    k = units_per_metre(depth_scale)
    depth = np.asarray(depth_m, np.float64)
    units = np.rint(np.where(np.isfinite(depth), depth, 0.0) * k)
    units = np.where((units > 0) & (units <= np.iinfo(np.uint16).max), units, 0)
    return units.astype(np.uint16)


def depth_to_metres(units: np.ndarray, depth_scale: float, depth_min: float, depth_max: float,
                    depth_norm: float = 1.0) -> np.ndarray:
    """The official ``process_depth``: units -> metres; NaN, < min, > max (strict) -> 0; / norm.

    units: (H, W) uint16 stored depth. Returns (H, W) float32.
    """
    depth = units_to_metres(units, depth_scale)
    depth = np.where(np.isnan(depth), 0.0, depth)
    depth = np.where((depth < depth_min) | (depth > depth_max), 0.0, depth)
    return (depth / np.float32(depth_norm)).astype(np.float32)


def punch_holes(depth_gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The synthetic raw depth: GT with every mask pixel set to 0 (``gt * (1 - mask)``)."""
    return np.where(mask, np.zeros((), depth_gt.dtype), depth_gt)


# ---------------------------------------------------------------------------------------- masks

_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


def loss_masks(depth_gt: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(loss_mask, loss_mask_dilated), each (H, W) bool (docs/preprocessing.md section 7).

    loss_mask = mask AND gt >= 0.01 m. loss_mask_dilated = mask AND the pixel and its 4
    neighbours all have gt >= 0.01 m (neighbours outside the image do not count as invalid).
    """
    invalid = depth_gt < MIN_VALID_GT_M
    invalid_dilated = cv2.dilate(invalid.view(np.uint8), _CROSS,
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    return mask & ~invalid, mask & ~invalid_dilated


# ----------------------------------------------------------------------------- RGB augmentation


def sample_chromatic(rng: np.random.Generator) -> tuple[float, float, float]:
    """Offsets (d_h, d_l, d_s) in OpenCV 8-bit HLS units: +-9 (+-18 degrees), +-25.6, +-25.6."""
    u = rng.random(3)
    return (float((u[0] - 0.5) * 0.1 * 180), float((u[1] - 0.5) * 0.2 * 256),
            float((u[2] - 0.5) * 0.2 * 256))


def chromatic_jitter(rgb: np.ndarray, d_h: float, d_l: float, d_s: float) -> np.ndarray:
    """Hue/lightness/saturation jitter of an (H, W, 3) uint8 R, G, B image; returns uint8.

    8-bit HLS (H in [0, 180) = degrees / 2, L and S in [0, 255]): H' = (H + d_h) mod 180,
    L' = clip(L + d_l), S' = clip(S + d_s), truncated to uint8 and converted back. This is the
    jitter the official code intends (implicit_depth's chromatic_transform on uint8).

    The official TransCG/ClearGrasp path differs: it calls the same OpenCV functions on float32
    pixels in [0, 255] labelled B, G, R. OpenCV's float HLS expects [0, 1], so S comes out in
    [-1, 0] for ordinary pixels, H in degrees [0, 360) is then taken mod 180, and after adding
    d_s and truncating, the 8-bit saturation is 0 whenever d_s < 1 and at most 25/255 otherwise:
    about 80 % of training images turn grey or nearly grey with a scrambled hue
    (docs/preprocessing.md section 3a). We do not reproduce that.
    """
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"chromatic_jitter: rgb {rgb.shape} {rgb.dtype}; expected (H, W, 3) uint8")
    hls = cv2.cvtColor(rgb, cv2.COLOR_RGB2HLS)
    h = np.mod(hls[..., 0] + np.float64(d_h), 180.0)
    l = np.clip(hls[..., 1] + np.float64(d_l), 0, 255)
    s = np.clip(hls[..., 2] + np.float64(d_s), 0, 255)
    out = np.stack([h, l, s], axis=-1).astype(np.uint8)  # truncation, as the official code
    return cv2.cvtColor(out, cv2.COLOR_HLS2RGB)


def sample_noise(rng: np.random.Generator, hw: tuple[int, int], level: float = 0.1) -> dict:
    """One draw of the official ``add_noise``: Gaussian (p 0.9) or motion blur (p 0.1).

    Gaussian: noise_level ~ U(0, level), sigma = U(0, 1) * noise_level * 256, one (H, W) field
    N(0, sigma^2) shared by the three channels. Blur: k from MOTION_BLUR_SIZES, horizontal or
    vertical with p 0.5.
    """
    if rng.random() < 0.9:
        sigma = rng.random() * rng.uniform(0.0, level) * 256
        return {"kind": "gaussian", "field": sigma * rng.standard_normal(hw)}
    k = int(MOTION_BLUR_SIZES[rng.integers(len(MOTION_BLUR_SIZES))])
    return {"kind": "blur", "size": k, "horizontal": bool(rng.random() < 0.5)}


def add_gaussian_noise(rgb: np.ndarray, field: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) + (H, W) field on every channel, clipped to [0, 255], truncated to uint8."""
    return np.clip(rgb + field[..., None], 0, 255).astype(np.uint8)


def motion_blur(rgb: np.ndarray, size: int, horizontal: bool) -> np.ndarray:
    """Mean over a centred line of ``size`` pixels (OpenCV filter2D, reflect-101 border), uint8."""
    kernel = np.zeros((size, size), np.float64)
    if horizontal:
        kernel[(size - 1) // 2, :] = 1.0 / size
    else:
        kernel[:, (size - 1) // 2] = 1.0 / size
    return cv2.filter2D(rgb, -1, kernel)


def apply_noise(rgb: np.ndarray, noise: Mapping[str, Any]) -> np.ndarray:
    if noise["kind"] == "gaussian":
        return add_gaussian_noise(rgb, noise["field"])
    return motion_blur(rgb, noise["size"], noise["horizontal"])


# --------------------------------------------------------------------------- depth augmentation


def sample_ellipses(mask: np.ndarray, rng: np.random.Generator) -> list[tuple]:
    """Ellipses of the official depth augmentation: int(0.004 |mask|) centres drawn from the mask
    pixels with replacement, semi-axes round(Gamma(3, 2)), angles integer U{0..359} degrees.

    Returns [((col, row), (a, b), angle)], the first half for the inpaint refill, the rest for the
    GT refill (``refill_ellipses``).
    """
    pixels = np.argwhere(mask)
    n = int(pixels.shape[0] * DEPTH_AUG_ELLIPSE_FRACTION)
    if n == 0:
        return []
    centres = pixels[rng.integers(0, pixels.shape[0], size=n)]
    a = np.round(rng.gamma(*DEPTH_AUG_GAMMA, size=n)).astype(int)
    b = np.round(rng.gamma(*DEPTH_AUG_GAMMA, size=n)).astype(int)
    angles = rng.integers(0, 360, size=n)
    return [((int(c[1]), int(c[0])), (int(a[i]), int(b[i])), int(angles[i]))
            for i, c in enumerate(centres)]


def _rasterize(ellipses: list[tuple], hw: tuple[int, int]) -> np.ndarray:
    canvas = np.zeros(hw, np.uint8)
    for centre, axes, angle in ellipses:
        cv2.ellipse(canvas, centre, axes, angle, 0, 360, color=1, thickness=-1)
    return canvas.astype(bool)


def refill_ellipses(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray,
                    ellipses: list[tuple]) -> np.ndarray:
    """The official ``handle_depth`` for given ellipses. (H, W) float32 metres in and out.

    1. depth[mask] = 0; holes Z = depth < 1e-9 (inside or outside the mask).
    2. Coarse inpaint: q = uint8(depth / max * 255), OpenCV Navier-Stokes inpaint (radius 5) over
       Z, back to metres (q / 255 * max).
    3. The first half of the ellipses: depth = inpaint on (ellipses AND Z); the second half:
       depth = GT on (ellipses AND Z). So elliptic patches of the transparent region get an
       approximate or the exact depth back, as partially valid sensor depth would.
    An all-zero depth (which the official code divides by) gets no inpaint refill.
    """
    depth = np.where(mask, 0.0, depth).astype(np.float32)
    holes = depth < 1e-9
    half = len(ellipses) // 2
    top = float(depth.max())
    if half and top > 0:
        q = (depth / top * 255).astype(np.uint8)
        inpainted = cv2.inpaint(q, holes.view(np.uint8), 5, cv2.INPAINT_NS)
        inpainted = inpainted.astype(np.float32) / 255 * top
        first = _rasterize(ellipses[:half], depth.shape) & holes
        depth = np.where(first, inpainted, depth)
    second = _rasterize(ellipses[half:], depth.shape) & holes
    return np.where(second, depth_gt, depth).astype(np.float32)


def depth_augmentation(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray,
                       rng: np.random.Generator) -> np.ndarray:
    return refill_ellipses(depth, depth_gt, mask, sample_ellipses(mask, rng))


# ------------------------------------------------------------------------ geometric augmentation


def rotate(sample: dict, angle_deg: float) -> dict:
    """Rotates rgb, depth, depth_gt and mask by angle_deg (counter-clockwise as displayed) about
    the principal point; K is unchanged. Pixels that enter from outside are 0 / False.

    About the principal point, an in-plane rotation is a roll of the camera about its optical
    axis, which leaves depth values and K unchanged exactly when fx == fy (approximately
    otherwise). rgb is resampled bilinearly, depth and masks with nearest.
    """
    k = sample["intrinsics"]
    h, w = sample["depth"].shape
    matrix = cv2.getRotationMatrix2D((float(k[0, 2]), float(k[1, 2])), angle_deg, 1.0)

    def warp(x, interpolation):
        return cv2.warpAffine(x, matrix, (w, h), flags=interpolation,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    out = dict(sample)
    out["rgb"] = warp(sample["rgb"], cv2.INTER_LINEAR)
    out["depth"] = warp(sample["depth"], cv2.INTER_NEAREST)
    out["depth_gt"] = warp(sample["depth_gt"], cv2.INTER_NEAREST)
    out["mask"] = warp(sample["mask"].view(np.uint8), cv2.INTER_NEAREST).astype(bool)
    return out


def flip(sample: dict, axis: int) -> dict:
    """Flips rgb, depth, depth_gt and mask along axis (0 up-down, 1 left-right); mirrors K."""
    out = dict(sample)
    for key in ("rgb", "depth", "depth_gt", "mask"):
        out[key] = np.ascontiguousarray(np.flip(sample[key], axis=axis))
    out["intrinsics"] = flip_intrinsics(sample["intrinsics"], sample["depth"].shape, axis)
    return out


# ---------------------------------------------------------------------------------- Omniverse


def omniverse_train_mask(instance_map: np.ndarray, transparent: np.ndarray,
                         rng: np.random.Generator,
                         ratio: tuple[float, float] = OMNIVERSE_OPAQUE_RATIO) -> np.ndarray:
    """A fresh Omniverse training mask (docs/datasets.md section 4), (H0, W0) bool at native size.

    instance_map: (H0, W0) uint8, label k+1 for instance k (the official label map).
    transparent: (K,) bool, instance k transparent (semantic label 2 at its first row-major pixel).
    Draws m uniform in {1..K} and m distinct instances; a transparent instance adds all its
    pixels, an opaque one the contiguous row-major run of int(n * r) of its n pixels from a start
    uniform in {0..n - int(n * r) - 1}, r ~ U(ratio). No instance -> an empty mask.
    """
    num = len(transparent)
    flat = np.zeros(instance_map.size, bool)
    if num == 0:
        return flat.reshape(instance_map.shape)
    count = int(rng.integers(1, num + 1))
    chosen = rng.choice(num, size=count, replace=False)
    labels = instance_map.reshape(-1)
    for instance in chosen:
        pixels = np.flatnonzero(labels == instance + 1)
        if pixels.size == 0:
            continue
        if transparent[instance]:
            flat[pixels] = True
        else:
            run = int(pixels.size * rng.uniform(*ratio))
            start = int(rng.integers(0, pixels.size - run))
            flat[pixels[start:start + run]] = True
    return flat.reshape(instance_map.shape)


# --------------------------------------------------------------------------------- the sample


def _plane(x: np.ndarray) -> np.ndarray:
    return x[..., 0] if x.ndim == 3 else x


def process_example(example: Mapping[str, Any], cfg: ProcessConfig,
                    rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """One stored example -> one sample of the Batch contract (no batch axis).

    example: rgb (Hs, Ws, 3) uint8; depth, depth_gt (Hs, Ws[, 1]) uint16 in units of
    depth_scale metres; mask (Hs, Ws[, 1]) non-zero = transparent; intrinsics_native (3, 3) for
    native_size (H0, W0); Omniverse also instance_map (H0, W0[, 1]) uint8 and
    instance_transparent (K,) bool. rng: required when cfg has any random step.
    """
    random_steps = cfg.augment or cfg.depth_aug or cfg.rotation_deg > 0 or (
        cfg.redraw_omniverse_mask and "instance_map" in example)
    if random_steps and rng is None:
        raise ValueError("process_example: this configuration draws random numbers; pass rng")
    hw = tuple(cfg.image_size)
    rgb = np.asarray(example["rgb"])
    depth_u = _plane(np.asarray(example["depth"]))
    gt_u = _plane(np.asarray(example["depth_gt"]))
    mask = _plane(np.asarray(example["mask"])) != 0

    if cfg.redraw_omniverse_mask and "instance_map" in example:
        native = omniverse_train_mask(_plane(np.asarray(example["instance_map"])),
                                      np.asarray(example["instance_transparent"], bool), rng)
        mask = resize_nearest(native, gt_u.shape)  # a gather: commutes with punch_holes
        depth_u = punch_holes(gt_u, mask)

    scale = float(example["depth_scale"])
    rgb = resize_rgb(rgb, hw)
    depth = depth_to_metres(resize_nearest(depth_u, hw), scale, cfg.depth_min, cfg.depth_max,
                            cfg.depth_norm)
    depth_gt = depth_to_metres(resize_nearest(gt_u, hw), scale, cfg.depth_min, cfg.depth_max,
                               cfg.depth_norm)
    mask = resize_nearest(mask, hw)
    native_hw = tuple(int(s) for s in np.asarray(example["native_size"]))
    k = scale_intrinsics(example["intrinsics_native"], native_hw, hw, cfg.intrinsics_rule)

    if cfg.augment and rng.random() < cfg.rgb_aug_prob:
        rgb_u8 = np.floor(rgb + 0.5).clip(0, 255).astype(np.uint8)
        rgb_u8 = chromatic_jitter(rgb_u8, *sample_chromatic(rng))
        rgb = apply_noise(rgb_u8, sample_noise(rng, hw)).astype(np.float32)
    if cfg.depth_aug:
        depth = depth_augmentation(depth, depth_gt, mask, rng)

    sample = {"rgb": rgb, "depth": depth, "depth_gt": depth_gt, "mask": mask, "intrinsics": k}
    if cfg.augment:
        for axis in (0, 1):  # up-down, then left-right, each with p 0.5 (official order)
            if rng.random() < 0.5:
                sample = flip(sample, axis)
    if cfg.rotation_deg > 0:
        sample = rotate(sample, float(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)))

    loss_mask, loss_mask_dilated = loss_masks(sample["depth_gt"], sample["mask"])
    return {
        "rgb": (sample["rgb"] / np.float32(255.0)).astype(np.float32),
        "depth": sample["depth"].astype(np.float32),
        "depth_gt": sample["depth_gt"].astype(np.float32),
        "mask": sample["mask"],
        "loss_mask": loss_mask,
        "loss_mask_dilated": loss_mask_dilated,
        "intrinsics": sample["intrinsics"].astype(np.float32),
        "valid": np.bool_(True),
    }
