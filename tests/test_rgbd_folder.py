"""The rgbd_folder builder on small trees made here: a good layout, then each bad one."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds

from tdcnet_jax.data import files, layouts, rgbd_folder
from tdcnet_jax.data import preprocess as pp

H, W = 12, 16
K = np.array([[10.0, 0, 7.5], [0, 10.5, 5.5], [0, 0, 1]])
GT_MM = 800


def _frame(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((H, W), bool)
    mask[3:7, 4 + seed % 5:9 + seed % 5] = True
    gt = np.full((H, W), GT_MM + seed, np.uint16)
    raw = np.where(mask, 0, gt + 5).astype(np.uint16)
    return dict(rgb=rng.integers(0, 256, (H, W, 3)).astype(np.uint8), depth=raw, depth_gt=gt,
                mask=mask)


def write_tree(root, scenes=("a", "b", "c", "d", "e"), frames=("0", "1"), masks=True):
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(json.dumps({  # pyrealsense2's keys, a RealSense scale
        "fx": K[0, 0], "fy": K[1, 1], "ppx": K[0, 2], "ppy": K[1, 2], "width": W, "height": H,
        "depth_scale": "d435", "name": "D435"}))
    for i, scene in enumerate(scenes):
        for j, frame in enumerate(frames):
            f = _frame(10 * i + j)
            layouts.write_rgbd_folder_frame(root, scene, frame, rgb=f["rgb"], depth=f["depth"],
                                            depth_gt=f["depth_gt"],
                                            mask=f["mask"] if masks else None)
    return root


def test_good_layout_split_order_and_features(tmp_path):
    src = write_tree(tmp_path / "src")
    dst = tmp_path / "tfds"
    builder = rgbd_folder.RgbdFolder(config="native", data_dir=str(dst))
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
        manual_dir=str(src)))
    train = tfds.data_source("rgbd_folder/native", split="train", data_dir=str(dst))
    test = tfds.data_source("rgbd_folder/native", split="test", data_dir=str(dst))
    # 5 scenes by name: the last round(0.2 * 5) = 1 is the test split.
    assert [(e["scene"], e["view"]) for e in (train[i] for i in range(len(train)))] == [
        (s.encode(), f.encode()) for s in "abcd" for f in "01"]
    assert [(e["scene"], e["view"]) for e in (test[i] for i in range(len(test)))] == [
        (b"e", b"0"), (b"e", b"1")]
    for i in range(len(train)):
        ex, f = train[i], _frame(10 * (i // 2) + i % 2)
        np.testing.assert_array_equal(ex["rgb"], f["rgb"])
        np.testing.assert_array_equal(ex["depth"][..., 0], f["depth"])
        np.testing.assert_array_equal(ex["depth_gt"][..., 0], f["depth_gt"])
        np.testing.assert_array_equal(ex["mask"][..., 0] != 0, f["mask"])
        assert ex["depth_scale"] == np.float32(0.001) and ex["camera"] == b"D435"
        np.testing.assert_allclose(ex["intrinsics"], K, rtol=1e-6)
        np.testing.assert_array_equal(ex["native_size"], [H, W])
    # The shared per-sample processing reads it like the other builders' examples.
    sample = pp.process_example(train[0], pp.ProcessConfig(image_size=(H, W)))
    np.testing.assert_allclose(sample["depth_gt"], (GT_MM + 0) / 1000, rtol=1e-6)


def _list(root):
    split = rgbd_folder.RgbdFolder.list_samples(root)
    return split


def _load(root, item):
    builder = rgbd_folder.RgbdFolder(config="native", data_dir=str(root / "_unused"))
    return builder.load_example(root, item)


def test_split_file_camera_formats_and_no_masks(tmp_path):
    root = write_tree(tmp_path / "s", scenes=("x", "y", "z"), masks=False)
    (root / "split.json").write_text(json.dumps({"train": ["z"], "test": ["x", "y"]}))
    # the scene's own camera, as a ROS camera_calibration YAML, overrides the root's
    (root / "y" / "camera.yaml").write_text(
        f"image_width: {W}\nimage_height: {H}\ncamera_name: cam2\ndepth_scale: 0.001\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [11, 0, 7, 0, 12, 5, 0, 0, 1]\n")
    split = _list(root)
    assert [(f.scene, f.frame) for f in split["train"]] == [("z", "0"), ("z", "1")]
    assert [f.scene for f in split["test"]] == ["x", "x", "y", "y"]
    _, ex = _load(root, split["test"][2])
    np.testing.assert_allclose(ex["intrinsics"], [[11, 0, 7], [0, 12, 5], [0, 0, 1]])
    assert ex["camera"] == "cam2"
    mask = cv2.imdecode(np.frombuffer(ex["mask"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (H, W) and np.all(mask == 1)  # no masks: the whole frame


def test_float_metre_depth_files(tmp_path):
    root = write_tree(tmp_path / "f", scenes=("a",), frames=("0",))
    f = _frame(0)
    (root / "a" / "depth" / "0.png").unlink()
    metres = f["depth"] / 1000.0
    metres[0, 0] = np.nan  # missing
    np.save(root / "a" / "depth" / "0.npy", metres.astype(np.float32))
    (root / "a" / "depth_gt" / "0.png").unlink()
    layouts.write_exr(root / "a" / "depth_gt" / "0.exr", f["depth_gt"] / 1000.0)
    _, ex = _load(root, _list(root)["train"][0])
    depth = cv2.imdecode(np.frombuffer(ex["depth"], np.uint8), cv2.IMREAD_UNCHANGED)
    gt = cv2.imdecode(np.frombuffer(ex["depth_gt"], np.uint8), cv2.IMREAD_UNCHANGED)
    expected = f["depth"].astype(np.int64)
    expected[0, 0] = 0
    np.testing.assert_array_equal(depth, expected)
    np.testing.assert_array_equal(gt, f["depth_gt"])


def _break(root, how):
    a = root / "a"
    if how == "no camera file":
        (root / "camera.json").unlink()
    elif how == "bad camera file":
        (root / "camera.json").write_text(json.dumps({"fx": 10, "fy": 10}))
    elif how == "camera aspect differs":  # 32x12 is no resize of 16x12
        layouts.write_rgbd_folder_camera(root, K, (W * 2, H), 0.001)
    elif how == "depth_scale not 1/k":
        layouts.write_rgbd_folder_camera(root, K, (W, H), 0.0003)
    elif how == "missing depth":
        (a / "depth" / "1.png").unlink()
    elif how == "missing gt":
        (a / "depth_gt" / "0.png").unlink()
    elif how == "missing mask":
        (a / "mask" / "1.png").unlink()
    elif how == "extra depth":
        cv2.imwrite(str(a / "depth" / "7.png"), np.ones((H, W), np.uint16))
    elif how == "no depth folder":
        for p in (a / "depth").iterdir():
            p.unlink()
        (a / "depth").rmdir()
    elif how == "stray file":
        (a / "rgb" / "notes.txt").write_text("x")
    elif how == "split lists unknown scene":
        (root / "split.json").write_text(json.dumps({"train": ["a", "q"], "test": []}))
    elif how == "split misses a scene":
        (root / "split.json").write_text(json.dumps({"train": ["a"], "test": []}))
    elif how == "size mismatch":
        cv2.imwrite(str(a / "depth_gt" / "0.png"), np.full((H, W + 2), 800, np.uint16))
    elif how == "8-bit depth":
        cv2.imwrite(str(a / "depth" / "0.png"), np.full((H, W), 80, np.uint8))
    elif how == "corrupt rgb":
        (a / "rgb" / "0.png").write_bytes(b"not a png")
    elif how == "gt in metres":
        cv2.imwrite(str(a / "depth_gt" / "0.png"), np.ones((H, W), np.uint16))


BAD = {  # how -> (error class, text the one-line message must contain)
    "no camera file": (files.DatasetNotFoundError, "camera.json"),
    "bad camera file": (files.CorruptFileError, "camera.json: no intrinsics found"),
    "camera aspect differs": (files.CorruptFileError, "intrinsics for 32x12 images (aspect "
                              "2.667), but"),
    "depth_scale not 1/k": (files.CorruptFileError, "1/k metres per unit"),
    "missing depth": (files.DatasetNotFoundError, "a/depth/1.png: missing"),
    "missing gt": (files.DatasetNotFoundError, "a/depth_gt/0.png: missing"),
    "missing mask": (files.DatasetNotFoundError, "a/mask/1.png: missing"),
    "extra depth": (files.CorruptFileError, "a/depth/7.png: no colour image"),
    "no depth folder": (files.DatasetNotFoundError, "a/depth"),
    "stray file": (files.CorruptFileError, "a/rgb/notes.txt: unexpected file"),
    "split lists unknown scene": (files.CorruptFileError, "scene 'q' has no folder"),
    "split misses a scene": (files.CorruptFileError, "b: scene not listed in"),
    "size mismatch": (files.CorruptFileError, "a/depth_gt/0.png: 18x12, but 0.png is 16x12"),
    "8-bit depth": (files.DepthUnitError, "a/depth/0.png: depth is uint8"),
    "corrupt rgb": (files.CorruptFileError, "a/rgb/0.png: cannot be decoded"),
    "gt in metres": (files.DepthUnitError, "a/depth_gt/0.png: median depth is 0.001 m"),
}


@pytest.mark.parametrize("how", sorted(BAD))
def test_bad_layout_refused_naming_the_file(tmp_path, how):
    root = write_tree(tmp_path / "bad", scenes=("a", "b"))
    _break(root, how)
    error, text = BAD[how]
    with pytest.raises(error) as info:
        rgbd_folder.RgbdFolder.check_layout(root)
        for items in _list(root).values():
            for item in items:
                _load(root, item)
    message = str(info.value)
    assert text in message, message


def test_camera_file_at_twice_the_size_is_scaled_once_with_a_note(tmp_path, capsys):
    root = write_tree(tmp_path / "s", scenes=("a",))
    # the same camera calibrated at 32x24: K doubled
    layouts.write_rgbd_folder_camera(root, np.diag([2.0, 2.0, 1.0]) @ K, (2 * W, 2 * H), 0.001)
    builder = rgbd_folder.RgbdFolder(config="native", data_dir=str(tmp_path / "_unused"))
    for item in _list(root)["train"]:
        _, ex = builder.load_example(root, item)
        np.testing.assert_allclose(ex["intrinsics_native"], K, rtol=0, atol=1e-6)
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"{root / 'camera.json'}: intrinsics for 32x24 images scaled to the 16x12 "
                     f"frames (x0.5, y0.5): fx 10, fy 10.5, cx 7.5, cy 5.5"]


def _depth(ex, key):
    return cv2.imdecode(np.frombuffer(ex[key], np.uint8), cv2.IMREAD_UNCHANGED)


def test_a_camera_name_sets_the_unit_of_integer_depth_only(tmp_path):
    """camera_name: D435 (no depth_scale): EXR metres stay metres, stored at 0.1 mm; a uint16
    PNG in the same frame makes the frame D435 millimetres."""
    root = write_tree(tmp_path / "n", scenes=("a",), frames=("0",))
    (root / "camera.yaml").write_text(  # a ROS camera_calibration YAML, as the tool writes it
        f"image_width: {W}\nimage_height: {H}\ncamera_name: D435\ncamera_matrix:\n  rows: 3\n"
        f"  cols: 3\n  data: {K.ravel().tolist()}\ndistortion_model: plumb_bob\n")
    (root / "camera.json").unlink()
    metres = np.full((H, W), 0.81234, np.float32)
    for key in ("depth", "depth_gt"):
        (root / "a" / key / "0.png").unlink()
        layouts.write_exr(root / "a" / key / "0.exr", metres)
    item = _list(root)["train"][0]
    _, ex = _load(root, item)
    assert ex["depth_scale"] == np.float32(0.0001) and ex["camera"] == "D435"
    np.testing.assert_array_equal(_depth(ex, "depth_gt"), 8123)  # round(0.81234 / 0.0001)
    cv2.imwrite(str(root / "a" / "depth_gt" / "0.png"), np.full((H, W), 812, np.uint16))
    (root / "a" / "depth_gt" / "0.exr").unlink()
    _, ex = _load(root, _list(root)["train"][0])
    assert ex["depth_scale"] == np.float32(0.001)  # the D435's millimetres, for both files
    np.testing.assert_array_equal(_depth(ex, "depth"), 812)  # round(0.81234 / 0.001)
    np.testing.assert_array_equal(_depth(ex, "depth_gt"), 812)
