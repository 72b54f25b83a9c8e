"""INT8 quantization of an exported model (``export --int8``, ``tdcnet_jax.export.quantize``) and
its runtime paths (``--precision int8``, ``DepthCompleter(..., precision="int8")``).

Calibration frames are written as a camera's are (8-bit colour PNG, 16-bit depth PNG in
millimetres); the calibration inputs are checked against the preprocessing done here by hand,
the stored ``int8_error`` against the two models run on those inputs, and every refusal is one
line that leaves nothing written.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import IN_CI
from helpers import TINY_CKPT_DEPTH_MAX, TINY_CKPT_HW, synthetic_frame, write_gray, write_rgb

try:
    import nncf  # noqa: F401
    import onnx  # noqa: F401
    import openvino  # noqa: F401
except ImportError:
    if IN_CI:
        raise
    pytest.skip("the INT8 tests need nncf, onnx and openvino (pip install '.[export,int8]')",
                allow_module_level=True)

from tdcnet_jax.commands.export import main as export_main  # noqa: E402
from tdcnet_jax.commands.predict import main as predict_main  # noqa: E402
from tdcnet_jax.errors import UserError  # noqa: E402
from tdcnet_jax.export.openvino_runtime import OpenVINOModel  # noqa: E402
from tdcnet_jax.predict import (
    DepthCompleter,  # noqa: E402
    calibration,  # noqa: E402
)

N_FRAMES = 5
HW = TINY_CKPT_HW
EXPORT_HW = (64, 80)  # the exporter's least size for the MFFM's padding is 64


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory):
    """DIR/rgb/NNN.png and DIR/depth/NNN.png (mm), as a RealSense recorder writes them."""
    root = tmp_path_factory.mktemp("capture")
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    frames = []
    for i in range(N_FRAMES):
        f = synthetic_frame(10 + i)
        write_rgb(root / "rgb" / f"{i:03d}.png", f["rgb"])
        write_gray(root / "depth" / f"{i:03d}.png", f["depth"])
        frames.append(f)
    return root, frames


def by_hand(frame, hw=EXPORT_HW) -> tuple[np.ndarray, np.ndarray]:
    """The model inputs of one frame: mm -> m, the [0, depth_max] range cut, RGB bilinear and
    depth nearest resize to the model's size, on float32 (no rounding), rgb / 255 (depth_norm 1)."""
    metres = frame["depth"].astype(np.float32) * np.float32(0.001)
    metres[metres > TINY_CKPT_DEPTH_MAX] = 0.0
    rgb = cv2.resize(frame["rgb"].astype(np.float32), hw[::-1], interpolation=cv2.INTER_LINEAR)
    depth = cv2.resize(metres, hw[::-1], interpolation=cv2.INTER_NEAREST)
    return rgb.astype(np.float32) / np.float32(255.0), depth


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, capture_folder, tmp_path_factory):
    folder, _ = capture_folder
    out = tmp_path_factory.mktemp("exported") / "model.onnx"
    assert export_main(["--ckpt", str(tiny_checkpoint), "--out", str(out), "--image_size",
                        ",".join(map(str, EXPORT_HW)), "--int8",
                        "--calibration", str(folder), "--calibration_frames", "3",
                        "--max_int8_error", "0.2"]) == 0
    return out


def test_calibration_frames_are_spread_over_the_folder_and_preprocessed_like_predict(
        capture_folder):
    folder, frames = capture_folder
    calib = calibration.calibration_inputs(str(folder), HW, 1.0, None, frames=3,
                                        depth_range=(0.0, TINY_CKPT_DEPTH_MAX))
    assert len(calib) == 3 and calib.source == str(folder)
    for k, i in enumerate((0, 2, 4)):  # evenly over 5 frames: first, middle, last
        rgb, depth = by_hand(frames[i], HW)
        np.testing.assert_allclose(calib.rgb[k], rgb, atol=1e-6)
        np.testing.assert_allclose(calib.depth[k], depth, atol=1e-6)  # mm -> m to 1 ulp
    assert len(calibration.calibration_inputs(str(folder), HW, 1.0, None, frames=50)) == N_FRAMES


def test_calibration_from_a_prepared_split_is_what_evaluation_reads(synthetic_tfds):
    import ml_collections

    from configs import synthetic
    from tdcnet_jax.data import pipeline

    data = synthetic.get_config("tiny").data
    data.data_dir = str(synthetic_tfds)
    calib = calibration.calibration_inputs("synthetic_transparent:train", data.image_size, 1.0,
                                        data, frames=2)
    loader = pipeline.make_eval_loader(ml_collections.ConfigDict(data),
                                       "synthetic_transparent:train", 1)
    seen = [{k: np.asarray(v) for k, v in b.items()} for b in loader]
    assert len(calib) == 2
    for k, i in enumerate((0, len(seen) - 1)):
        np.testing.assert_array_equal(calib.rgb[k], seen[i]["rgb"][0])
        np.testing.assert_array_equal(calib.depth[k], seen[i]["depth"][0])


def test_export_int8_writes_a_checked_self_describing_model(exported, capture_folder):
    folder, frames = capture_folder
    xml = exported.with_name("model_int8.xml")
    assert xml.is_file() and xml.with_suffix(".bin").is_file() and exported.is_file()
    assert not [p for p in exported.parent.iterdir() if p.name.startswith(".tdcnet")]
    f32 = OpenVINOModel(exported, "f32")
    q = OpenVINOModel(xml, "int8")
    meta = q.metadata
    assert meta["precision"] == "int8" and meta["calibration"] == str(folder)
    assert meta["calibration_frames"] == 3
    for key in ("image_size", "depth_min", "depth_max", "depth_norm", "model"):
        assert meta[key] == f32.metadata[key]
    assert q.image_size == f32.image_size == EXPORT_HW and q.execution_precision == "int8"
    # The stored error is that of the two models on the calibration inputs, computed here.
    inputs = [by_hand(frames[i]) for i in (0, 2, 4)]
    rgb, depth = np.stack([r for r, _ in inputs]), np.stack([d for _, d in inputs])
    want, got = f32(rgb, depth), q(rgb, depth)
    error = np.sqrt(np.mean((got.astype(np.float64) - want) ** 2)) / np.mean(np.abs(want))
    np.testing.assert_allclose(meta["int8_error"], error, rtol=1e-2)  # batch 1 vs 3 kernels
    assert 0 < meta["int8_error"] <= 0.2
    # The quantized model runs any batch size and stays close on other frames too.
    other = by_hand(synthetic_frame(99))
    one = q(other[0][None], other[1][None])
    assert one.shape == (1, *EXPORT_HW)
    assert np.abs(one - f32(other[0][None], other[1][None])).mean() < 0.2 * np.abs(want).mean()


def test_predict_precision_int8_is_the_depth_completer_with_the_int8_model(exported, tmp_path,
                                                                          capsys):
    f = synthetic_frame(21)
    rgb, depth = write_rgb(tmp_path / "rgb.png", f["rgb"]), write_gray(tmp_path / "d.png",
                                                                        f["depth"])
    out = tmp_path / "out.png"
    assert predict_main(["--backend", "openvino", "--precision", "int8", "--ckpt",
                         str(exported.parent), "--rgb", str(rgb), "--depth", str(depth),
                         "--out", str(out), "--compose", "model"]) == 0
    assert "precision int8" in capsys.readouterr().out
    completer = DepthCompleter.from_checkpoint(exported.parent, backend="openvino",
                                               precision="int8")
    assert completer.precision == "int8"
    want = completer(f["rgb"], f["depth"], depth_scale=0.001, compose="model")
    written = cv2.imread(str(out), cv2.IMREAD_UNCHANGED).astype(np.float32) * 0.001
    np.testing.assert_allclose(written, want, atol=1e-3)


def test_int8_refusals_are_one_line_and_leave_nothing(tiny_checkpoint, capture_folder, exported,
                                                      tmp_path, capsys):
    folder, _ = capture_folder
    out = tmp_path / "new" / "model.onnx"
    out.parent.mkdir()

    def refused(argv, needle, main=export_main):
        try:
            status = main(argv)
        except SystemExit as e:  # a flag error, from the parser
            status = e.code
        assert status == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
        assert not list(out.parent.iterdir())

    base = ["--ckpt", str(tiny_checkpoint), "--out", str(out), "--image_size", "64,80"]
    refused(base + ["--int8", "--calibration", str(folder), "--max_int8_error", "1e-6"],
            f"{out.with_name('model_int8.xml')}: not written; the INT8 model's error on the 5 "
            f"calibration frames of {folder} is")
    refused(base + ["--int8"], "--int8 and --calibration go together")
    refused(base + ["--calibration", str(folder)], "--int8 and --calibration go together")
    refused(base + ["--int8", "--calibration", str(tmp_path / "none")], "no such folder")
    empty = tmp_path / "empty"
    empty.mkdir()
    refused(base + ["--int8", "--calibration", str(empty)], "no rgb/ and depth/ folders")
    frame = ["--rgb", str(folder / "rgb" / "000.png"), "--depth",
             str(folder / "depth" / "000.png"), "--out", str(out.parent / "o.png")]
    refused(["--backend", "onnxruntime", "--precision", "int8", "--ckpt",
             str(exported.parent)] + frame, "runs f32 only", predict_main)
    refused(["--backend", "onnxruntime", "--ckpt", str(exported.with_name("model_int8.xml"))]
            + frame, "an OpenVINO model", predict_main)
    refused(["--backend", "openvino", "--precision", "f32", "--ckpt",
             str(exported.with_name("model_int8.xml"))] + frame, "an INT8 model", predict_main)
    with pytest.raises(UserError, match="a float32 model; precision int8"):
        OpenVINOModel(exported, "int8")
    with pytest.raises(UserError, match="backend='openvino'"):
        DepthCompleter.from_checkpoint(tiny_checkpoint, precision="int8")
    assert json.loads(json.dumps(OpenVINOModel(exported).metadata))["depth_norm"] == 1.0
