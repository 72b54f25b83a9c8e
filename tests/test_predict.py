"""DepthCompleter and the predict CLI on synthetic frames, with a tiny random-weight TDCNet.

Truths used: hand-built frames (block means, nearest gathers, the bilinear upsampling matrix),
the input depth itself wherever measured depth is kept, unit conversions of the same frame, and
the pinhole formula for the point cloud.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest
from helpers import K_NATIVE, synthetic_frame, write_gray, write_rgb
from helpers import TINY_CKPT_DEPTH_MAX as DEPTH_MAX
from helpers import TINY_CKPT_HW as MODEL_HW

from tdcnet_jax.commands.predict import main
from tdcnet_jax.evaluation import visualize
from tdcnet_jax.predict import DepthCompleter
from tdcnet_jax.predict.frames import InputError

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint) -> pathlib.Path:
    """conftest's tiny checkpoint: input MODEL_HW, range [0, DEPTH_MAX]."""
    return tiny_checkpoint


@pytest.fixture(scope="module")
def completer(ckpt) -> DepthCompleter:
    return DepthCompleter.from_checkpoint(ckpt)


@pytest.fixture(scope="module")
def frame() -> dict:
    return synthetic_frame(3)


# ----------------------------------------------------------------------------------- the API


@pytest.mark.parametrize("hw", [(90, 120), (61, 83)])
def test_output_at_input_resolution_in_metres(completer, hw):
    f = synthetic_frame(5, hw)
    out = completer(f["rgb"], f["depth"], depth_scale=0.001)
    assert out.shape == hw and out.dtype == np.float32
    assert np.all(np.isfinite(out)) and np.all(out >= 0)
    kept = completer(f["rgb"], f["depth"], depth_scale=0.001, keep_measured=True)
    valid = (f["depth"] > 0) & (f["depth"] <= 1000 * DEPTH_MAX)
    # Where the measurement is kept the output is that measurement in metres.
    np.testing.assert_array_equal(kept[valid], f["depth"][valid].astype(np.float32) / 1000)
    np.testing.assert_array_equal(kept[~valid], out[~valid])


def test_mm_and_m_give_the_same_depth(completer, frame):
    mm = frame["depth"]
    metres = mm.astype(np.float32) / np.float32(1000)
    from_mm = completer(frame["rgb"], mm, depth_scale=0.001)
    np.testing.assert_array_equal(completer(frame["rgb"], mm), from_mm)  # 0.001 is the default
    np.testing.assert_array_equal(completer(frame["rgb"], metres), from_mm)
    quarter_mm = mm.astype(np.uint16) * 4  # an L515's units
    np.testing.assert_array_equal(completer(frame["rgb"], quarter_mm, depth_scale=0.00025),
                                  from_mm)
    np.testing.assert_allclose(completer(frame["rgb"], metres.astype(np.float64)), from_mm,
                               atol=1e-6)


def test_model_inputs_follow_the_training_resize_and_range(completer):
    rng = np.random.default_rng(1)
    h, w = 2 * MODEL_HW[0], 2 * MODEL_HW[1]
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 1.9, (h, w)).astype(np.float32)
    depth[0, 0], depth[0, 2], depth[2, 0] = 2.5, DEPTH_MAX, -0.1  # beyond, at, below the range
    rgb_in, depth_in = completer.model_inputs(completer.prepare(rgb, depth))
    # Halving with OpenCV's bilinear rule = the mean of each 2 x 2 block.
    blocks = rgb.astype(np.float64).reshape(MODEL_HW[0], 2, MODEL_HW[1], 2, 3).mean((1, 3))
    np.testing.assert_allclose(rgb_in, blocks / 255, atol=1e-6)
    # Nearest with the floor rule picks pixel (2i, 2j); outside [0, 2] m (strict) is missing.
    expected = depth[::2, ::2].copy()
    expected[0, 0] = expected[1, 0] = 0.0
    np.testing.assert_array_equal(depth_in, expected)
    assert depth_in[0, 1] == DEPTH_MAX


def _bilinear_x2(n: int) -> np.ndarray:
    """(2n, n) matrix of OpenCV's bilinear upsampling by 2: src = (x + 0.5) / 2 - 0.5, clamped."""
    u = np.zeros((2 * n, n))
    for x in range(2 * n):
        s = min(max((x + 0.5) / 2 - 0.5, 0.0), n - 1.0)
        i = min(int(np.floor(s)), n - 2)
        u[x, i], u[x, i + 1] = 1 - (s - i), s - i
    return u


def test_prediction_is_upsampled_bilinearly(completer):
    f = synthetic_frame(7, (2 * MODEL_HW[0], 2 * MODEL_HW[1]))
    rgb_in, depth_in = completer.model_inputs(completer.prepare(f["rgb"], f["depth"]))
    small = completer.predict_model_size(rgb_in[None], depth_in[None])[0].astype(np.float64)
    expected = _bilinear_x2(MODEL_HW[0]) @ small @ _bilinear_x2(MODEL_HW[1]).T
    np.testing.assert_allclose(completer(f["rgb"], f["depth"], compose="model"), expected,
                               rtol=1e-5, atol=1e-6)


def test_keep_measured_outside_the_mask(completer, frame):
    depth = frame["depth"].copy()
    depth[10, 10:20] = 2500  # 2.5 m, beyond the trained range: missing, never kept
    plain = completer(frame["rgb"], depth, compose="model")
    out = completer(frame["rgb"], depth, keep_measured=True, mask=frame["mask"])
    keep = (depth > 0) & (depth <= 2000) & ~frame["mask"]
    assert keep.sum() > 1000 and (~keep).sum() > 100
    np.testing.assert_array_equal(out[keep], depth[keep].astype(np.float32) / 1000)
    np.testing.assert_array_equal(out[~keep], plain[~keep])
    np.testing.assert_array_equal(
        completer(frame["rgb"], depth, compose="measured", mask=frame["mask"]), out)
    with pytest.raises(ValueError, match="compose='model' returns the prediction everywhere"):
        completer(frame["rgb"], depth, compose="model", mask=frame["mask"])
    with pytest.raises(ValueError, match="keep_measured=True is compose='measured'"):
        completer(frame["rgb"], depth, compose="agreeing", keep_measured=True)
    with pytest.raises(ValueError, match="compose 'both': expected one of"):
        completer(frame["rgb"], depth, compose="both")


def test_default_keeps_the_measured_depth_where_it_agrees_with_the_model(completer, frame):
    # A known model-size prediction (0.8 m everywhere, so its upsampling is 0.8 m too) and
    # measurements 1 % behind and 10 % in front of it (kept), 5 % behind and 20 % in front
    # (not kept: the model's depth is written).
    depth = frame["depth"].copy()
    depth[5, :40], depth[6, :40], depth[7, :40], depth[8, :40] = 808, 720, 840, 640
    prediction = np.full(MODEL_HW, 0.8, np.float32)
    p = np.float32(0.8)
    metres = depth.astype(np.float32) / 1000
    frame_in = completer.prepare(frame["rgb"], depth)
    out = completer.finish(frame_in, prediction)
    valid = (depth > 0) & (depth <= 2000)
    agrees = valid & (metres <= 1.02 * p) & (metres >= 0.85 * p)
    assert agrees[5:7, :40].all() and not agrees[7:9, :40].any()
    assert (valid & ~agrees).sum() > 1000  # the scene itself is not at 0.8 m
    np.testing.assert_array_equal(out[agrees], metres[agrees])
    np.testing.assert_array_equal(out[~agrees], p)
    np.testing.assert_array_equal(completer.finish(frame_in, prediction, "model"),
                                  np.full(depth.shape, p))
    np.testing.assert_array_equal(completer.finish(frame_in, prediction, "measured"),
                                  np.where(valid, metres, p))
    # A mask overrides the measurement: the masked pixels are the model's.
    masked = completer.finish(completer.prepare(frame["rgb"], depth, mask=frame["mask"]),
                              prediction)
    np.testing.assert_array_equal(masked[frame["mask"]], p)
    np.testing.assert_array_equal(masked[~frame["mask"]], out[~frame["mask"]])
    # The API's call is finish() of the model's own prediction.
    model_size = completer.predict_frames([frame_in])[0]
    np.testing.assert_array_equal(completer(frame["rgb"], depth),
                                  completer.finish(frame_in, model_size))


def test_batches_match_single_frames_and_compile_once_per_shape(completer):
    frames = [synthetic_frame(s) for s in (11, 12)]
    singles = [completer(f["rgb"], f["depth"]) for f in frames]
    stacked = completer(np.stack([f["rgb"] for f in frames]),
                        np.stack([f["depth"] for f in frames]))
    assert stacked.shape == (2, 90, 120)
    np.testing.assert_allclose(stacked, np.stack(singles), atol=1e-5)
    other = synthetic_frame(14, (61, 83))
    # Three frames of two sizes in batches of 2: the short last batch is padded, not recompiled.
    listed = completer([frames[0]["rgb"], other["rgb"], frames[1]["rgb"]],
                       [frames[0]["depth"], other["depth"], frames[1]["depth"]], batch_size=2)
    assert [x.shape for x in listed] == [(90, 120), (61, 83), (90, 120)]
    np.testing.assert_allclose(listed[0], singles[0], atol=1e-5)
    np.testing.assert_allclose(listed[1], completer(other["rgb"], other["depth"]), atol=1e-5)
    np.testing.assert_allclose(listed[2], singles[1], atol=1e-5)
    traces = completer.traces
    assert {(1, *MODEL_HW, 3), (2, *MODEL_HW, 3)} <= set(traces)
    assert all(n == 1 for n in traces.values()), traces


@pytest.mark.parametrize("case, match", [
    ("float_mm", "looks like millimetres.*depth_scale=0.001"),
    ("all_nan", "no valid depth"),
    ("size", "differs from rgb.*registered"),
    ("rgba", "4-channel"),
    ("gray", "grayscale"),
    ("depth_8bit", "8-bit"),
    ("all_zero", "no valid depth"),
    ("out_of_range", r"no depth inside the range \[0, 2\] m"),
    ("units_per_metre", "not units per metre; use 0.001"),
])
def test_api_refuses_bad_input(completer, frame, case, match):
    rgb, depth, scale = frame["rgb"], frame["depth"], None
    metres = depth.astype(np.float32) / 1000
    if case == "float_mm":
        depth = depth.astype(np.float32)
    elif case == "all_nan":  # NaN is missing depth (a hole), so a frame of NaN has none
        depth = np.full(metres.shape, np.nan, np.float32)
    elif case == "size":
        depth = depth[:45, :60]
    elif case == "rgba":
        rgb = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], -1)
    elif case == "gray":
        rgb = rgb[..., 0]
    elif case == "depth_8bit":
        depth = (depth // 10).astype(np.uint8)
    elif case == "all_zero":
        depth = np.zeros_like(depth)
    elif case == "out_of_range":
        depth = np.full(depth.shape, 3000, np.uint16)
    elif case == "units_per_metre":
        scale = 1000
    with pytest.raises(InputError, match=match):
        completer(rgb, depth, depth_scale=scale)


def test_colorize_depth_uses_the_given_range():
    depth = np.array([[0.0, 0.5, 1.0, 1.5], [np.nan, 2.0, 3.0, np.inf]])
    picture = visualize.colorize_depth(depth, 1.0, 2.0)
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_TURBO)[0, :, ::-1]
    assert picture.shape == (2, 4, 3) and picture.dtype == np.uint8
    for (r, c) in [(0, 0), (1, 0), (1, 3)]:  # missing, NaN, inf: black
        np.testing.assert_array_equal(picture[r, c], 0)
    for (r, c), level in [((0, 1), 0), ((0, 2), 0), ((0, 3), 128), ((1, 1), 255), ((1, 2), 255)]:
        np.testing.assert_array_equal(picture[r, c], turbo[level])  # clipped to [1, 2]


# ----------------------------------------------------------------------------------- the CLI


def read_png(path: pathlib.Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image


def read_ply(path: pathlib.Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    count = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                      ("blue", "u1")])
    vertices = np.frombuffer(data[end:], dtype)
    assert len(vertices) == count
    return vertices


def test_cli_single_frame_units_preview_and_point_cloud(completer, ckpt, frame, tmp_path):
    rgb_path = write_rgb(tmp_path / "rgb.png", frame["rgb"])
    depth_path = write_gray(tmp_path / "depth.png", frame["depth"])
    mask_path = write_gray(tmp_path / "mask.png", frame["mask"].astype(np.uint8) * 255)
    k_path = tmp_path / "K.json"
    k_path.write_text(json.dumps(K_NATIVE.tolist()))
    out = tmp_path / "out" / "completed.png"
    out.parent.mkdir()
    argv = ["--ckpt", str(ckpt), "--rgb", str(rgb_path), "--depth", str(depth_path),
            "--out", str(out), "--keep_measured", "--mask", str(mask_path),
            "--intrinsics", str(k_path), "--preview_range", "0.4,1.6", "--preview_width", "0"]
    assert main(argv) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == [
        "completed.npy", "completed.ply", "completed.png", "completed_preview.png"]

    written = read_png(out)
    assert written.dtype == np.uint16 and written.shape == frame["depth"].shape
    keep = (frame["depth"] > 0) & ~frame["mask"]
    np.testing.assert_array_equal(written[keep], frame["depth"][keep])  # millimetres, as given
    metres = completer(frame["rgb"], frame["depth"], keep_measured=True, mask=frame["mask"])
    np.testing.assert_array_equal(written, np.rint(metres * 1000).astype(np.uint16))

    # The preview: titled panels and colour bars laid out as for any 90 x 120 frame; the RGB
    # as given, the completed depth and the bar's ends on the --preview_range colours.
    preview = read_png(tmp_path / "out" / "completed_preview.png")[..., ::-1]
    layout, info = visualize.preview_figure(np.zeros((90, 120, 3), np.uint8),
                                            np.ones((90, 120)), np.ones((90, 120)), (0.4, 1.6))
    assert preview.shape == layout.shape and info["depth_labels"][::2] == ["0.4 m", "1.6 m"]
    (r0, r1, c0, c1), _, (s0, s1, d0, d1), _ = info["panels"]
    np.testing.assert_array_equal(preview[r0:r1, c0:c1], frame["rgb"])
    np.testing.assert_array_equal(preview[s0:s1, d0:d1], visualize.colorize_depth(
        metres, 0.4, 1.6, invalid_color=visualize.HOLE_COLOR))
    y0, _, x0, x1 = info["depth_bar"]
    ends = visualize.colorize_depth(np.array([[0.4, 1.6]]), 0.4, 1.6)[0]
    np.testing.assert_array_equal(preview[y0, [x0, x1 - 1]], ends)

    np.testing.assert_array_equal(np.load(tmp_path / "out" / "completed.npy"), metres)
    # the point cloud is upsampled by nearest neighbour: no depth between two surfaces
    metres = completer(frame["rgb"], frame["depth"], keep_measured=True, mask=frame["mask"],
                       upsampling="nearest")
    points = read_ply(tmp_path / "out" / "completed.ply")
    v, u = np.nonzero(metres > 0)
    assert len(points) == len(v)
    np.testing.assert_array_equal(points["z"], metres[v, u])
    np.testing.assert_allclose(points["x"], (u - K_NATIVE[0, 2]) * metres[v, u] / K_NATIVE[0, 0],
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(points["y"], (v - K_NATIVE[1, 2]) * metres[v, u] / K_NATIVE[1, 1],
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(points["red"], frame["rgb"][v, u, 0])

    # An L515's quarter millimetres in, quarter millimetres out; same metres as the mm frame.
    quarter = write_gray(tmp_path / "depth_q.png", frame["depth"] * np.uint16(4))
    out_q = tmp_path / "out" / "quarter.png"
    assert main(["--ckpt", str(ckpt), "--rgb", str(rgb_path), "--depth", str(quarter),
                 "--out", str(out_q), "--depth_scale", "0.00025"]) == 0
    plain = completer(frame["rgb"], frame["depth"])
    np.testing.assert_array_equal(read_png(out_q), np.rint(plain * 4000).astype(np.uint16))


def test_cli_preview_panels_default_to_the_model_input_width(ckpt, frame, tmp_path):
    rgb_path = write_rgb(tmp_path / "rgb.png", frame["rgb"])
    depth_path = write_gray(tmp_path / "depth.png", frame["depth"])
    out = tmp_path / "out" / "c.png"
    out.parent.mkdir()
    argv = ["--ckpt", str(ckpt), "--rgb", str(rgb_path), "--depth", str(depth_path),
            "--out", str(out), "--preview_range", "0.4,1.6", "--quiet"]
    assert main(argv) == 0
    preview = read_png(tmp_path / "out" / "c_preview.png")[..., ::-1]
    h, w = frame["depth"].shape
    small = (MODEL_HW[1] * h // w, MODEL_HW[1])  # 90 x 120 frames shown at 48 x 64
    layout, info = visualize.preview_figure(np.zeros((*small, 3), np.uint8), np.ones(small),
                                            np.ones(small), (0.4, 1.6))
    assert preview.shape == layout.shape
    (r0, r1, c0, c1), (q0, q1, e0, e1) = info["panels"][:2]
    assert (r1 - r0, c1 - c0) == small
    np.testing.assert_array_equal(preview[r0:r1, c0:c1], cv2.resize(
        frame["rgb"], small[::-1], interpolation=cv2.INTER_AREA))
    # the raw depth by nearest pixel: a hole in the frame is a hole (grey) in the panel
    nearest = cv2.resize(frame["depth"], small[::-1], interpolation=cv2.INTER_NEAREST)
    holes = np.all(preview[q0:q1, e0:e1] == visualize.HOLE_COLOR, axis=-1)
    assert nearest.min() == 0 and np.array_equal(holes, nearest == 0)
    assert _status(argv[:-1] + ["--preview_width", "-1"]) == 2


def test_cli_folders_mm_and_m_frames_agree(ckpt, frame, tmp_path, capsys):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    other = synthetic_frame(21, (61, 83))
    write_rgb(tmp_path / "rgb" / "a.png", frame["rgb"])
    write_rgb(tmp_path / "rgb" / "b.png", frame["rgb"])
    write_rgb(tmp_path / "rgb" / "c.jpg", other["rgb"])
    write_gray(tmp_path / "depth" / "a.png", frame["depth"])  # millimetres
    np.save(tmp_path / "depth" / "b.npy", frame["depth"].astype(np.float32) / np.float32(1000))
    write_gray(tmp_path / "depth" / "c.png", other["depth"])
    out = tmp_path / "out"
    assert main(["--ckpt", str(ckpt), "--rgb", str(tmp_path / "rgb"), "--depth",
                 str(tmp_path / "depth"), "--out", str(out), "--batch_size", "2",
                 "--keep_measured"]) == 0
    assert "predict: 100% 3/3 frame" in capsys.readouterr().err  # progress in a log
    assert sorted(p.name for p in out.iterdir()) == [
        "a.npy", "a.png", "a_preview.png", "b.npy", "b.png", "b_preview.png", "c.npy", "c.png",
        "c_preview.png"]
    a, b, c = (read_png(out / f"{s}.png") for s in "abc")
    assert a.dtype == b.dtype == c.dtype == np.uint16
    assert a.shape == (90, 120) and c.shape == (61, 83)
    np.testing.assert_array_equal(a, b)  # the same frame in mm (PNG) and in m (.npy)
    valid = frame["depth"] > 0
    np.testing.assert_array_equal(b[valid], frame["depth"][valid])  # metres in, mm out
    np.testing.assert_array_equal(c[other["depth"] > 0], other["depth"][other["depth"] > 0])


def _bad_input(tmp_path: pathlib.Path, frame: dict, case: str):
    """(argv pieces replacing the defaults, the file the message must name, a fix fragment)."""
    write_rgb(tmp_path / "rgb.png", frame["rgb"])
    depth = write_gray(tmp_path / "depth.png", frame["depth"])
    metres = frame["depth"].astype(np.float32) / 1000
    if case == "size":
        depth = write_gray(tmp_path / "small.png", frame["depth"][:45, :60])
        return {"--depth": depth}, depth, "registered to the colour image"
    if case == "rgba":
        rgba = np.concatenate([frame["rgb"][..., ::-1], np.full((90, 120, 1), 255, np.uint8)], -1)
        path = write_gray(tmp_path / "rgba.png", rgba)
        return {"--rgb": path}, path, "drop the alpha channel"
    if case == "gray":
        path = write_gray(tmp_path / "gray.png", frame["rgb"][..., 1])
        return {"--rgb": path}, path, "3-channel RGB"
    if case == "float_mm":
        np.save(tmp_path / "mm.npy", frame["depth"].astype(np.float32))
        return {"--depth": tmp_path / "mm.npy"}, tmp_path / "mm.npy", "--depth_scale 0.001"
    if case == "all_inf":  # inf is missing depth: a frame of it has none
        np.save(tmp_path / "inf.npy", np.full_like(metres, np.inf))
        return {"--depth": tmp_path / "inf.npy"}, tmp_path / "inf.npy", "no valid depth"
    if case == "empty":
        (tmp_path / "empty.png").write_bytes(b"")
        return {"--rgb": tmp_path / "empty.png"}, tmp_path / "empty.png", "re-save"
    if case == "unreadable":
        (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
        return {"--depth": tmp_path / "broken.png"}, tmp_path / "broken.png", "re-save"
    if case == "bad_npy":
        (tmp_path / "broken.npy").write_bytes(b"not an array")
        return {"--depth": tmp_path / "broken.npy"}, tmp_path / "broken.npy", "np.save(path, array)"
    if case == "missing":
        return {"--depth": tmp_path / "nope.png"}, tmp_path / "nope.png", "check the --depth path"
    if case == "depth_8bit":
        path = write_gray(tmp_path / "d8.png", (frame["depth"] // 10).astype(np.uint8))
        return {"--depth": path}, path, "16-bit depth"
    if case == "intrinsics":
        return ({"--intrinsics": "600,600,640,360"}, "rgb.png", "give K for this resolution")
    if case == "scale":
        return {"--depth_scale": "1000"}, "--depth_scale", "use 0.001"
    if case == "folder":  # one bad frame among good ones: nothing at all is written
        for sub in ("rgbs", "depths"):
            (tmp_path / sub).mkdir()
        for s in ("a", "b", "c"):
            write_rgb(tmp_path / "rgbs" / f"{s}.png", frame["rgb"])
        write_gray(tmp_path / "depths" / "a.png", frame["depth"])
        write_gray(tmp_path / "depths" / "c.png", frame["depth"])
        np.save(tmp_path / "depths" / "b.npy", np.full((90, 120), np.nan, np.float32))
        return ({"--rgb": tmp_path / "rgbs", "--depth": tmp_path / "depths"},
                tmp_path / "depths" / "b.npy", "no valid depth")
    if case == "unpaired":
        for sub in ("rgbs", "depths"):
            (tmp_path / sub).mkdir()
        write_rgb(tmp_path / "rgbs" / "a.png", frame["rgb"])
        write_rgb(tmp_path / "rgbs" / "b.png", frame["rgb"])
        write_gray(tmp_path / "depths" / "a.png", frame["depth"])
        return ({"--rgb": tmp_path / "rgbs", "--depth": tmp_path / "depths"},
                tmp_path / "rgbs" / "b.png", "paired by file name")
    raise AssertionError(case)


BAD_CASES = ["size", "rgba", "gray", "float_mm", "all_inf", "empty", "unreadable", "bad_npy",
             "missing", "depth_8bit", "intrinsics", "scale", "folder", "unpaired"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_cli_refuses_bad_input_and_writes_nothing(ckpt, frame, tmp_path, capsys, case):
    replace, named, fix = _bad_input(tmp_path, frame, case)
    out_dir = tmp_path / "out"
    folders = "--rgb" in replace and pathlib.Path(replace["--rgb"]).is_dir()
    args = {"--ckpt": ckpt, "--rgb": tmp_path / "rgb.png", "--depth": tmp_path / "depth.png",
            "--out": out_dir if folders else out_dir / "c.png", "--intrinsics": None,
            "--depth_scale": None}
    if not folders:
        out_dir.mkdir()
    args.update(replace)
    argv = [str(x) for key, value in args.items() if value is not None for x in (key, value)]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert str(named) in err and fix in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written anywhere


def _status(argv) -> int:
    """main's exit status, also where argparse's one-line error exits (SystemExit)."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize("flags, words", [
    (["--precision", "bf16"], ["--precision bf16 is an exported model's", "--backend openvino"]),
    (["--precision", "f32"], ["--precision f32 is an exported model's", "--backend openvino"]),
    (["--precision", "int8"], ["--precision int8 is an exported model's", "--backend openvino"]),
    (["--backend", "openvino", "--step", "1"], ["--step", "one set of weights"]),
    (["--backend", "openvino", "--step", "1", "--bag", "in.bag"], ["--step", "one set of weights"]),
    (["--keep_measured", "--compose", "model"], ["--keep_measured is --compose measured"]),
    (["--compose", "model", "--mask", "mask.png"], ["--mask marks where", "--compose model"]),
], ids=["bf16_jax", "f32_jax", "int8_jax", "step_openvino", "step_openvino_bag",
        "keep_measured_model", "mask_model"])
def test_cli_refuses_backend_flags_that_do_not_go_together(ckpt, frame, tmp_path, capsys, flags,
                                                            words):
    write_rgb(tmp_path / "rgb.png", frame["rgb"])
    write_gray(tmp_path / "depth.png", frame["depth"])
    inputs = ([] if "--bag" in flags else
              ["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png")])
    before = sorted(tmp_path.rglob("*"))
    assert _status(["--ckpt", str(ckpt), *inputs, "--out", str(tmp_path / "c.png"),
                    *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert all(w in err for w in words), err
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.parametrize("mode", ["frame", "bag"])
def test_cli_openvino_backend_without_openvino_names_the_extra(ckpt, frame, tmp_path, capsys,
                                                               monkeypatch, mode):
    monkeypatch.setitem(sys.modules, "openvino", None)  # what `import openvino` meets uninstalled
    write_rgb(tmp_path / "rgb.png", frame["rgb"])
    write_gray(tmp_path / "depth.png", frame["depth"])
    inputs = (["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"),
               "--out", str(tmp_path / "c.png")] if mode == "frame"
              else ["--bag", str(tmp_path / "in.bag"), "--out", str(tmp_path / "out.bag")])
    before = sorted(tmp_path.rglob("*"))
    # checked before the model path (a JAX checkpoint here) or any input is looked at
    assert main(["--ckpt", str(ckpt), "--backend", "openvino", *inputs]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert 'needs the openvino package: pip install -e ".[openvino]"' in err, err
    assert sorted(tmp_path.rglob("*")) == before


def test_cli_exit_status_in_a_subprocess(ckpt, frame, tmp_path):
    rgb = write_rgb(tmp_path / "rgb.png", frame["rgb"])
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    before = sorted(p.name for p in tmp_path.iterdir())
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-m", "tdcnet_jax.predict", "--ckpt", str(ckpt), "--rgb", str(rgb),
         "--depth", str(broken), "--out", str(tmp_path / "c.png")],
        env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    # The whole stderr of the process (OpenCV's own decoder log included) is the one line.
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: "), proc.stderr
    assert str(broken) in proc.stderr and "re-save" in proc.stderr
    assert proc.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_importing_predict_loads_no_data_or_logging_stack():
    # A user who only completes frames needs neither the dataset machinery nor the trainer's
    # logging, nor the exporter's onnx (the [export] extra): importing the API must not pay for
    # them.
    heavy = ("tensorflow_datasets", "grain", "tensorboardX", "h5py", "onnx")
    out = subprocess.run(
        [sys.executable, "-c", "import sys, tdcnet_jax.predict, tdcnet_jax.commands.predict; "
         f"print([m for m in {heavy!r} if m in sys.modules])"],
        env=dict(os.environ, JAX_PLATFORMS="cpu",
                 PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")),
        capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
