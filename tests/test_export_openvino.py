"""The ONNX export (``tdcnet_jax.export``) run by OpenVINO (``tdcnet_jax.export.openvino_runtime``)
against the JAX model: tiny variants of every building block, the CLI round trip, the predict
CLI's ``--backend openvino`` in each of its modes, and the full official-size model on the parity
fixture; and ONNX Runtime (``tdcnet_jax.export.onnxruntime_runtime``, the second backend) against
JAX and OpenVINO on the same exported model.

Errors are max |ours - jax| / max |jax|. float32 must match to 1e-4; bf16 (the CPU's bf16 units
where it has them) to 5e-2 of the output range.
"""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import IN_CI
from helpers import (
    TINY_MODEL,
    initial_variables,
    read_topic,
    synthetic_frame,
    write_bag,
    write_gray,
    write_rgb,
)

from tdcnet_jax.models import TDCNet, create_model, model_config_dict

try:
    import onnx  # noqa: F401
    import onnxruntime
    import openvino  # noqa: F401
except ImportError:
    if IN_CI:
        raise
    pytest.skip("the export tests need onnx, openvino and onnxruntime "
                "(pip install '.[export,openvino,onnxruntime]')", allow_module_level=True)

from tdcnet_jax import checkpoints  # noqa: E402
from tdcnet_jax.commands.export import main as export_main  # noqa: E402
from tdcnet_jax.commands.predict import main as predict_main  # noqa: E402
from tdcnet_jax.errors import UserError  # noqa: E402
from tdcnet_jax.export import tdcnet_to_onnx  # noqa: E402
from tdcnet_jax.export.onnxruntime_runtime import OnnxRuntimeModel  # noqa: E402
from tdcnet_jax.export.openvino_runtime import OpenVINOModel  # noqa: E402
from tdcnet_jax.predict import DepthCompleter  # noqa: E402

# TINY_MODEL with two Swin blocks in stages 1 and 2 and two heads in stage 2.
EXPORT_MODEL = dict(TINY_MODEL, depths=(2, 2, 1, 1), num_heads=(1, 2, 1, 1), stem_features=8)


def rel_err(ours, ref) -> float:
    ref = np.asarray(ref, np.float64)
    return float(np.abs(np.asarray(ours, np.float64) - ref).max() / np.abs(ref).max())


def range_err(ours, ref) -> float:
    """max |ours - ref| / (max ref - min ref)."""
    ref = np.asarray(ref, np.float64)
    return float(np.abs(np.asarray(ours, np.float64) - ref).max() / (ref.max() - ref.min()))


def inputs(b, h, w, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 1.5, (b, h, w)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    return rng.uniform(size=(b, h, w, 3)).astype(np.float32), depth


def tiny_variables(model, h, w, seed=1):
    """Random weights with BatchNorm statistics and affine parameters away from their initial
    values (so that the folding into the convolutions is exercised), and a positive output bias
    (so that the final ReLU keeps the output)."""
    abstract = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, h, w, 3)),
                              jnp.zeros((1, h, w)))
    variables = initial_variables(abstract, seed)
    rng = np.random.default_rng(seed)

    def perturb(path, x):
        name = jax.tree_util.keystr(path)
        if "'var'" in name:
            return jnp.asarray(rng.uniform(0.5, 1.5, x.shape), jnp.float32)
        if "'mean'" in name or name.endswith("['bias']") or name.endswith("['scale']"):
            return jnp.asarray(x + rng.normal(0, 0.3, x.shape), jnp.float32)
        return x

    variables = jax.tree_util.tree_map_with_path(perturb, variables)
    variables["params"]["final"]["conv2"]["bias"] = jnp.full((1,), 0.3)
    return variables


def jax_forward(model, variables, rgb, depth):
    return np.asarray(jax.jit(lambda v, r, d: model.apply(v, r, d))(variables, rgb, depth))


@pytest.mark.parametrize("options, hw", [
    ({}, (64, 80)),  # TDCNet (official MFFM), a size of multiples of 16
    # Swin on RGB + CNN on depth, FFM, no decoder residual, BatchNorm eps 1e-5; a size that is
    # edge-padded to 16 and cropped back, Swin windows padded, a stage smaller than a window.
    (dict(backbone_a="swin", input_a="rgb", backbone_b="cnn", input_b="depth", fusion="ffm",
          residual=False, bn_eps_quirk=False), (70, 90)),
    # Both branches CNN (scopes resnet_a / resnet_b) on RGB-D and depth, the paper's MFFM.
    (dict(backbone_a="cnn", input_a="rgbd", backbone_b="cnn", input_b="depth",
          mffm_variant="paper"), (64, 96)),
])
def test_tiny_export_matches_jax(tmp_path, options, hw):
    model = create_model(**EXPORT_MODEL, **options)
    variables = tiny_variables(model, *hw)
    rgb, depth = inputs(2, *hw)
    ref = jax_forward(model, variables, rgb, depth)
    assert ref.std() > 0.02 * np.abs(ref).max()  # an output that varies, not a constant
    path = tmp_path / "tiny.onnx"
    onnx.save(tdcnet_to_onnx(model, variables, hw), path)
    for precision, tol in (("f32", 1e-4), ("bf16", 5e-2)):
        out = OpenVINOModel(path, precision)(rgb, depth)
        assert out.shape == ref.shape
        err = rel_err(out, ref)
        assert err < tol, (precision, err)
        if precision == "f32":
            assert rel_err(OpenVINOModel(path, precision)(rgb[:1], depth[:1]), ref[:1]) < tol


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    """(model, variables, config, checkpoint folder): EXPORT_MODEL at 64 x 80, depth range
    [0.1, 4] m, depth_norm 2."""
    model = create_model(**EXPORT_MODEL)
    variables = tiny_variables(model, 64, 80, seed=0)  # output > 0 on every test frame
    config = {"model": model_config_dict(model),
              "data": {"image_size": [64, 80], "depth_min": 0.1, "depth_max": 4.0,
                       "depth_norm": 2.0}}
    ckpt = checkpoints.save_model(tmp_path_factory.mktemp("tiny") / "ckpt", variables, config)
    return model, variables, config, ckpt


@pytest.fixture(scope="module")
def exported(tiny_ckpt, tmp_path_factory):
    """``tiny_ckpt`` written by the export CLI: exported/model.onnx."""
    out = tmp_path_factory.mktemp("exported") / "model.onnx"
    assert export_main(["--ckpt", str(tiny_ckpt[3]), "--out", str(out)]) == 0
    return out


def test_export_cli_writes_a_self_describing_model(tiny_ckpt, exported, tmp_path, capsys):
    model, variables, config, ckpt = tiny_ckpt
    hw = (64, 80)
    bad = tmp_path / "out" / "model.txt"
    assert export_main(["--ckpt", str(ckpt), "--out", str(bad)]) == 2
    assert "expected a file name ending in .onnx" in capsys.readouterr().err
    assert not bad.parent.exists()
    assert export_main(["--ckpt", str(tmp_path / "nothing"), "--out",
                        str(tmp_path / "m.onnx")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1

    out = exported
    assert out.stat().st_size > 0 and not out.with_name(out.name + ".part").exists()
    runner = OpenVINOModel(out, "f32")
    assert runner.image_size == hw
    assert runner.metadata["depth_norm"] == 2.0
    assert runner.metadata["depth_min"] == 0.1 and runner.metadata["depth_max"] == 4.0
    assert runner.metadata["model"] == json.loads(json.dumps(config["model"]))
    rgb, depth = inputs(3, *hw, seed=4)
    assert rel_err(runner(rgb, depth), jax_forward(model, variables, rgb, depth)) < 1e-4
    with pytest.raises(ValueError, match=r"expected \(B, 64, 80, 3\)"):
        runner(rgb[:, :32], depth[:, :32])

    # DepthCompleter end to end (frames of another size in, metres out) on either backend.
    ov = DepthCompleter.from_checkpoint(out.parent, backend="openvino", precision="f32")
    assert (ov.image_size, ov.depth_range, ov.depth_norm) == (hw, (0.1, 4.0), 2.0)
    jx = DepthCompleter.from_checkpoint(ckpt)
    rng = np.random.default_rng(5)
    frame_rgb = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    frame_depth = rng.integers(200, 3000, (50, 70)).astype(np.uint16)
    # the model's output compared (the default rule's choices may flip at rounding level)
    want = jx(frame_rgb, frame_depth, depth_scale=0.001, compose="model")
    got = ov(frame_rgb, frame_depth, depth_scale=0.001, compose="model")
    assert got.shape == (50, 70) and rel_err(got, want) < 1e-4


def _predict(argv, mode, out):
    """Runs the predict CLI (status 0): the completed depths (metres) it wrote to ``out``."""
    assert predict_main(argv) == 0
    if mode == "bag":
        msgs = read_topic(out, "/camera/completed_depth/image_raw")
        depths = [np.frombuffer(bytes(m.data), "<f4").reshape(m.height, m.width)
                  for _, m in msgs]
    else:
        depths = [np.load(p) for p in sorted(out.glob("*.npy"))]
    return depths


def _cli_inputs(tmp_path, mode: str) -> list[str]:
    """The predict CLI's input flags for ``mode``: a ROS 2 bag of three 12 x 16 frames, or
    rendered D435 views of two sizes (one frame, or folders of three in batches of 2). The
    backends are compared on the model's output (``--compose model``): the default rule's
    choice between model and measurement may flip where the two differ by rounding."""
    if mode == "bag":
        return ["--bag", str(write_bag(tmp_path / "in", ros1=False)), "--compose", "model"]
    frames = [synthetic_frame(s, hw) for s, hw in ((3, (60, 80)), (4, (45, 61)), (5, (60, 80)))]
    for sub in ("rgb", "depth"):
        (tmp_path / sub).mkdir()
    for i, f in enumerate(frames[:1] if mode == "frame" else frames):
        write_rgb(tmp_path / "rgb" / f"{i}.png", f["rgb"])
        write_gray(tmp_path / "depth" / f"{i}.png", f["depth"])
    name = "0.png" if mode == "frame" else ""  # the file, or the folder
    return ["--rgb", str(tmp_path / "rgb" / name), "--depth", str(tmp_path / "depth" / name),
            "--batch_size", "2", "--compose", "model"]


@pytest.mark.parametrize("mode", ["frame", "folders", "bag"])
def test_predict_cli_openvino_backend_matches_jax(tiny_ckpt, exported, tmp_path, capsys, mode):
    inputs = _cli_inputs(tmp_path, mode)

    def run(name, *flags):
        out = tmp_path / name
        if mode != "bag":
            out.mkdir()
        depths = _predict([*flags, *inputs, "--out", str(out)], mode, out)
        return depths, capsys.readouterr().out

    ref, text = run("jax", "--ckpt", str(tiny_ckpt[3]))
    assert f"backend jax on {jax.default_backend()}, precision f32 (the checkpoint's" in text
    assert len(ref) == (1 if mode == "frame" else 3)
    ref_all = np.concatenate([np.nan_to_num(d).ravel() for d in ref])
    assert ref_all.std() > 0.02 * ref_all.max()  # an output that varies, not a constant
    model = exported.parent if mode == "folders" else exported  # the folder or the file
    errors = {}
    for precision, tol in (("f32", 1e-4), ("bf16", 5e-2)):
        got, text = run(precision, "--ckpt", str(model), "--backend", "openvino",
                        "--precision", precision)
        line = next(x for x in text.splitlines() if x.startswith("backend openvino"))
        assert f"(--precision {precision}" in line and str(exported) in line, line
        ran = line.split("precision ")[1].split()[0]
        assert ran == precision or f"{precision} asked" in line, line  # bf16 on a CPU without
        assert [d.shape for d in got] == [d.shape for d in ref]
        err = range_err(np.concatenate([np.nan_to_num(d).ravel() for d in got]), ref_all)
        errors[f"{precision} (ran {ran})"] = f"{err:.1e}"
        assert err < tol, (precision, err)
    print(f"predict --backend openvino vs jax, {mode}: {errors} of the output range")


def test_predict_cli_refuses_what_openvino_cannot_run(tiny_ckpt, exported, tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    frame = synthetic_frame(3, (30, 40))
    frames = ["--rgb", str(write_rgb(tmp_path / "frames" / "rgb.png", frame["rgb"])),
              "--depth", str(write_gray(tmp_path / "frames" / "depth.png", frame["depth"]))]
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(exported.read_bytes()[:5000])
    before = sorted(tmp_path.rglob("*"))
    for flags, words in (
            (["--backend", "openvino", "--ckpt", str(tiny_ckpt[3])],  # a JAX checkpoint
             ["no model.onnx in this folder", "python -m tdcnet_jax.export"]),
            (["--backend", "openvino", "--ckpt", str(cut)],
             [str(cut), "OpenVINO cannot read it", "python -m tdcnet_jax.export"]),
            (["--ckpt", str(exported)], ["an exported model", "--backend openvino"])):
        assert predict_main([*flags, *frames, "--out", str(tmp_path / "c.png")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: "), err
        assert all(w in err for w in words), err
    assert sorted(tmp_path.rglob("*")) == before


def test_export_refuses_what_it_cannot_mirror():
    class Variant(TDCNet):
        pass

    with pytest.raises(ValueError, match="only tdcnet_jax.models.TDCNet itself"):
        tdcnet_to_onnx(Variant(), {}, (64, 64))
    with pytest.raises(ValueError, match="expected at least 64x64"):
        tdcnet_to_onnx(create_model(**EXPORT_MODEL), {}, (48, 64))


def test_full_model_on_the_parity_fixture(ref_cases_dir, tmp_path):
    from tdcnet_jax.checkpoints.convert import from_torch_state_dict

    root = ref_cases_dir / "seed1_96x128_b2"
    variables = from_torch_state_dict(dict(np.load(root / "state_dict.npz")))
    data = np.load(root / "inputs.npz")
    rgb, depth = data["rgb"].transpose(0, 2, 3, 1), data["depth"]
    model = TDCNet()
    ref = jax_forward(model, variables, rgb, depth)
    path = tmp_path / "tdcnet.onnx"
    onnx.save(tdcnet_to_onnx(model, variables, depth.shape[1:]), path)
    f32 = OpenVINOModel(path, "f32")(rgb, depth)
    assert rel_err(f32, ref) < 1e-4
    bf16 = OpenVINOModel(path, "bf16")(rgb, depth)
    err = range_err(bf16, ref)
    print(f"exported full model vs JAX: f32 {rel_err(f32, ref):.2e} (of max), bf16 {err:.2e} "
          f"(of the output range)")
    assert err < 5e-2, err


# ------------------------------------------------------------------------ ONNX Runtime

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
    want = jx(frame_rgb, frame_depth, depth_scale=0.001, compose="model")
    got = ort(frame_rgb, frame_depth, depth_scale=0.001, compose="model")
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
    flags = _cli_inputs(tmp_path, mode)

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
