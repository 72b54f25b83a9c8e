"""Per-sample processing against hand-computed values and independent re-derivations."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

from tdcnet_jax.data import preprocess as pp


def make_example(h=12, w=16, *, scale=1 / 1000, seed=0, native_hw=None, k=None):
    """A stored example as ``tfds.data_source`` returns it."""
    rng = np.random.default_rng(seed)
    gt = rng.integers(300, 1500, (h, w)).astype(np.uint16)
    mask = np.zeros((h, w), np.uint8)
    mask[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = 1
    k = np.array([[20.0, 0, 7.0], [0, 22.0, 5.0], [0, 0, 1]], np.float32) if k is None else k
    return {
        "rgb": rng.integers(0, 256, (h, w, 3)).astype(np.uint8),
        "depth": (gt * (1 - mask)).astype(np.uint16)[..., None],
        "depth_gt": gt[..., None],
        "depth_scale": np.float32(scale),
        "mask": mask[..., None],
        "intrinsics": k,
        "intrinsics_native": k,
        "native_size": np.array(native_hw or (h, w), np.int32),
        "scene": b"s", "view": b"v", "camera": b"c", "source": b"x",
    }


# ------------------------------------------------------------------------------------ resizing


def test_resize_1280x720_to_320x240_follows_the_opencv_formulas():
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 65535, (720, 1280)).astype(np.uint16)
    rgb = rng.integers(0, 256, (720, 1280, 3)).astype(np.uint8)
    near = pp.resize_nearest(depth, (240, 320))
    np.testing.assert_array_equal(near, depth[0::3, 0::4])  # row 3y, col 4x
    lin = pp.resize_rgb(rgb, (240, 320))
    expect = (rgb[1::3, 1::4].astype(np.float32) + rgb[1::3, 2::4]) / 2
    np.testing.assert_array_equal(lin, expect)  # exact multiples of 0.5
    stored = pp.resize_rgb_uint8(rgb, (240, 320))
    np.testing.assert_array_equal(stored, np.floor(expect + 0.5).astype(np.uint8))


def test_resize_nearest_any_ratio_and_bool():
    x = np.arange(7 * 9, dtype=np.float32).reshape(7, 9)
    out = pp.resize_nearest(x, (5, 4))
    rows = np.minimum(np.floor(np.arange(5) * 7 / 5), 6).astype(int)
    cols = np.minimum(np.floor(np.arange(4) * 9 / 4), 8).astype(int)
    np.testing.assert_array_equal(out, x[np.ix_(rows, cols)])
    m = x > 30
    np.testing.assert_array_equal(pp.resize_nearest(m, (5, 4)), m[np.ix_(rows, cols)])
    assert pp.resize_nearest(m, (5, 4)).dtype == bool


# ------------------------------------------------------------------------------------- depth


def test_units_and_strict_range_cut():
    assert pp.units_per_metre(np.float32(1 / 1000)) == 1000
    assert pp.units_per_metre(np.float32(1 / 4000)) == 4000
    assert pp.units_per_metre(np.float32(1 / 5000)) == 5000
    units = np.array([[0, 1200, 4000, 4001, 40000]], np.uint16)  # L515: 0.25 mm
    m = pp.depth_to_metres(units, np.float32(1 / 4000), 0.3, 1.0)
    np.testing.assert_array_equal(m, np.float32([[0, 0.3, 1.0, 0, 0]]))  # 0.3 and 1.0 survive
    d435 = pp.depth_to_metres(np.array([[1234]], np.uint16), np.float32(1e-3), 0.0, 10.0, 2.0)
    assert d435[0, 0] == np.float32(np.float32(1234) / np.float32(1000)) / np.float32(2.0)


def test_metres_to_units_never_saturates():
    scale = 1 / 5000
    metres = np.array([0.0, 0.30007, 10.0, 13.107, 13.2, -1.0, np.nan, np.inf, -np.inf])
    units = pp.metres_to_units(metres, scale)
    assert units.dtype == np.uint16
    np.testing.assert_array_equal(units, [0, 1500, 50000, 65535, 0, 0, 0, 0, 0])
    fine = np.linspace(0.01, 13.0, 10001)
    err = np.abs(pp.metres_to_units(fine, scale) / 5000.0 - fine)
    assert err.max() <= 0.0001 + 1e-12  # at most 0.1 mm


# -------------------------------------------------------------------------------- intrinsics


def test_intrinsics_rules():
    k = np.array([[910.0, 0, 640.0], [0, 912.0, 360.0], [0, 0, 1]])
    geo = pp.scale_intrinsics(k, (720, 1280), (240, 320), "geometric")
    off = pp.scale_intrinsics(k, (720, 1280), (240, 320), "official")
    np.testing.assert_allclose(geo, [[227.5, 0, 160], [0, 304, 120], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_array_equal(geo, off)  # they agree for 1280 x 720 sources
    # A 640 x 480 source: geometric scales by 1/2, official still by 1/4 and 1/3.
    geo = pp.scale_intrinsics(k, (480, 640), (240, 320), "geometric")
    off = pp.scale_intrinsics(k, (480, 640), (240, 320), "official")
    np.testing.assert_allclose(geo, [[455, 0, 320], [0, 456, 180], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(off, [[227.5, 0, 160], [0, 304, 120], [0, 0, 1]], rtol=1e-6)
    with pytest.raises(ValueError, match="intrinsics rule"):
        pp.scale_intrinsics(k, (480, 640), (240, 320), "nearest")


def test_flip_moves_pixel_and_mirrors_principal_point():
    h, w = 6, 8
    depth = np.zeros((h, w), np.float32)
    depth[1, 2] = 0.7
    rgb = np.zeros((h, w, 3), np.float32)
    rgb[1, 2] = (10, 20, 30)
    k = np.array([[5.0, 0, 3.0], [0, 6.0, 2.0], [0, 0, 1]], np.float32)
    sample = {"rgb": rgb, "depth": depth, "depth_gt": depth * 2, "mask": depth > 0,
              "intrinsics": k}
    lr = pp.flip(sample, 1)
    assert lr["depth"][1, w - 1 - 2] == np.float32(0.7) and lr["depth"][1, 2] == 0
    assert lr["depth_gt"][1, 5] == np.float32(1.4) and lr["mask"][1, 5]
    np.testing.assert_array_equal(lr["rgb"][1, 5], [10, 20, 30])
    assert lr["intrinsics"][0, 2] == w - 1 - 3.0 and lr["intrinsics"][1, 2] == 2.0
    ud = pp.flip(sample, 0)
    assert ud["depth"][h - 1 - 1, 2] == np.float32(0.7)
    assert ud["intrinsics"][1, 2] == h - 1 - 2.0 and ud["intrinsics"][0, 2] == 3.0
    # The mirrored K back-projects the moved pixel to the mirrored point: X' = -X.
    x = (2 - k[0, 2]) * 0.7 / k[0, 0]
    x_flipped = (5 - lr["intrinsics"][0, 2]) * 0.7 / lr["intrinsics"][0, 0]
    assert x_flipped == pytest.approx(-x)


def test_rotation_90_degrees_about_principal_point():
    depth = np.zeros((5, 5), np.float32)
    depth[2, 4] = 0.5  # right of the centre
    k = np.array([[4.0, 0, 2.0], [0, 4.0, 2.0], [0, 0, 1]], np.float32)
    sample = {"rgb": np.zeros((5, 5, 3), np.float32), "depth": depth, "depth_gt": depth,
              "mask": depth > 0, "intrinsics": k}
    out = pp.rotate(sample, 90.0)  # counter-clockwise as displayed: right -> top
    assert out["depth"][0, 2] == np.float32(0.5) and out["depth"].sum() == np.float32(0.5)
    assert out["mask"][0, 2] and out["mask"].sum() == 1
    np.testing.assert_array_equal(out["intrinsics"], k)


# ------------------------------------------------------------------------------------- masks


def test_loss_masks_by_hand():
    gt = np.full((4, 5), 1.0, np.float32)
    gt[1, 1] = 0.005  # invalid (< 1 cm)
    mask = np.zeros((4, 5), bool)
    mask[:, :3] = True
    loss, dilated = pp.loss_masks(gt, mask)
    expect_loss = mask.copy()
    expect_loss[1, 1] = False
    np.testing.assert_array_equal(loss, expect_loss)
    expect_dil = expect_loss.copy()
    for r, c in ((0, 1), (2, 1), (1, 0), (1, 2)):  # the 4-neighbours of the invalid pixel
        expect_dil[r, c] = False
    np.testing.assert_array_equal(dilated, expect_dil)  # image borders do not invalidate
    assert dilated[0, 0] and dilated[3, 0]


# --------------------------------------------------------------------------- RGB augmentation


def _hls(rgb_u8):
    return np.array([colorsys.rgb_to_hls(*(p / 255.0)) for p in rgb_u8.reshape(-1, 3)])


def test_chromatic_jitter_hue_shift_of_pure_colours():
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]]], np.uint8)
    out = pp.chromatic_jitter(rgb, 60.0, 0.0, 0.0)  # +60 OpenCV units = +120 degrees
    # red -> green -> blue -> red; L = 128/255 after 8-bit rounding, so the zero channels get 1.
    np.testing.assert_allclose(out[0].astype(int), [[1, 255, 1], [1, 1, 255], [255, 1, 1]],
                               atol=1)


def test_chromatic_jitter_lightness_and_saturation_against_colorsys():
    rng = np.random.default_rng(1)
    rgb = rng.integers(40, 216, (8, 8, 3)).astype(np.uint8)
    before = _hls(rgb)
    after = _hls(pp.chromatic_jitter(rgb, 0.0, 20.0, 0.0))
    np.testing.assert_allclose(after[:, 1] * 255, before[:, 1] * 255 + 20, atol=2.5)
    # Saturation is kept (the official float32 path would grey the image out).
    np.testing.assert_allclose(after[:, 2], before[:, 2], atol=0.03)
    grey = np.full((2, 2, 3), 120, np.uint8)
    out = pp.chromatic_jitter(grey, 0.0, 0.0, 51.0)  # S 0 -> 51 at hue 0 (red)
    expect = np.array(colorsys.hls_to_rgb(0.0, 120 / 255, 51 / 255)) * 255
    np.testing.assert_allclose(out[0, 0], expect, atol=1)


def test_gaussian_noise_and_motion_blur_by_hand():
    rgb = np.array([[[100, 250, 5]]], np.uint8)
    np.testing.assert_array_equal(pp.add_gaussian_noise(rgb, np.array([[20.7]])),
                                  [[[120, 255, 25]]])
    np.testing.assert_array_equal(pp.add_gaussian_noise(rgb, np.array([[-10.2]])),
                                  [[[89, 239, 0]]])
    img = np.random.default_rng(2).integers(0, 256, (9, 11, 3)).astype(np.uint8)
    for size, horizontal in ((3, True), (5, False)):
        r = size // 2
        padded = np.pad(img.astype(np.float64), ((0, 0), (r, r), (0, 0)) if horizontal
                        else ((r, r), (0, 0), (0, 0)), mode="reflect")  # = reflect-101
        axis = 1 if horizontal else 0
        expect = sum(np.take(padded, range(i, i + img.shape[axis]), axis=axis)
                     for i in range(size)) / size
        got = pp.motion_blur(img, size, horizontal).astype(np.float64)
        assert np.abs(got - expect).max() <= 0.5 + 1e-9


# --------------------------------------------------------------------------- depth augmentation


def test_depth_refill_by_hand():
    depth = np.full((20, 20), 1.0, np.float32)
    gt = np.full((20, 20), 2.0, np.float32)
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    ellipses = [((7, 7), (1, 1), 0), ((12, 12), (1, 1), 0)]  # inpaint refill, then GT refill
    out = pp.refill_ellipses(depth, gt, mask, ellipses)
    np.testing.assert_array_equal(out[~mask], 1.0)  # outside the mask: untouched
    assert out[7, 7] == pytest.approx(1.0, abs=1 / 255)  # inpainted from the 1.0 surround
    assert out[12, 12] == 2.0  # GT
    far = np.ones((20, 20), bool)
    far[4:11, 4:11] = far[9:16, 9:16] = False
    np.testing.assert_array_equal(out[mask & far], 0.0)  # the rest of the hole stays empty


def test_sample_ellipses_count_and_centres():
    mask = np.zeros((40, 50), bool)
    mask[5:30, 10:50] = True  # 1000 pixels -> int(0.004 * 1000) = 4 ellipses
    ellipses = pp.sample_ellipses(mask, np.random.default_rng(0))
    assert len(ellipses) == 4
    for (col, row), (a, b), angle in ellipses:
        assert mask[row, col] and a >= 0 and b >= 0 and 0 <= angle < 360
    assert pp.sample_ellipses(np.zeros((5, 5), bool), np.random.default_rng(0)) == []


# ---------------------------------------------------------------------------------- Omniverse


def _omniverse_instances():
    inst = np.zeros((8, 10), np.uint8)
    inst[1:3, 1:4] = 1  # transparent, 6 pixels
    inst[4:8, 2:7] = 2  # opaque, 20 pixels
    return inst, np.array([True, False, False])  # instance 3 has no pixel


def test_omniverse_train_mask_structure():
    inst, flags = _omniverse_instances()
    opaque = np.flatnonzero(inst.reshape(-1) == 2)
    seen_transparent = seen_opaque = 0
    for index in range(60):
        m = pp.omniverse_train_mask(inst, flags, pp.sample_rng(0, 0, 7, index)).reshape(-1)
        assert not m[inst.reshape(-1) == 0].any()
        t = m[inst.reshape(-1) == 1]
        assert t.all() or not t.any()  # a transparent object is all in or all out
        seen_transparent += t.all()
        run = np.flatnonzero(m[opaque])
        if run.size:  # a contiguous row-major band of int(20 r) pixels, r in [0.3, 0.7)
            seen_opaque += 1
            assert run[-1] - run[0] + 1 == run.size and 6 <= run.size <= 13
    assert seen_transparent and seen_opaque


def test_omniverse_mask_changes_with_epoch_fixed_for_seed_and_epoch():
    inst, flags = _omniverse_instances()

    def mask(seed, epoch):
        return pp.omniverse_train_mask(inst, flags, pp.sample_rng(seed, epoch, 3, 5))

    np.testing.assert_array_equal(mask(1, 2), mask(1, 2))
    assert any(not np.array_equal(mask(1, 0), mask(1, e)) for e in range(1, 6))
    assert pp.omniverse_train_mask(inst, np.zeros(0, bool), pp.sample_rng(0, 0, 0, 0)).sum() == 0


# -------------------------------------------------------------------------- the whole sample


def test_process_example_eval_resize_units_masks_intrinsics():
    ex = make_example(12, 16)
    cfg = pp.ProcessConfig(image_size=(6, 8), depth_min=0.0, depth_max=1.2)
    out = pp.process_example(ex, cfg)
    gt_u = ex["depth_gt"][..., 0][0::2, 0::2]  # 2x nearest = every other pixel
    expect_gt = gt_u.astype(np.float32) / np.float32(1000)
    expect_gt[expect_gt > 1.2] = 0
    np.testing.assert_array_equal(out["depth_gt"], expect_gt)
    np.testing.assert_array_equal(out["mask"], ex["mask"][0::2, 0::2, 0] != 0)
    np.testing.assert_array_equal(out["depth"][out["mask"]], 0)
    rgb = ex["rgb"].astype(np.float32)
    expect_rgb = (rgb[0::2, 0::2] + rgb[1::2, 0::2] + rgb[0::2, 1::2] + rgb[1::2, 1::2]) / 4
    np.testing.assert_allclose(out["rgb"], expect_rgb / 255, atol=1e-6)
    np.testing.assert_allclose(out["intrinsics"], [[10, 0, 3.5], [0, 11, 2.5], [0, 0, 1]])
    np.testing.assert_array_equal(out["loss_mask"], out["mask"] & (out["depth_gt"] >= 0.01))
    assert out["valid"] and out["rgb"].dtype == np.float32 and out["depth"].dtype == np.float32
    official = pp.process_example(ex, pp.ProcessConfig(image_size=(6, 8),
                                                       intrinsics_rule="official"))
    np.testing.assert_allclose(official["intrinsics"][0], [20 * 8 / 1280, 0, 7 * 8 / 1280])


def test_augmentation_flips_are_consistent_and_deterministic():
    ex = make_example(12, 16, seed=3)
    plain = pp.process_example(ex, pp.ProcessConfig(image_size=(12, 16)))
    cfg = pp.ProcessConfig(image_size=(12, 16), augment=True, rgb_aug_prob=0.0)
    seen = set()
    for index in range(12):
        out = pp.process_example(ex, cfg, pp.sample_rng(0, 0, 1, index))
        again = pp.process_example(ex, cfg, pp.sample_rng(0, 0, 1, index))
        for key in out:
            np.testing.assert_array_equal(out[key], again[key])
        matches = []
        for ud in (False, True):
            for lr in (False, True):
                ref = dict(plain)
                for key in ("rgb", "depth", "depth_gt", "mask", "loss_mask",
                            "loss_mask_dilated"):
                    ref[key] = plain[key][::-1 if ud else 1, ::-1 if lr else 1]
                if all(np.array_equal(out[k], ref[k]) for k in ref if k != "intrinsics"):
                    matches.append((ud, lr))
        assert len(matches) == 1
        ud, lr = matches[0]
        seen.add(matches[0])
        k = plain["intrinsics"]
        assert out["intrinsics"][0, 2] == pytest.approx(15 - k[0, 2] if lr else k[0, 2])
        assert out["intrinsics"][1, 2] == pytest.approx(11 - k[1, 2] if ud else k[1, 2])
    assert len(seen) >= 3


def test_augmented_sample_depends_on_seed_epoch_index_only():
    ex = make_example(12, 16, seed=4)
    cfg = pp.ProcessConfig(image_size=(12, 16), augment=True, rgb_aug_prob=1.0, depth_aug=True)
    a = pp.process_example(ex, cfg, pp.sample_rng(5, 1, 2, 3))
    b = pp.process_example(ex, cfg, pp.sample_rng(5, 1, 2, 3))
    c = pp.process_example(ex, cfg, pp.sample_rng(5, 2, 2, 3))
    np.testing.assert_array_equal(a["rgb"], b["rgb"])
    assert not np.array_equal(a["rgb"], c["rgb"])
    with pytest.raises(ValueError, match="pass rng"):
        pp.process_example(ex, cfg)
