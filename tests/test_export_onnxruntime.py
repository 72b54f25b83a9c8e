"""The exported model (``tdcnet_jax.export``) run by ONNX Runtime
(``tdcnet_jax.export.onnxruntime_runtime``) against the JAX model and OpenVINO on the same inputs:
the runner, its execution providers, ``DepthCompleter(backend="onnxruntime")`` and the predict
CLI's ``--backend onnxruntime`` in each of its modes. The tiny checkpoint and its export are
test_export_openvino's fixtures.

Errors are max |ours - ref| / (max ref - min ref); float32 must match to 1e-4.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import test_export_openvino as openvino_tests
from conftest import IN_CI
from test_bags import write_bag
from test_export_openvino import _predict, inputs, jax_forward, range_err
from test_predict import synthetic_frame, write_gray, write_rgb

try:
    import onnxruntime
except ImportError:
    if IN_CI:
        raise
    pytest.skip("the ONNX Runtime tests need onnxruntime (pip install '.[onnxruntime]')",
                allow_module_level=True)

from tdcnet_jax.commands.predict import main as predict_main  # noqa: E402
from tdcnet_jax.errors import UserError  # noqa: E402
from tdcnet_jax.export.onnxruntime_runtime import OnnxRuntimeModel  # noqa: E402
from tdcnet_jax.export.openvino_runtime import OpenVINOModel  # noqa: E402
from tdcnet_jax.predict import DepthCompleter  # noqa: E402

# test_export_openvino's module fixtures (one tiny checkpoint and one export for this module)
tiny_ckpt = openvino_tests.tiny_ckpt
exported = openvino_tests.exported
TOL = 1e-4
GPU_PROVIDERS = {"TensorrtExecutionProvider", "CUDAExecutionProvider"}
CPU_ONLY = not GPU_PROVIDERS & set(onnxruntime.get_available_providers())


def one_line(error: BaseException) -> str:
    text = str(error)
    assert "\n" not in text, text
    return text


def test_onnxruntime_matches_jax_and_openvino(tiny_ckpt, exported):
    model, variables, config, _ = tiny_ckpt
    runner = OnnxRuntimeModel(exported)
    if CPU_ONLY:  # this onnxruntime has no GPU providers: the CPU, and only it
        assert runner.providers == ["CPUExecutionProvider"]
    assert runner.image_size == (64, 80) and runner.execution_precision == "f32"
    assert runner.metadata["depth_norm"] == 2.0
    assert (runner.metadata["depth_min"], runner.metadata["depth_max"]) == (0.1, 4.0)
    rgb, depth = inputs(3, 64, 80, seed=7)
    ref = jax_forward(model, variables, rgb, depth)
    assert ref.std() > 0.02 * ref.max()  # an output that varies, not a constant
    ours = runner(rgb, depth)
    ov = OpenVINOModel(exported, "f32")(rgb, depth)
    assert ours.shape == ref.shape and ours.dtype == np.float32
    errors = {"jax": range_err(ours, ref), "openvino": range_err(ours, ov)}
    said = ", ".join(f"{k} {v:.1e}" for k, v in errors.items())
    print(f"onnxruntime ({runner.providers[0]}) vs {said} of the output range")
    assert max(errors.values()) < TOL, errors
    assert range_err(runner(rgb[:1], depth[:1]), ref[:1]) < TOL  # another batch size
    with pytest.raises(UserError, match=r"expected \(B, 64, 80, 3\)"):
        runner(rgb[:, :32], depth[:, :32])


def test_providers_precision_and_damaged_files_are_one_line_errors(exported, tmp_path):
    forced = OnnxRuntimeModel(exported, providers=["CPUExecutionProvider"])
    assert forced.providers == ["CPUExecutionProvider"]
    absent = "CUDAExecutionProvider" if CPU_ONLY else "NoSuchExecutionProvider"
    with pytest.raises(UserError) as e:
        OnnxRuntimeModel(exported, providers=[absent])
    assert f"{absent} not available" in one_line(e.value) and "CPUExecutionProvider" in str(e.value)
    with pytest.raises(UserError, match="none given"):
        OnnxRuntimeModel(exported, providers=[])
    with pytest.raises(UserError) as e:
        OnnxRuntimeModel(exported, precision="bf16")
    assert "f32 only" in one_line(e.value)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(exported.read_bytes()[:5000])
    with pytest.raises(UserError) as e:
        OnnxRuntimeModel(cut)
    assert "ONNX Runtime cannot load it" in one_line(e.value)
    with pytest.raises(FileNotFoundError, match="no exported model there"):
        OnnxRuntimeModel(tmp_path / "none.onnx")


def test_depth_completer_on_onnxruntime(tiny_ckpt, exported):
    ort = DepthCompleter.from_checkpoint(exported.parent, backend="onnxruntime")
    assert (ort.backend, ort.precision, ort.image_size) == ("onnxruntime", "f32", (64, 80))
    assert (ort.depth_range, ort.depth_norm) == ((0.1, 4.0), 2.0)
    if CPU_ONLY:
        assert ort.providers == ["CPUExecutionProvider"]
    jx = DepthCompleter.from_checkpoint(tiny_ckpt[3])
    assert jx.providers == [] and jx.backend == "jax"
    rng = np.random.default_rng(5)
    frame_rgb = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    frame_depth = rng.integers(200, 3000, (50, 70)).astype(np.uint16)
    want = jx(frame_rgb, frame_depth, depth_scale=0.001)
    got = ort(frame_rgb, frame_depth, depth_scale=0.001)
    assert got.shape == (50, 70) and range_err(got, want) < TOL
    with pytest.raises(UserError, match="one set of weights"):
        DepthCompleter.from_checkpoint(exported, 3, backend="onnxruntime")
    with pytest.raises(UserError, match="backend='onnxruntime' only"):
        DepthCompleter.from_checkpoint(exported, backend="openvino",
                                       providers=["CPUExecutionProvider"])
    with pytest.raises(UserError, match="f32 only"):
        DepthCompleter.from_checkpoint(exported, backend="onnxruntime", precision="bf16")


@pytest.mark.parametrize("mode", ["frame", "folders", "bag"])
def test_predict_cli_onnxruntime_backend_matches_jax(tiny_ckpt, exported, tmp_path, capsys,
                                                     mode):
    if mode == "bag":  # three 12 x 16 frames (ROS 2)
        flags = ["--bag", str(write_bag(tmp_path / "in", ros1=False))]
    else:  # rendered D435 views of two sizes (folders: three frames, batches of 2)
        frames = [synthetic_frame(s, hw) for s, hw in ((3, (60, 80)), (4, (45, 61)), (5, (60, 80)))]
        for sub in ("rgb", "depth"):
            (tmp_path / sub).mkdir()
        for i, f in enumerate(frames[:1] if mode == "frame" else frames):
            write_rgb(tmp_path / "rgb" / f"{i}.png", f["rgb"])
            write_gray(tmp_path / "depth" / f"{i}.png", f["depth"])
        name = "0.png" if mode == "frame" else ""  # the file, or the folder
        flags = ["--rgb", str(tmp_path / "rgb" / name), "--depth", str(tmp_path / "depth" / name),
                 "--batch_size", "2"]

    def run(name, *backend):
        out = tmp_path / name
        if mode != "bag":
            out.mkdir()
        depths = _predict([*backend, *flags, "--out", str(out)], mode, out)
        return np.concatenate([np.nan_to_num(d).ravel() for d in depths]), capsys.readouterr().out

    ref, _ = run("jax", "--ckpt", str(tiny_ckpt[3]))
    assert ref.std() > 0.02 * ref.max()
    model = exported.parent if mode == "folders" else exported  # the folder or the file
    precision = ["--precision", "f32"] if mode == "frame" else []  # f32 given, or the default
    got, text = run("ort", "--ckpt", str(model), "--backend", "onnxruntime", *precision)
    line = next(x for x in text.splitlines() if x.startswith("backend onnxruntime"))
    source = "--precision f32" if precision else "the default"
    provider = "CPUExecutionProvider" if CPU_ONLY else ""
    assert (f"backend onnxruntime on {provider}" in line and f"precision f32 ({source}" in line
            and str(exported) in line), line
    assert got.shape == ref.shape
    err = range_err(got, ref)
    print(f"predict --backend onnxruntime vs jax, {mode}: {err:.1e} of the output range")
    assert err < TOL, err


def _status(argv) -> int:
    """predict's exit status, also where argparse's one-line error exits (SystemExit)."""
    try:
        return predict_main(argv)
    except SystemExit as stop:
        return stop.code


def test_predict_cli_refuses_what_onnxruntime_cannot_run(tiny_ckpt, exported, tmp_path, capsys,
                                                         monkeypatch):
    (tmp_path / "frames").mkdir()
    frame = synthetic_frame(3, (30, 40))
    frames = ["--rgb", str(write_rgb(tmp_path / "frames" / "rgb.png", frame["rgb"])),
              "--depth", str(write_gray(tmp_path / "frames" / "depth.png", frame["depth"]))]
    before = sorted(tmp_path.rglob("*"))
    ort = ["--backend", "onnxruntime"]
    cases = [
        ([*ort, "--ckpt", str(exported), "--precision", "bf16"],
         ["--precision bf16", "onnxruntime runs f32 only"]),
        ([*ort, "--ckpt", str(exported), "--step", "1"], ["--step", "one set of weights"]),
        ([*ort, "--ckpt", str(tiny_ckpt[3])],  # a JAX checkpoint
         ["no model.onnx in this folder", "--backend onnxruntime", "python -m tdcnet_jax.export"]),
        (["--ckpt", str(exported)], ["an exported model", "onnxruntime"]),
    ]
    for flags, words in cases:
        assert _status([*flags, *frames, "--out", str(tmp_path / "c.png")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: "), err
        assert all(w in err for w in words), (words, err)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # what `import` meets uninstalled
    assert _status([*ort, "--ckpt", str(exported), *frames, "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[onnxruntime]"' in err, err
    assert sorted(tmp_path.rglob("*")) == before
