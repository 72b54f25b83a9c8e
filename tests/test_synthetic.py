"""The built-in synthetic dataset: exact geometry, sensor behaviour, files, determinism, TFDS.

Truths used: closed-form depth of a plane, a sphere and flat tops seen through a pinhole camera
(derived here, in the camera frame, independently of the renderer's world-frame code); renders of
the same scene with the glass made opaque or removed; the spec's TransCG layout and units.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import cv2
import numpy as np
import pytest

from tdcnet_jax.commands import prepare as prepare_command
from tdcnet_jax.data import layouts
from tdcnet_jax.data.synthetic import render as sr
from tdcnet_jax.data.synthetic import scenes as sc
from tdcnet_jax.data.synthetic import sensor as ss
from tdcnet_jax.errors import UserError

F = np.float32
HW = (240, 320)


def _plain_scene(shapes=()) -> sr.Scene:
    """A uniform grey table lit from above, with ``shapes`` on it."""
    light = np.array([0.3, 0.2, 0.9], F)
    lighting = sr.Lighting(direction=light / np.linalg.norm(light), color=np.full(3, 0.8, F),
                           ambient=np.full(3, 0.3, F), env_floor=np.full(3, 0.3, F),
                           env_ceiling=np.full(3, 0.8, F))
    return sr.Scene(tuple(shapes), sr.Material(colors=np.full((2, 3), 0.5, F)), lighting)


def _shape(kind, center, size, transparent=False, yaw=0.0) -> sr.Shape:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], F)
    return sr.Shape(kind, np.asarray(center, F), rot, np.asarray(size, F),
                    sr.Material(colors=np.full((2, 3), 0.6, F)), transparent=transparent)


def _camera(distance, tilt_deg, azimuth=0.0, sensor=ss.D435) -> sr.Camera:
    rot, pos = sc.look_at_pose(np.zeros(3), distance, np.radians(tilt_deg), azimuth)
    return sr.Camera(sc.render_intrinsics(sensor, HW), rot, pos, *HW)


def _pixel_rays(k: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 camera-frame rays ((u - cx) / fx, (v - cy) / fy, 1)."""
    v, u = np.mgrid[0:HW[0], 0:HW[1]].astype(np.float64)
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)


def _without_glass(scene: sr.Scene) -> sr.Scene:
    return dataclasses.replace(scene, shapes=tuple(s for s in scene.shapes if not s.transparent))


# ----------------------------------------------------------------------- exact ground truth


@pytest.mark.parametrize("distance,tilt_deg", [(0.6, 0.0), (0.7, 30.0), (0.5, 40.0)])
def test_table_depth_is_the_analytic_plane(distance, tilt_deg):
    # Looking at the origin from azimuth 0: image rows tilt about the camera x axis, so the
    # plane's z-depth at row v is h / (cos t + sin t (v - cy) / fy), h = d cos t.
    cam = _camera(distance, tilt_deg)
    view = sr.render(_plain_scene(), cam)
    t = np.radians(tilt_deg)
    k = cam.intrinsics
    v = np.arange(HW[0], dtype=np.float64)[:, None]
    expected = distance * np.cos(t) / (np.cos(t) + np.sin(t) * (v - k[1, 2]) / k[1, 1])
    np.testing.assert_allclose(view.depth, np.broadcast_to(expected, HW), rtol=1e-6)
    assert (view.index == sr.TABLE).all() and not view.transparent.any()


@pytest.mark.parametrize("sensor", ss.SENSORS, ids=lambda s: s.name)
def test_written_gt_depth_is_the_plane_in_the_camera_units(sensor):
    tilt = np.radians(25.0)
    rig = sc.look_at_pose(np.zeros(3), 0.65, tilt, 0.0)
    arrays = sc.view_arrays(_plain_scene(), rig, sensor, np.random.default_rng(0), HW)
    cam = sc.sensor_camera(sensor, *rig, HW)  # the L515 sits off the rig centre
    k = cam.intrinsics
    v = np.arange(HW[0], dtype=np.float64)[:, None]
    plane_m = cam.position[2] / (np.cos(tilt) + np.sin(tilt) * (v - k[1, 2]) / k[1, 1])
    assert arrays["depth_gt"].dtype == np.uint16
    err_units = np.abs(arrays["depth_gt"] - plane_m * sensor.depth_scale)
    assert err_units.max() <= 0.5 + 1e-3  # rounding to the camera's unit (1 or 0.25 mm)


def test_sphere_depth_and_mask_are_analytic():
    r = 0.05
    center = np.array([0.02, -0.03, r])
    cam = _camera(0.6, 25.0, azimuth=0.7)
    view = sr.render(_plain_scene([_shape("sphere", center, [r, r, r], transparent=True)]), cam)
    # Ray z * d (camera frame) meets |X - C| = r where q z^2 - 2 p z + |C|^2 - r^2 = 0.
    rays = _pixel_rays(cam.intrinsics)
    c_cam = cam.rotation.T @ (center - cam.position)
    q, p = (rays * rays).sum(-1), rays @ c_cam
    disc = p * p - q * (c_cam @ c_cam - r * r)
    on_sphere = disc > 0
    assert on_sphere.sum() > 1000
    np.testing.assert_array_equal(view.transparent, on_sphere)
    np.testing.assert_array_equal(view.index == 0, on_sphere)
    z = (p - np.sqrt(np.maximum(disc, 0))) / q
    np.testing.assert_allclose(view.depth[on_sphere], z[on_sphere], atol=2e-5)
    # The nearest point of the sphere is its top only when looking straight down; here the
    # minimum over pixels is |C| - r (the point on the line of sight to the centre).
    assert view.depth[on_sphere].min() <= np.linalg.norm(c_cam) - r + 1e-3


@pytest.mark.parametrize("kind,size", [("box", (0.04, 0.03, 0.05)), ("cylinder", (0.035, 0.035,
                                                                               0.06))])
def test_flat_top_depth_is_camera_height_minus_object_height(kind, size):
    a, b, c = size
    cam = _camera(0.6, 0.0)  # straight down from 0.6 m
    shape = _shape(kind, (0.01, 0.02, c), size, yaw=0.3)
    view = sr.render(_plain_scene([shape]), cam)
    top = 0.6 - 2 * c
    world = cam.position + top * (_pixel_rays(cam.intrinsics) @ cam.rotation.T)
    local = (world - shape.center) @ shape.rotation  # rows: R^T (x - c)
    margin = 1e-4
    if kind == "box":
        on_top = (np.abs(local[..., 0]) < a - margin) & (np.abs(local[..., 1]) < b - margin)
    else:
        on_top = np.hypot(local[..., 0], local[..., 1]) < a - margin
    assert on_top.sum() > 500
    np.testing.assert_allclose(view.depth[on_top], top, atol=1e-6)
    assert (view.index[on_top] == 0).all()


# ----------------------------------------------------------------- glass: mask and sensor


def _random_views(n, sensor=ss.D435, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        scene = sc.sample_scene(rng)
        rig = sc.sample_rig_pose(rng, scene)
        cam = sc.sensor_camera(sensor, *rig, HW)
        yield scene, cam, sr.render(scene, cam), rng


def test_mask_covers_exactly_the_transparent_objects():
    for scene, cam, view, _ in _random_views(3):
        opaque = dataclasses.replace(scene, shapes=tuple(
            dataclasses.replace(s, transparent=False) for s in scene.shapes))
        solid = sr.render(opaque, cam)
        glass_ids = [i for i, s in enumerate(scene.shapes) if s.transparent]
        assert view.transparent.any()
        np.testing.assert_array_equal(view.transparent, np.isin(solid.index, glass_ids))
        np.testing.assert_array_equal(view.depth, solid.depth)  # GT includes the glass
        assert not np.array_equal(view.rgb, solid.rgb)
        # What lies behind the glass is the scene without it.
        behind = sr.render(_without_glass(scene), cam)
        np.testing.assert_allclose(view.background_depth, behind.depth, atol=1e-6)


@pytest.mark.parametrize("sensor", ss.SENSORS, ids=lambda s: s.name)
def test_raw_depth_over_glass_has_holes_and_reads_the_background(sensor):
    for scene, cam, view, rng in _random_views(3, sensor, seed=1):
        behind = sr.render(_without_glass(scene), cam).depth
        raw = ss.raw_depth(view, sensor, rng)
        for i in np.unique(view.index[view.transparent]):
            obj = view.index == i
            assert (raw[obj] == 0).mean() >= 0.5, f"object {i}: too few holes"
        rest = view.transparent & (raw > 0)
        assert rest.sum() > 20
        sigma = ss.noise_sigma(sensor, behind)
        assert (np.abs(raw - behind)[rest] <= 8 * sigma[rest]).all()
        assert (raw[rest] > view.depth[rest]).mean() > 0.95  # behind the glass, not on it
        clean = dataclasses.replace(sensor, noise=(0.0, 0.0))
        raw_clean = ss.raw_depth(view, clean, np.random.default_rng(0))
        rest_clean = view.transparent & (raw_clean > 0)
        np.testing.assert_array_equal(raw_clean[rest_clean], behind[rest_clean])


@pytest.mark.parametrize("sensor", ss.SENSORS, ids=lambda s: s.name)
def test_opaque_depth_is_noisy_with_dropouts_at_edges(sensor):
    z_scores, drop_edge, drop_flat = [], [], []
    for _, _, view, rng in _random_views(3, sensor, seed=2):
        raw = ss.raw_depth(view, sensor, rng)
        edges, _ = ss.depth_edges(view.background_depth)
        near_edge = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        opaque = ~view.transparent
        flat = opaque & ~near_edge & (view.albedo_luma >= 0.1)
        ok = flat & (raw > 0)
        sigma = ss.noise_sigma(sensor, view.depth)
        z_scores.append(((raw - view.depth) / sigma)[ok])
        drop_edge.append(raw[opaque & edges] == 0)
        drop_flat.append(raw[flat] == 0)
    z = np.concatenate(z_scores)
    assert 0.6 < z.std() < 1.4 and abs(z.mean()) < 0.3  # noise of the modelled size
    p_edge, p_flat = np.concatenate(drop_edge).mean(), np.concatenate(drop_flat).mean()
    assert p_flat < 0.01 and p_edge > 10 * p_flat


def _clean(sensor):
    """``sensor`` without noise or random dropouts: what remains is the glass's failure kind."""
    return dataclasses.replace(sensor, noise=(0.0, 0.0), speckle_dropout=0.0, edge_dropout=0.0,
                               stereo_shadow=0, flying_pixels=0.0, dark_dropout=0.0)


@pytest.mark.parametrize("sensor", ss.SENSORS, ids=lambda s: s.name)
def test_see_through_glass_reads_the_background_everywhere_inside_the_mask(sensor):
    for scene, cam, view, _ in _random_views(2, sensor, seed=3):
        behind = sr.render(_without_glass(scene), cam).depth
        raw = ss.raw_depth(view, _clean(sensor), np.random.default_rng(0), "see_through")
        glass = view.transparent & (behind > 0)
        assert glass.sum() > 100
        np.testing.assert_array_equal(raw[glass], behind[glass])  # no holes, no glass surface
        np.testing.assert_array_equal(raw[~view.transparent], view.depth[~view.transparent])


def test_refracted_glass_reads_the_background_lengthened_and_biases_a_band_around_it():
    for scene, cam, view, _ in _random_views(2, ss.D435, seed=4):
        behind = sr.render(_without_glass(scene), cam).depth
        raw = ss.raw_depth(view, _clean(ss.D435), np.random.default_rng(0), "refracted")
        glass = view.transparent & (behind > 0)
        ratio = raw[glass] / behind[glass] - 1
        bias = ss.REFRACTION_BIAS
        assert (ratio >= 0.5 * bias - 1e-6).all() and (ratio <= 1.5 * bias + 1e-6).all()
        band = cv2.dilate(view.transparent.astype(np.uint8),
                          np.ones((2 * ss.REFRACTION_BAND + 1,) * 2, np.uint8)) > 0
        band &= ~view.transparent & (view.depth > 0)
        assert band.sum() > 50
        band_ratio = raw[band] / view.depth[band] - 1
        assert (band_ratio >= 0.25 * bias - 1e-6).all() and (band_ratio <= 0.75 * bias + 1e-6).all()
        far = ~band & ~view.transparent
        np.testing.assert_array_equal(raw[far], view.depth[far])


def test_partial_returns_read_the_glass_the_background_or_nothing_in_their_shares():
    shares = []
    for scene, cam, view, _ in _random_views(2, ss.L515, seed=5):
        behind = sr.render(_without_glass(scene), cam).depth
        raw = ss.raw_depth(view, _clean(ss.L515), np.random.default_rng(0), "partial")
        glass = view.transparent & (behind > 0)
        front = glass & (raw == view.depth)
        back = glass & (raw == behind) & ~front
        none = glass & (raw == 0)
        assert (front | back | none).sum() == glass.sum()  # each pixel one of the three
        shares.append([front.sum(), back.sum(), none.sum()])
    front, back, none = np.sum(shares, axis=0) / np.sum(shares)
    assert abs(front - ss.PARTIAL_FRONT) < 0.05 and abs(back - ss.PARTIAL_BEHIND) < 0.05
    with pytest.raises(ValueError, match="expected one of"):
        ss.raw_depth(view, ss.L515, np.random.default_rng(0), "mirror")


def test_glass_kind_is_a_generator_setting_recorded_only_when_not_the_default():
    assert "glass" not in sc.GeneratorConfig().to_json()
    assert sc.GeneratorConfig(glass="see_through").to_json()["glass"] == "see_through"
    with pytest.raises(UserError, match="GeneratorConfig.glass"):
        sc.GeneratorConfig(glass="mirror")


def test_sensor_model_rejects_too_few_holes():
    with pytest.raises(ValueError, match="hole_fraction"):
        dataclasses.replace(ss.D435, hole_fraction=(0.3, 0.9))


# ------------------------------------------------------------------------ files and seeds


def _read(path: pathlib.Path) -> np.ndarray:
    image = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


@pytest.fixture(scope="module")
def raw_dirs(tmp_path_factory):
    """The same small config generated twice (1 and 2 worker processes) and with another seed."""
    root = tmp_path_factory.mktemp("synthetic_raw")
    cfg = sc.GeneratorConfig(num_scenes=3, seed=5, perspectives=2)
    metas = {
        "a": sc.generate_raw(root / "a", cfg, workers=1),
        "b": sc.generate_raw(root / "b", cfg, workers=2),
        "c": sc.generate_raw(root / "c", dataclasses.replace(cfg, seed=6), workers=1),
    }
    return root, cfg, metas


def _files(folder: pathlib.Path) -> dict[str, bytes]:
    return {os.fspath(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_scenes(raw_dirs):
    root, _, _ = raw_dirs
    a, b, c = (_files(root / k) for k in "abc")
    assert len(a) == 3 + 3 * (1 + 2 * 2 * 4)  # metadata, 2 intrinsics; per scene: metadata + files
    assert a == b
    rgb = [k for k in a if "rgb" in k]
    assert all(a[k] != c[k] for k in rgb)


def test_layout_follows_the_transcg_spec(raw_dirs):
    root, cfg, metas = raw_dirs
    raw = root / "a"
    meta = json.loads((raw / "metadata.json").read_text())
    assert meta == metas["a"]
    assert meta["total_scenes"] == 3 and meta["perspective_num"] == 2
    assert meta["train"] == [1, 2] and meta["test"] == [3]
    counts = {"train": 0, "test": 0}
    for k in range(1, 4):
        scene_meta = json.loads((raw / f"scene{k}" / "metadata.json").read_text())
        assert scene_meta["type"] == "cluttered"
        assert scene_meta["split"] == ("train" if k in meta["train"] else "test")
        for cam in ("D435", "L515"):
            views = scene_meta[f"{cam}_valid_perspective_list"]
            assert set(views) <= {0, 1}
            counts[scene_meta["split"]] += len(views)
    assert counts == {"train": meta["train_samples"], "test": meta["test_samples"]}
    for sensor in ss.SENSORS:
        k = np.load(raw / "camera_intrinsics" / layouts.TRANSCG_CAMERA_FILES[sensor.camera_id])
        assert k.shape == (3, 3)
        np.testing.assert_array_equal(k, sensor.intrinsics)
    view = raw / "scene1" / "0"
    for c in (1, 2):
        rgb, depth = _read(view / f"rgb{c}.png"), _read(view / f"depth{c}.png")
        gt, mask = _read(view / f"depth{c}-gt.png"), _read(view / f"depth{c}-gt-mask.png")
        assert rgb.shape == (720, 1280, 3) and rgb.dtype == np.uint8
        assert depth.shape == gt.shape == mask.shape == (720, 1280)
        assert depth.dtype == gt.dtype == np.uint16 and mask.dtype == np.uint8
        assert set(np.unique(mask)) <= {0, 255}
        # Each rendered pixel fills a 3 x 4 block, so the 240 x 320 gather is lossless.
        for image in (rgb, depth, gt, mask):
            np.testing.assert_array_equal(image, sc._upsample(image[::3, ::4], HW))


def test_files_hold_the_rendered_view(raw_dirs):
    root, cfg, _ = raw_dirs
    scene, rigs, rngs = sc.scene_plan(cfg, "train", 1)  # scene2
    arrays = sc.view_arrays(scene, rigs[1], ss.L515, rngs[1][1], cfg.render_size)
    view = root / "a" / "scene2" / "1"
    np.testing.assert_array_equal(_read(view / "rgb2.png")[::3, ::4, ::-1], arrays["rgb"])
    for name, key in (("depth2.png", "depth"), ("depth2-gt.png", "depth_gt"),
                      ("depth2-gt-mask.png", "mask")):
        np.testing.assert_array_equal(_read(view / name)[::3, ::4], arrays[key])
    gt_m = arrays["depth_gt"] / ss.L515.depth_scale
    assert 0.2 < np.median(gt_m) < 1.6  # quarter-millimetres, as TransCG's L515 PNGs


def test_splits_come_from_disjoint_seeds():
    cfg = sc.GeneratorConfig(num_scenes=40, seed=0)
    def layout(split, i):
        scene, _, _ = sc.scene_plan(cfg, split, i)
        return tuple(np.round(np.concatenate([s.center for s in scene.shapes]), 6))
    train = {layout("train", i) for i in range(40 - cfg.num_test)}
    test = {layout("test", i) for i in range(cfg.num_test)}
    assert len(train) == 40 - cfg.num_test and len(test) == cfg.num_test == 8
    assert not train & test


def test_existing_raw_is_left_alone_and_a_different_config_is_refused(raw_dirs):
    root, cfg, metas = raw_dirs
    raw = root / "a"
    before = {p: p.stat().st_mtime_ns for p in raw.rglob("*") if p.is_file()}
    assert sc.generate_raw(raw, cfg, workers=1) == metas["a"]
    assert {p: p.stat().st_mtime_ns for p in raw.rglob("*") if p.is_file()} == before
    with pytest.raises(ValueError, match="metadata.json was generated with"):
        sc.generate_raw(raw, dataclasses.replace(cfg, num_scenes=4), workers=1)


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="render_size"):
        sc.GeneratorConfig(render_size=(250, 320))
    with pytest.raises(ValueError, match="num_scenes"):
        sc.GeneratorConfig(num_scenes=1)


# ------------------------------------------------------- through the TransCG builder and pipeline


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    from tdcnet_jax.data import synthetic  # noqa: PLC0415 (imports TFDS)

    data_dir = tmp_path_factory.mktemp("synthetic_tfds")
    path = synthetic.prepare(data_dir, num_scenes=4, seed=3, keep_raw=True, workers=1,
                             num_threads=2)
    return data_dir, path, sc.GeneratorConfig(num_scenes=4, seed=3)


def _data_config(data_dir, **overrides):
    from configs import default  # noqa: PLC0415

    data = default.get_config().data
    data.data_dir = os.fspath(data_dir)
    data.train = "synthetic_transparent:train"
    data.num_workers = 0
    data.val_fraction = 0.0
    data.update(overrides)
    return data


def _plans(cfg: sc.GeneratorConfig):
    """{(scene folder, view, camera name): (scene, rig, rng)} as generate_scene draws them."""
    n_train = cfg.num_scenes - cfg.num_test
    plans = {}
    for k in range(cfg.num_scenes):
        split, index = ("train", k) if k < n_train else ("test", k - n_train)
        scene, rigs, rngs = sc.scene_plan(cfg, split, index)
        for p, rig in enumerate(rigs):
            for sensor, rng in zip(ss.SENSORS, rngs[p]):
                plans[(f"scene{k + 1}", str(p), sensor.name)] = (scene, rig, rng, sensor)
    return plans


def test_builder_stores_the_rendered_views_in_transcg_units(prepared):
    import tensorflow_datasets as tfds  # noqa: PLC0415

    data_dir, path, cfg = prepared
    raw_meta = json.loads((data_dir / "synthetic_transparent" / "raw" / "metadata.json")
                          .read_text())
    plans = _plans(cfg)
    for split in ("train", "test"):
        source = tfds.data_source("synthetic_transparent/resized", split=split,
                                  data_dir=os.fspath(data_dir))
        assert len(source) == raw_meta[f"{split}_samples"]
        order = [(ex["scene"], ex["camera"]) for ex in (source[i] for i in range(len(source)))]
        expected = []  # TransCG order: per scene, D435 views then L515 views
        for k in raw_meta[split]:
            scene_meta = json.loads((data_dir / "synthetic_transparent" / "raw" / f"scene{k}"
                                     / "metadata.json").read_text())
            for cam in ("D435", "L515"):
                expected += [(f"scene{k}", cam)] * len(scene_meta[f"{cam}_valid_perspective_list"])
        assert [(s.decode() if isinstance(s, bytes) else s,
                 c.decode() if isinstance(c, bytes) else c) for s, c in order] == expected
    ex = source[len(source) - 1]  # the last test sample: an L515 view if there is one
    key = tuple(ex[k].decode() if isinstance(ex[k], bytes) else ex[k]
                for k in ("scene", "view", "camera"))
    scene, rig, rng, sensor = plans[key]
    arrays = sc.view_arrays(scene, rig, sensor, rng, HW)
    np.testing.assert_array_equal(ex["rgb"], arrays["rgb"])
    np.testing.assert_array_equal(ex["depth"][..., 0], arrays["depth"])
    np.testing.assert_array_equal(ex["depth_gt"][..., 0], arrays["depth_gt"])
    np.testing.assert_array_equal(ex["mask"][..., 0] != 0, arrays["mask"] != 0)
    assert ex["depth_scale"] == pytest.approx(1.0 / sensor.depth_scale)
    np.testing.assert_array_equal(ex["native_size"], [720, 1280])
    np.testing.assert_allclose(ex["intrinsics_native"], sensor.intrinsics, rtol=1e-6)
    np.testing.assert_allclose(ex["intrinsics"], sc.render_intrinsics(sensor, HW), rtol=1e-6)


@pytest.mark.parametrize("rule", ["geometric", "official"])
def test_pipeline_batches_have_metres_and_the_right_intrinsics(prepared, rule):
    from tdcnet_jax.data import pipeline  # noqa: PLC0415

    data_dir, _, cfg = prepared
    plans = _plans(cfg)
    loader = pipeline.make_eval_loader(_data_config(data_dir, intrinsics_rule=rule),
                                       "synthetic_transparent:train", 2, process_index=0,
                                       process_count=1, with_ids=True)
    seen = 0
    for batch, ids in loader:
        for b, sample_id in enumerate(ids):
            if not batch["valid"][b]:
                continue
            _, scene_id, view_id, cam = str(sample_id).split("/")
            scene, rig, _, sensor = plans[(scene_id, view_id, cam)]
            camera = sc.sensor_camera(sensor, *rig, HW)
            gt = batch["depth_gt"][b]
            k = batch["intrinsics"][b].astype(np.float64)
            # Independent of the renderer: back-project the batch's GT with the batch's K and
            # the known pose; wherever the first surface is the table, it must land on z = 0.
            table = sr.render(scene, camera).index == sr.TABLE
            world = camera.position + gt[..., None] * (_pixel_rays(k) @ camera.rotation.T)
            assert table.mean() > 0.3
            # GT is rounded to half a PNG unit along z; |world z per unit of depth| <= |ray|,
            # < 1.09 in this field of view: 0.6 units. A K off by half a pixel gives > 0.8.
            assert np.abs(world[..., 2][table]).max() <= 0.6 / sensor.depth_scale
            assert (world[..., 2] > -2e-3).all()  # nothing below the table
            mask = batch["mask"][b]
            assert mask.any() and (batch["depth"][b][mask] == 0).mean() >= 0.5
            np.testing.assert_array_equal(batch["loss_mask"][b], mask & (gt >= 0.01))
            assert batch["rgb"][b].dtype == np.float32 and 0 <= batch["rgb"][b].min()
            assert batch["rgb"][b].max() <= 1
            seen += 1
    assert seen == loader.num_examples


def test_training_loader_reads_the_synthetic_split(prepared):
    from tdcnet_jax.data import pipeline  # noqa: PLC0415

    data_dir, _, _ = prepared
    loader = pipeline.make_train_loader(_data_config(data_dir), 2, 0, num_epochs=1,
                                        process_index=0, process_count=1)
    batch = next(iter(loader))
    assert batch["rgb"].shape == (2, 240, 320, 3) and batch["depth"].shape == (2, 240, 320)
    assert batch["intrinsics"].shape == (2, 3, 3) and batch["mask"].any()
    valid = batch["depth_gt"][batch["depth_gt"] > 0]
    assert 0.2 < np.median(valid) < 1.6  # metres


def test_second_prepare_does_nothing_and_other_arguments_are_refused(prepared, capsys):
    from tdcnet_jax.data import synthetic  # noqa: PLC0415

    data_dir, path, _ = prepared
    folder = data_dir / "synthetic_transparent"
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}
    assert prepare_command.main(["--dataset", "synthetic", "--data_dir", os.fspath(data_dir),
                         "--num_scenes", "4", "--seed", "3"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()} == before
    with pytest.raises(ValueError, match="generated with"):
        synthetic.prepare(data_dir, num_scenes=5, seed=3)


def test_first_use_refuses_scenes_generated_with_other_settings(prepared):
    from tdcnet_jax.data import prepare  # noqa: PLC0415

    data_dir, _, _ = prepared
    folder = data_dir / "synthetic_transparent"
    data = _data_config(data_dir)
    specs = ["synthetic_transparent:train"]
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}
    prepare.ensure_prepared(data, specs, synthetic_scenes=4, synthetic_seed=3,
                            synthetic_sensors="D435,L515")
    for other in ({"synthetic_scenes": 5, "synthetic_seed": 3},
                  {"synthetic_scenes": 4, "synthetic_seed": 0},
                  {"synthetic_scenes": 4, "synthetic_seed": 3, "synthetic_sensors": "D435"}):
        with pytest.raises(prepare.PreparationError) as e:
            prepare.ensure_prepared(data, specs, **other)
        assert str(e.value).startswith(f"{folder} holds synthetic_transparent generated with")
        assert "use another data_dir or delete" in str(e.value)
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()} == before


def test_loader_batches_follow_the_batch_contract(prepared):
    from tdcnet_jax import batch as batch_lib  # noqa: PLC0415
    from tdcnet_jax.data import pipeline  # noqa: PLC0415

    data_dir, _, _ = prepared
    train = pipeline.make_train_loader(_data_config(data_dir), 2, 0, num_epochs=1,
                                       process_index=0, process_count=1)
    assert batch_lib.check_batch(next(iter(train)), "train batch") == (2, 240, 320)
    evaluation = pipeline.make_eval_loader(_data_config(data_dir), "synthetic_transparent:test",
                                           3, process_index=0, process_count=1)
    assert batch_lib.check_batch(next(iter(evaluation)), "eval batch") == (3, 240, 320)
