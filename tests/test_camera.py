"""Camera conventions against hand-computed truth: intrinsics formats, scales, upsampling."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tdcnet_jax.data import camera, layouts

K = np.array([[615.5, 0, 321.25], [0, 614.75, 240.5], [0, 0, 1]])


@pytest.mark.parametrize("description", [
    {"fx": 615.5, "fy": 614.75, "cx": 321.25, "cy": 240.5},
    {"fx": 615.5, "fy": 614.75, "ppx": 321.25, "ppy": 240.5, "width": 640, "height": 480,
     "model": "distortion.brown_conrady", "coeffs": [0, 0, 0, 0, 0]},  # pyrealsense2
    {"K": K.ravel().tolist(), "width": 640, "height": 480},  # CameraInfo, ROS 1
    {"k": K.ravel().tolist(), "width": 640, "height": 480, "d": [0] * 5},  # ROS 2
    {"image_width": 640, "image_height": 480,
     "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()}},  # ROS YAML
    {"width": 640, "height": 480,
     "intrinsic_matrix": K.T.ravel().tolist()},  # Open3D: column-major
    K.tolist(),
])
def test_every_intrinsics_format_gives_the_same_matrix(description):
    k, size = camera.intrinsics_from_mapping(description)
    np.testing.assert_array_equal(k, K)
    has_size = isinstance(description, dict) and ("width" in description
                                                   or "image_width" in description)
    assert size == ((640, 480) if has_size else None)


def test_camera_files_json_and_yaml(tmp_path):
    (tmp_path / "o3d.json").write_text(json.dumps(
        {"width": 640, "height": 480, "intrinsic_matrix": K.T.ravel().tolist()}))
    (tmp_path / "info.yaml").write_text(
        "header: {frame_id: camera_color_optical_frame}\nheight: 480\nwidth: 640\n"
        f"k: {K.ravel().tolist()}\ndepth_scale: l515\n")
    a = camera.read_camera_file(tmp_path / "o3d.json")
    b = camera.read_camera_file(tmp_path / "info.yaml")
    np.testing.assert_array_equal(a.k, K)
    np.testing.assert_array_equal(b.k, K)
    assert a.depth_scale is None and b.depth_scale == 0.00025 and b.size == (640, 480)
    path = layouts.write_rgbd_folder_camera(tmp_path / "f", K, (640, 480), 0.0001, "D405")
    c = camera.read_camera_file(path)
    np.testing.assert_array_equal(c.k, K)
    assert (c.size, c.depth_scale, c.name) == ((640, 480), 0.0001, "D405")


@pytest.mark.parametrize("text,match", [
    ({"fx": 1, "fy": 2}, "no intrinsics found"),
    ({"K": [1, 2, 3]}, "K has 3 numbers"),
    ({"fx": -5, "fy": 5, "cx": 1, "cy": 1}, "is not a camera matrix"),
    ({"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 0, "height": 4}, "is empty"),
])
def test_bad_intrinsics_are_refused_in_one_line(text, match):
    with pytest.raises(camera.CameraError, match=match) as info:
        camera.intrinsics_from_mapping(text, "cam.json")
    assert str(info.value).startswith("cam.json: ") and "\n" not in str(info.value)


def test_depth_scales_by_name_and_number():
    assert camera.parse_depth_scale("d435") == 0.001
    assert camera.parse_depth_scale("D405") == 0.0001
    assert camera.parse_depth_scale("l515") == 0.00025
    assert camera.parse_depth_scale("0.00025") == 0.00025 == camera.parse_depth_scale(0.00025)
    with pytest.raises(camera.CameraError, match="not units per metre; use 0.001"):
        camera.parse_depth_scale(1000)
    with pytest.raises(camera.CameraError, match="RealSense model"):
        camera.parse_depth_scale("d999")


def test_colour_order_and_missing_depth():
    rgb = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    np.testing.assert_array_equal(camera.to_rgb(rgb[..., ::-1], "bgr"), rgb)
    assert camera.to_rgb(rgb, "rgb") is rgb
    depth = np.array([[0.5, np.nan], [np.inf, -np.inf]], np.float32)
    fixed, count = camera.missing_to_zero(depth)
    assert count == 3
    np.testing.assert_array_equal(fixed, [[0.5, 0], [0, 0]])
    ints = np.array([[0, 7]], np.uint16)
    assert camera.missing_to_zero(ints)[1] == 0


def test_exr_depth_reads_the_r_channel(tmp_path):
    depth = np.array([[0.25, 0.5], [0.75, 1.0]], np.float32)
    layouts.write_exr(tmp_path / "d.exr", depth, other=-1.0)  # G, B = -1 as ClearGrasp's
    np.testing.assert_array_equal(camera.read_exr_depth(tmp_path / "d.exr"), depth)


def _step_depth():
    """An object (0.5 m) on a plane (0.8 m), 8 x 8."""
    d = np.full((8, 8), 0.8, np.float32)
    d[2:6, 2:6] = 0.5
    return d


@pytest.mark.parametrize("mode", ["nearest", "edge_aware"])
def test_upsampling_puts_no_depth_between_two_surfaces(mode):
    up = camera.upsample_depth(_step_depth(), (32, 32), mode)
    assert set(np.unique(up).tolist()) <= {np.float32(0.5), np.float32(0.8)}
    np.testing.assert_array_equal(up[::4, ::4], _step_depth())  # each block holds its pixel
    bilinear = camera.upsample_depth(_step_depth(), (32, 32), "bilinear")
    assert np.any((bilinear > 0.51) & (bilinear < 0.79))  # the flying pixels it would make


def test_edge_aware_is_bilinear_on_smooth_surfaces():
    ramp = np.linspace(0.8, 0.81, 8, dtype=np.float32)[None].repeat(8, 0)
    np.testing.assert_allclose(camera.upsample_depth(ramp, (16, 16), "edge_aware"),
                               camera.upsample_depth(ramp, (16, 16), "bilinear"), rtol=0,
                               atol=1e-7)


def test_point_cloud_pinhole_and_clip():
    depth = np.zeros((4, 5), np.float32)
    depth[1, 3] = 2.0
    depth[2, 0] = 0.4
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[1, 3] = (10, 20, 30)
    k = np.array([[2.0, 0, 2.0], [0, 4.0, 1.0], [0, 0, 1]])
    points, colors = camera.point_cloud(depth, rgb, k)
    # (u=3, v=1, z=2): X = (3-2)*2/2 = 1, Y = (1-1)*2/4 = 0; (u=0, v=2, z=0.4): X=-0.4, Y=0.1
    np.testing.assert_allclose(points, [[1.0, 0.0, 2.0], [-0.4, 0.1, 0.4]], rtol=1e-6)
    np.testing.assert_array_equal(colors, [[10, 20, 30], [0, 0, 0]])
    clipped, _ = camera.point_cloud(depth, rgb, k, clip=(0.0, 1.0))
    np.testing.assert_allclose(clipped, [[-0.4, 0.1, 0.4]], rtol=1e-6)


# --------------------------------------------------------- camera files as cameras write them

# realsense-ros's camera_info of the D435 colour stream at 1280x720, as `rostopic echo -n 1`
# writes it (ROS 1 CameraInfo keys), with the camera's model name beside it.
D435_INFO_1280 = """\
header: {seq: 0, frame_id: camera_color_optical_frame}
camera_name: D435
height: 720
width: 1280
distortion_model: plumb_bob
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [910.5, 0.0, 641.0, 0.0, 908.25, 359.5, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [910.5, 0.0, 641.0, 0.0, 0.0, 908.25, 359.5, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_a_model_name_implies_the_scale_of_integer_depth_only(tmp_path):
    (tmp_path / "info.yaml").write_text(D435_INFO_1280)
    cam = camera.read_camera_file(tmp_path / "info.yaml")
    assert cam.depth_scale is None and cam.model_scale == 0.001 and cam.name == "D435"
    assert cam.scale_of(integer=True) == 0.001  # uint16 PNG: D435 millimetres
    assert cam.scale_of(integer=False) is None  # float (EXR) depth: metres
    assert "D435" in cam.scale_origin(True) and str(tmp_path / "info.yaml") in \
        cam.scale_origin(True)
    # pyrealsense2's device name; a stated scale (depth_units: RealSense's option) wins for all
    named = camera.camera_from_mapping({"fx": 1, "fy": 1, "cx": 0, "cy": 0,
                                        "name": "Intel RealSense D405"}, "cam.json")
    assert named.model_scale == 0.0001 and named.scale_of(False) is None
    stated = camera.camera_from_mapping({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "name": "D435",
                                         "depth_units": 0.00025}, "cam.json")
    assert stated.scale_of(True) == stated.scale_of(False) == 0.00025
    assert stated.scale_origin(False) == "depth_units in cam.json"
    with pytest.raises(camera.CameraError, match="depth_scale 0.001 and depth_units 0.0001"):
        camera.camera_from_mapping({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "depth_scale": "d435",
                                    "depth_units": 0.0001}, "cam.json")


def test_a_calibration_at_another_size_of_the_same_aspect_is_scaled(tmp_path):
    (tmp_path / "info.yaml").write_text(D435_INFO_1280)
    (tmp_path / "cam.json").write_text(json.dumps(  # xres/yres, as some tools write the size
        {"fx": 910.5, "fy": 908.25, "cx": 641.0, "cy": 359.5, "xres": 1280, "yres": 720}))
    # 1280x720 -> 640x360 frames: every entry halves.
    want = np.array([[455.25, 0, 320.5], [0, 454.125, 179.75], [0, 0, 1]])
    for name in ("info.yaml", "cam.json"):
        cam = camera.read_camera_file(tmp_path / name)
        assert cam.size == (1280, 720)
        k, note = camera.fit_intrinsics(cam, (360, 640), "rgb/0.png")
        np.testing.assert_allclose(k, want, rtol=0, atol=1e-12)
        assert note == (f"{tmp_path / name}: intrinsics for 1280x720 images scaled to the "
                        f"640x360 frames (x0.5, y0.5): fx 455.25, fy 454.125, cx 320.5, "
                        f"cy 179.75")
        same, none = camera.fit_intrinsics(cam, (720, 1280), "rgb/0.png")
        assert none is None and same is cam.k
    # 1 % aspect tolerance: 1280x720 -> 854x480 (aspect 1.779 vs 1.778) is one stream.
    cam = camera.read_camera_file(tmp_path / "cam.json")
    k, _ = camera.fit_intrinsics(cam, (480, 854), "f")
    np.testing.assert_allclose(np.diag(k)[:2], [910.5 * 854 / 1280, 908.25 * 480 / 720])


def test_a_calibration_of_another_aspect_is_refused_in_one_line(tmp_path):
    path = tmp_path / "cam.json"  # pyrealsense2's rs.intrinsics of a 640x480 stream
    path.write_text(json.dumps({"fx": 615.5, "fy": 614.75, "ppx": 321.25, "ppy": 240.5,
                                "width": 640, "height": 480, "model": "distortion.inverse"}))
    with pytest.raises(camera.CameraError) as info:
        camera.fit_intrinsics(camera.read_camera_file(path), (360, 640), "rgb/0.png")
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: intrinsics for 640x480 images")
    assert "rgb/0.png is 640x360" in message
