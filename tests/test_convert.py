"""Official PyTorch checkpoint -> orbax checkpoint, through the CLI, and the refusals."""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest

from tdcnet_jax import checkpoints
from tdcnet_jax.checkpoints import convert
from tdcnet_jax.commands import convert as convert_command

CASE = "seed1_96x128_b2"


@pytest.fixture(scope="module")
def fixture_arrays(ref_cases_dir):
    root = ref_cases_dir / CASE
    inputs = np.load(root / "inputs.npz")
    return {
        "state_dict": dict(np.load(root / "state_dict.npz")),
        "rgb": inputs["rgb"].transpose(0, 2, 3, 1),
        "depth": inputs["depth"],
        "out": np.load(root / "eval_outputs.npz")["out"][:, 0],
    }


def _rel(a, b):
    return float(np.abs(np.asarray(a) - b).max() / np.abs(b).max())


def test_official_torch_file_converts_through_the_cli_and_reproduces_the_output(
        tmp_path, fixture_arrays, torch_module):
    torch = torch_module
    ckpt = tmp_path / "checkpoint.tar"
    torch.save({"epoch": 3, "model_state_dict": {k: torch.from_numpy(v) for k, v in
                                                 fixture_arrays["state_dict"].items()}}, ckpt)
    out_dir = tmp_path / "converted"
    assert convert_command.main(["--torch", str(ckpt), "--out", str(out_dir)]) == 0

    model, variables, config = checkpoints.load(out_dir)
    assert config["data"] == {"image_size": [240, 320], "depth_min": 0.0, "depth_max": 10.0,
                              "depth_norm": 1.0}
    assert config["model"]["embed_dim"] == 24 and config["model"]["mffm_variant"] == "official"
    out = jax.jit(model.apply)(variables, fixture_arrays["rgb"], fixture_arrays["depth"])
    assert _rel(out, fixture_arrays["out"]) < 1e-4

    # A second conversion into the same folder is refused unless forced.
    assert convert_command.main(["--torch", str(ckpt), "--out", str(out_dir)]) == 2
    assert convert_command.main(["--torch", str(ckpt), "--out", str(out_dir), "--force"]) == 0


def test_bare_state_dict_pth_and_npz_and_7z(tmp_path, fixture_arrays, torch_module):
    import py7zr

    torch = torch_module
    sd = fixture_arrays["state_dict"]
    pth = tmp_path / "bare.pth"
    torch.save({f"module.{k}": torch.from_numpy(v) for k, v in sd.items()}, pth)
    npz = tmp_path / "weights.npz"
    np.savez(npz, **sd)
    # The archive holds two of the tensors: LZMA-compressing the whole (incompressible, random)
    # dict would take most of a minute and test py7zr, not the reader.
    keys = ("resnet.conv1.weight", "decoder.up4.up_net.0.weight")
    small = tmp_path / "small.pth"
    torch.save({f"module.{k}": torch.from_numpy(sd[k]) for k in keys}, small)
    archive = tmp_path / "TransCG_checkpoint.7z"
    with py7zr.SevenZipFile(archive, "w") as z:
        z.write(small, "checkpoint/checkpoint.pth")
    for path, want in ((pth, set(sd)), (npz, set(sd)), (archive, set(keys))):
        loaded = convert.read_state_dict(path)
        assert set(loaded) == want, path
        for key in keys:
            np.testing.assert_array_equal(loaded[key], sd[key])


def test_missing_and_unexpected_keys_are_refused_by_name(fixture_arrays):
    sd = dict(fixture_arrays["state_dict"])
    convert.from_torch_state_dict(sd)  # the full official dict converts, unused keys included
    assert "resnet.fc.weight" in sd and "encoder.head.weight" in sd and "encoder.norm.bias" in sd

    missing = dict(sd)
    del missing["decoder.MFFM2.fusionmoudle.pa.pa2.weight"]
    with pytest.raises(convert.ConversionError,
                       match=r"missing keys \(1\): decoder\.MFFM2\.fusionmoudle\.pa\.pa2\.weight"):
        convert.from_torch_state_dict(missing)

    extra = dict(sd)
    extra["decoder.up5._net.0.weight"] = np.zeros((3, 3, 3, 3), np.float32)
    with pytest.raises(convert.ConversionError,
                       match=r"unexpected keys \(1\): decoder\.up5\._net\.0\.weight"):
        convert.from_torch_state_dict(extra)

    wrong = dict(sd)
    wrong["final.3.weight"] = np.zeros((1, 64, 5, 5), np.float32)
    with pytest.raises(convert.ConversionError, match=r"final\.3\.weight: shape \(1, 64, 5, 5\)"):
        convert.from_torch_state_dict(wrong)

    bad_index = dict(sd)
    key = "encoder.layers.0.blocks.0.attn.relative_position_index"
    bad_index[key] = bad_index[key][::-1].copy()
    with pytest.raises(convert.ConversionError, match="does not match the window size 7"):
        convert.from_torch_state_dict(bad_index)


def test_cli_refuses_a_state_dict_that_is_not_tdcnet(tmp_path, torch_module):
    torch = torch_module
    ckpt = tmp_path / "other.pth"
    torch.save({"model_state_dict": {"fc.weight": torch.zeros(2, 2)}}, ckpt)
    proc = subprocess.run([sys.executable, "-m", "tdcnet_jax.convert", "--torch", str(ckpt),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2
    assert "unexpected keys (1): fc.weight" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()

    garbage = tmp_path / "garbage.tar"
    garbage.write_bytes(b"not a checkpoint")
    proc = subprocess.run([sys.executable, "-m", "tdcnet_jax.convert", "--torch", str(garbage),
                           "--out", str(tmp_path / "out2")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode != 0
    assert "could not read" in proc.stderr and str(garbage) in proc.stderr


def test_checkpoint_load_errors_name_the_path(tmp_path):
    with pytest.raises(checkpoints.CheckpointError, match="does not exist"):
        checkpoints.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(checkpoints.CheckpointError, match="is not a tdcnet_jax checkpoint"):
        checkpoints.load(tmp_path / "empty")
    torch_file = tmp_path / "checkpoint.tar"
    torch_file.write_bytes(b"x")
    with pytest.raises(checkpoints.CheckpointError, match="must first be converted"):
        checkpoints.load(torch_file)
