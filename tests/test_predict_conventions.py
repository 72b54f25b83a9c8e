"""Frames as cameras give them: BGR, NaN holes, EXR, RealSense depth scales, intrinsics files,
flying-pixel-free point clouds, float outputs, warm-up, the persistent compilation cache and
the bag mode of the CLI.

Truths: the same frame given in several conventions must give the same completed depth as its
RGB / uint16 millimetre form; an identity "model" (its prediction is its depth input) makes the
upsampled depth known exactly.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import cv2
import flax.linen as nn
import numpy as np
import pytest
from helpers import K_NATIVE, bag_frames, read_topic, write_bag

from tdcnet_jax.commands.predict import main
from tdcnet_jax.data import camera, layouts
from tdcnet_jax.predict import DepthCompleter

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def synthetic_frame(seed: int, hw=(90, 120)) -> dict:
    """A box on a tilted table, textured, with a hole over the box: rgb uint8, depth uint16 mm."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:hw[0], 0:hw[1]]
    depth = 700 + 2 * v + u // 2
    depth[30:60, 40:80] -= 120
    depth[35:50, 45:70] = 0  # the sensor's hole over the (transparent) box
    rgb = (rng.integers(0, 256, (*hw, 3)) // 2 + 64 * ((u // 8 + v // 8) % 2)[..., None])
    return {"rgb": rgb.astype(np.uint8), "depth": depth.astype(np.uint16)}


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint) -> pathlib.Path:
    """conftest's tiny checkpoint (the one test_predict.py reads)."""
    return tiny_checkpoint


@pytest.fixture(scope="module")
def completer(ckpt) -> DepthCompleter:
    return DepthCompleter.from_checkpoint(ckpt)


@pytest.fixture(scope="module")
def frame():
    return synthetic_frame(11)


def test_the_same_frame_in_every_convention(completer, frame):
    rgb, mm = frame["rgb"], frame["depth"]
    want = completer(rgb, mm, depth_scale=0.001)
    metres = mm.astype(np.float32) / np.float32(1000)
    holed = np.where(mm > 0, metres, np.nan).astype(np.float32)
    holes = np.argwhere(mm == 0)
    holed[tuple(holes[::2].T)] = np.inf  # every other hole inf, the others NaN
    np.testing.assert_array_equal(completer(rgb[..., ::-1], mm, 0.001, color_order="bgr"), want)
    np.testing.assert_array_equal(completer(rgb, holed), want)  # float metres, NaN/inf holes
    np.testing.assert_array_equal(completer(rgb, mm, depth_scale="d435"), want)
    np.testing.assert_array_equal(completer(rgb, mm * 10, depth_scale="d405"), want)
    frame_obj = completer.prepare(rgb, holed)
    assert frame_obj.nonfinite == len(holes)


def _write(path, image):
    assert cv2.imwrite(str(path), image)
    return path


def test_cli_exr_bgr_nan_and_float_output(ckpt, completer, frame, tmp_path, capsys):
    rgb, mm = frame["rgb"], frame["depth"]
    want = completer(rgb, mm, depth_scale=0.001)
    rgb_png = _write(tmp_path / "rgb.png", rgb[..., ::-1])  # a normal colour PNG
    swapped = _write(tmp_path / "swapped.png", rgb)  # B, G, R stored in the R, G, B slots
    metres = np.where(mm > 0, mm / 1000.0, np.nan).astype(np.float32)
    layouts.write_exr(tmp_path / "depth.exr", metres, other=-1.0)  # 3 channels, as ClearGrasp
    out = tmp_path / "a.png"
    assert main(["--ckpt", str(ckpt), "--rgb", str(swapped), "--bgr", "--depth",
                 str(tmp_path / "depth.exr"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), want)
    np.testing.assert_array_equal(cv2.imread(str(out), cv2.IMREAD_UNCHANGED),
                                  np.round(want * 1000).astype(np.uint16))
    nan_lines = [line for line in text.splitlines() if "NaN/inf" in line]
    assert nan_lines == [f"{tmp_path / 'depth.exr'}: {int((mm == 0).sum())} NaN/inf pixels "
                         f"read as missing depth"]
    assert "depth scale 1 (float depth: metres)" in text
    png = tmp_path / "mm.png"
    _write(png, mm)
    assert main(["--ckpt", str(ckpt), "--rgb", str(rgb_png), "--depth", str(png), "--out",
                 str(tmp_path / "b.png"), "--depth_scale", "d435"]) == 0
    assert "depth scale 0.001 m per unit (from --depth_scale d435)" in capsys.readouterr().out
    np.testing.assert_array_equal(np.load(tmp_path / "b.npy"), want)


@pytest.mark.parametrize("fmt", ["realsense_json", "ros_yaml", "open3d_json", "text"])
def test_cli_intrinsics_formats_give_the_same_cloud(ckpt, frame, tmp_path, capsys, fmt):
    k, (h, w) = K_NATIVE, frame["depth"].shape
    files = {
        "realsense_json": ("cam.json", json.dumps({"fx": k[0, 0], "fy": k[1, 1],
                                                   "ppx": k[0, 2], "ppy": k[1, 2], "width": w,
                                                   "height": h, "depth_scale": 0.001})),
        "ros_yaml": ("info.yaml", f"width: {w}\nheight: {h}\nk: {k.ravel().tolist()}\n"),
        "open3d_json": ("o3d.json", json.dumps({"width": w, "height": h,
                                                "intrinsic_matrix": k.T.ravel().tolist()})),
    }
    if fmt == "text":
        spec = f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"
    else:
        name, content = files[fmt]
        (tmp_path / name).write_text(content)
        spec = str(tmp_path / name)
    _write(tmp_path / "rgb.png", frame["rgb"][..., ::-1])
    _write(tmp_path / "d.png", frame["depth"])
    assert main(["--ckpt", str(ckpt), "--rgb", str(tmp_path / "rgb.png"), "--depth",
                 str(tmp_path / "d.png"), "--out", str(tmp_path / "o.png"), "--intrinsics",
                 spec, "--clip", "0.5,1.5", "--keep_measured"]) == 0
    text = capsys.readouterr().out
    if fmt == "realsense_json":
        assert f"depth scale 0.001 m per unit (from the camera file {spec})" in text
    points, _ = camera.read_ply(tmp_path / "o.ply")
    # the measured pixels (0.58-0.94 m) are kept; the clip drops anything outside 0.5-1.5 m
    assert len(points) >= int((frame["depth"] > 0).sum())
    assert np.all((points[:, 2] >= 0.5) & (points[:, 2] <= 1.5))
    if fmt != "text":  # every format gives the text form's cloud
        ref = tmp_path / "ref"
        ref.mkdir()
        assert main(["--ckpt", str(ckpt), "--rgb", str(tmp_path / "rgb.png"), "--depth",
                     str(tmp_path / "d.png"), "--out", str(ref / "o.png"), "--intrinsics",
                     f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}", "--clip", "0.5,1.5",
                     "--keep_measured"]) == 0
        np.testing.assert_array_equal(points, camera.read_ply(ref / "o.ply")[0])


class Identity(nn.Module):
    """A stand-in network whose prediction is its depth input: the upsampling is then known."""

    @nn.compact
    def __call__(self, rgb, depth, train=False):
        return depth


def test_point_cloud_has_no_flying_pixels():
    h, w = 96, 128
    depth = np.full((h, w), 0.8, np.float32)
    depth[30:66, 40:88] = 0.5  # one object on a plane
    rgb = np.zeros((h, w, 3), np.uint8)
    completer = DepthCompleter(Identity(), {"params": {}}, image_size=(24, 32), depth_max=2.0)
    k = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    points, colors = completer.point_cloud(rgb, depth, k)
    z = points[:, 2]
    assert len(points) == h * w and colors.shape == (h * w, 3)
    assert not np.any((z > 0.5 + 1e-6) & (z < 0.8 - 1e-6))
    smooth = completer(rgb, depth)  # the depth map itself is upsampled bilinearly
    assert np.any((smooth > 0.51) & (smooth < 0.79))
    clipped, _ = completer.point_cloud(rgb, depth, k, clip=(0.0, 0.6))
    np.testing.assert_allclose(clipped[:, 2], 0.5)


def test_warmup_compiles_once(frame):
    completer = DepthCompleter(Identity(), {"params": {}}, image_size=(16, 24), depth_max=2.0)
    completer.warmup((3,) + frame["depth"].shape)
    assert completer.traces.get((3, 16, 24, 3)) == 1
    completer([frame["rgb"]] * 3, [frame["depth"]] * 3, 0.001)
    completer(frame["rgb"], frame["depth"], 0.001)
    assert completer.traces.get((3, 16, 24, 3)) == 1  # warmed up: no second trace
    assert completer.traces.get((1, 16, 24, 3)) == 1


def test_second_cli_process_loads_the_compiled_program_from_the_cache(ckpt, frame, tmp_path):
    _write(tmp_path / "rgb.png", frame["rgb"][..., ::-1])
    _write(tmp_path / "d.png", frame["depth"])
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["PYTHONPATH"] = str(REPO_ROOT)

    def run(name):
        proc = subprocess.run(
            [sys.executable, "-m", "tdcnet_jax.predict", "--ckpt", str(ckpt), "--rgb",
             str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "d.png"), "--out",
             str(tmp_path / name), "--compile_cache", str(cache)],
            env=env, capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    first = run("1.png")
    entries = sorted(p.name for p in cache.iterdir())
    assert entries and first.count("compiling") == 1, first
    second = run("2.png")
    assert sorted(p.name for p in cache.iterdir()) == entries  # nothing new was compiled
    assert "compiled program loaded from the cache" in second and "compiling" not in second


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
def test_cli_bag_mode_matches_the_api(ckpt, completer, tmp_path, capsys, ros1):
    src = write_bag(tmp_path / ("in.bag" if ros1 else "in"), ros1, color_enc="bgr8")
    dst = tmp_path / ("out.bag" if ros1 else "out")
    assert main(["--ckpt", str(ckpt), "--bag", str(src), "--out", str(dst)]) == 0
    text = capsys.readouterr().out
    assert "color topic: /camera/color/image_raw (realsense-ros name)" in text
    out = read_topic(dst, "/camera/completed_depth/image_raw")
    assert len(out) == 3
    for (_, msg), (rgb, mm) in zip(out, bag_frames()):
        got = np.frombuffer(bytes(msg.data), "<f4").reshape(msg.height, msg.width)
        want = completer(rgb, mm, depth_scale=0.001)
        np.testing.assert_array_equal(np.nan_to_num(got), want)


def _info_yaml(k, size, extra=""):
    """A CameraInfo as realsense-ros echoes it (ROS 1 keys) with the model's name beside it."""
    return (f"header: {{frame_id: camera_color_optical_frame}}\ncamera_name: D435\n"
            f"height: {size[1]}\nwidth: {size[0]}\ndistortion_model: plumb_bob\n"
            f"D: [0.0, 0.0, 0.0, 0.0, 0.0]\nK: {np.asarray(k).ravel().tolist()}\n{extra}")


def test_cli_camera_name_leaves_float_exr_depth_in_metres(ckpt, completer, frame, tmp_path,
                                                          capsys):
    """camera_name: D435 gives integer depth its millimetres, never float metres its scale."""
    rgb, mm = frame["rgb"], frame["depth"]
    want = completer(rgb, mm, depth_scale=0.001)
    (h, w), cam = mm.shape, tmp_path / "info.yaml"
    cam.write_text(_info_yaml(K_NATIVE, (w, h)))
    _write(tmp_path / "rgb.png", rgb[..., ::-1])
    layouts.write_exr(tmp_path / "d.exr", (mm / 1000.0).astype(np.float32))  # 0 = no depth
    _write(tmp_path / "d.png", mm)
    args = ["--ckpt", str(ckpt), "--rgb", str(tmp_path / "rgb.png"), "--intrinsics", str(cam)]
    assert main(args + ["--depth", str(tmp_path / "d.exr"), "--out", str(tmp_path / "e.png")]) == 0
    assert "depth scale 1 (float depth: metres)" in capsys.readouterr().out
    np.testing.assert_array_equal(np.load(tmp_path / "e.npy"), want)
    assert main(args + ["--depth", str(tmp_path / "d.png"), "--out", str(tmp_path / "p.png")]) == 0
    assert (f"depth scale 0.001 m per unit (from the D435 default, camera name in {cam})"
            in capsys.readouterr().out)
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), want)
    # A scale the file states applies to float depth too; the fix names what to drop.
    cam.write_text(_info_yaml(K_NATIVE, (w, h), "depth_scale: 0.001\n"))
    assert main(args + ["--depth", str(tmp_path / "d.exr"), "--out", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"drop depth_scale in {cam}" in err, err
    assert not (tmp_path / "s.png").exists()


def test_cli_calibration_at_another_resolution(ckpt, tmp_path, capsys):
    """A 1280x720 calibration with 640x360 frames: K halved (hand values), one line says so;
    a 640x480 calibration is refused in one line before anything is written."""
    frame = synthetic_frame(5, hw=(360, 640))
    _write(tmp_path / "rgb.png", frame["rgb"][..., ::-1])
    _write(tmp_path / "d.png", frame["depth"])
    k1280 = np.array([[910.5, 0, 641.0], [0, 908.25, 359.5], [0, 0, 1]])
    (tmp_path / "info.yaml").write_text(_info_yaml(k1280, (1280, 720)))
    base = ["--ckpt", str(ckpt), "--rgb", str(tmp_path / "rgb.png"), "--depth",
            str(tmp_path / "d.png"), "--keep_measured"]
    assert main(base + ["--out", str(tmp_path / "a.png"), "--intrinsics",
                        str(tmp_path / "info.yaml")]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if "scaled" in line]
    assert notes == [f"{tmp_path / 'info.yaml'}: intrinsics for 1280x720 images scaled to the "
                     f"640x360 frames (x0.5, y0.5): fx 455.25, fy 454.125, cx 320.5, cy 179.75"]
    assert main(base + ["--out", str(tmp_path / "b.png"), "--intrinsics",
                        "455.25,454.125,320.5,179.75"]) == 0
    np.testing.assert_array_equal(camera.read_ply(tmp_path / "a.ply")[0],
                                  camera.read_ply(tmp_path / "b.ply")[0])
    capsys.readouterr()
    (tmp_path / "vga.json").write_text(json.dumps({  # pyrealsense2's rs.intrinsics, 640x480
        "fx": 615.5, "fy": 614.75, "ppx": 321.25, "ppy": 240.5, "width": 640, "height": 480}))
    assert main(base + ["--out", str(tmp_path / "c.png"), "--intrinsics",
                        str(tmp_path / "vga.json")]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: {tmp_path / 'vga.json'}: intrinsics for 640x480 images (aspect "
                   f"1.333), but {tmp_path / 'rgb.png'} is 640x360 (aspect 1.778); a "
                   f"calibration scales only to a size of the same aspect: give the camera "
                   f"file of the 640x360 stream\n")
    assert not (tmp_path / "c.png").exists()
