"""TFDS builders over tiny trees in each official layout (the TransCG and Omniverse trees are
helpers' writers), with hand-chosen values."""

from __future__ import annotations

import os
import pathlib
import shutil
import sys
import types

import cv2
import numpy as np
import pytest
import tensorflow_datasets as tfds
from conftest import run_python
from helpers import (
    GT_M,
    K_D435,
    K_L515,
    OMNI_FILES,
    layout_mask,
    layout_rgb,
    omniverse_arrays,
    write_omniverse,
    write_transcg,
)
from helpers import LAYOUT_H as H
from helpers import LAYOUT_W as W

from tdcnet_jax.commands import prepare as prepare_command
from tdcnet_jax.data import files, layouts, prepare
from tdcnet_jax.data import preprocess as pp
from tdcnet_jax.errors import one_line

# ----------------------------------------------------------------------------------- TransCG
# helpers.write_transcg: TRANSCG_SCENES, K_D435 / K_L515, GT_M everywhere.


@pytest.fixture(scope="module")
def transcg_dirs(tmp_path_factory):
    src = tmp_path_factory.mktemp("transcg_src")
    dst = tmp_path_factory.mktemp("tfds")
    write_transcg(src)
    prepare.prepare("transcg", manual_dir=src, data_dir=dst, config="all")
    return src, dst


def test_transcg_native_units_masks_intrinsics_order(transcg_dirs):
    src, dst = transcg_dirs
    train = tfds.data_source("transcg/native", split="train", data_dir=dst)
    test = tfds.data_source("transcg/native", split="test", data_dir=dst)
    ids = [(e["scene"], e["view"], e["camera"]) for e in (train[i] for i in range(len(train)))]
    assert ids == [(b"scene1", b"0", b"D435"), (b"scene1", b"3", b"D435"),
                   (b"scene1", b"0", b"L515"), (b"scene2", b"1", b"D435")]
    assert len(test) == 1 and test[0]["camera"] == b"L515" and test[0]["view"] == b"2"
    for ex, (scene, view, camera) in zip((train[i] for i in range(4)), ids):
        c = 1 if camera == b"D435" else 2
        s, v = int(scene[5:]), int(view)
        mask = layout_mask(s, v + c)
        np.testing.assert_array_equal(ex["mask"][..., 0] != 0, mask)
        np.testing.assert_array_equal(ex["rgb"], layout_rgb(100 * s + 10 * c + v))
        assert ex["depth_scale"] == pytest.approx(1 / 1000 if c == 1 else 1 / 4000)
        gt = pp.depth_to_metres(ex["depth_gt"][..., 0], ex["depth_scale"], 0, 10)
        raw = pp.depth_to_metres(ex["depth"][..., 0], ex["depth_scale"], 0, 10)
        np.testing.assert_allclose(gt, GT_M, rtol=1e-6)
        np.testing.assert_allclose(raw[~mask], GT_M + 0.005, rtol=1e-6)
        np.testing.assert_array_equal(raw[mask], 0)
        k = K_D435 if c == 1 else K_L515
        np.testing.assert_allclose(ex["intrinsics"], k, rtol=1e-6)
        np.testing.assert_allclose(ex["intrinsics_native"], k, rtol=1e-6)
        np.testing.assert_array_equal(ex["native_size"], [H, W])
        assert ex["source"] == f"{scene.decode()}/{v}/rgb{c}.png".encode()


def test_transcg_resized_matches_processing_native(transcg_dirs):
    _, dst = transcg_dirs
    native = tfds.data_source("transcg/native", split="train", data_dir=dst)
    resized = tfds.data_source("transcg/resized", split="train", data_dir=dst)
    assert len(resized) == len(native)
    for i in range(len(native)):
        n, r = native[i], resized[i]
        assert r["rgb"].shape == (240, 320, 3) and r["depth"].shape == (240, 320, 1)
        # 20x nearest upscale of 12 x 16: each stored pixel repeats 20 x 20 times.
        np.testing.assert_array_equal(r["depth_gt"][..., 0],
                                      np.repeat(np.repeat(n["depth_gt"][..., 0], 20, 0), 20, 1))
        np.testing.assert_array_equal(r["mask"][..., 0],
                                      np.repeat(np.repeat(n["mask"][..., 0], 20, 0), 20, 1))
        np.testing.assert_allclose(r["intrinsics"], n["intrinsics"] * [[20], [20], [1]],
                                   rtol=1e-6)
        np.testing.assert_array_equal(r["intrinsics_native"], n["intrinsics_native"])
        cfg = pp.ProcessConfig(image_size=(240, 320))
        a, b = pp.process_example(n, cfg), pp.process_example(r, cfg)
        for key in ("depth", "depth_gt", "mask", "loss_mask", "intrinsics"):
            np.testing.assert_array_equal(a[key], b[key])
        assert np.abs(a["rgb"] - b["rgb"]).max() <= 0.5 / 255 + 1e-7


def test_second_prepare_does_nothing(transcg_dirs, tmp_path, capsys):
    src, dst = transcg_dirs
    copy = tmp_path / "tfds"
    shutil.copytree(dst, copy)
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()}
    # Even without the download: nothing is read.
    prepare.prepare("transcg", manual_dir=tmp_path / "gone", data_dir=copy, config="all")
    assert "nothing to do" in capsys.readouterr().out
    after = {p: p.stat().st_mtime_ns for p in copy.rglob("*") if p.is_file()}
    assert before == after


def test_transcg_missing_folder(tmp_path):
    with pytest.raises(files.DatasetNotFoundError) as e:
        prepare.prepare("transcg", manual_dir=tmp_path / "nowhere", data_dir=tmp_path / "o")
    assert "metadata.json" in str(e.value) and "https://graspnet.net/transcg" in str(e.value)
    src = tmp_path / "partial"
    write_transcg(src)
    shutil.rmtree(src / "scene2")
    with pytest.raises(files.DatasetNotFoundError, match=r"scene2[/\\]metadata.json"):
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o")


def test_transcg_partial_download_names_every_missing_scene(tmp_path, capsys):
    """A download without scene2 (train) and scene3 (test): one line names both; with scene3
    alone missing, splits=["train"] prepares train and says test was skipped."""
    src = tmp_path / "partial"
    write_transcg(src)
    shutil.rmtree(src / "scene2")
    shutil.rmtree(src / "scene3")
    with pytest.raises(files.DatasetNotFoundError) as e:
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o")
    line = one_line(e.value)
    assert (f"under {src} is incomplete; missing {os.path.join('scene2', 'metadata.json')}, "
            f"{os.path.join('scene3', 'metadata.json')} (splits train, test)") in line, line
    write_transcg(src)
    shutil.rmtree(src / "scene3")
    capsys.readouterr()
    prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o", config="native",
                    splits=["train"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == (f"transcg/native: wrote {{'train': 4}} to "
                    f"{tmp_path / 'o' / 'transcg' / 'native' / '1.0.0'}; skipped test (not asked)")
    assert len(tfds.data_source("transcg/native", split="train", data_dir=tmp_path / "o")) == 4


def test_transcg_corrupt_png_and_wrong_unit(tmp_path):
    src = tmp_path / "src"
    write_transcg(src)
    bad = src / "scene1" / "3" / "depth1-gt.png"
    bad.write_bytes(bad.read_bytes()[:40])  # truncated
    with pytest.raises(files.CorruptFileError, match=str(bad)):
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o1")
    write_transcg(src)
    eight_bit = src / "scene2" / "1" / "depth1.png"
    cv2.imwrite(str(eight_bit), np.full((H, W), 200, np.uint8))
    with pytest.raises(files.DepthUnitError, match="8-bit"):
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o2")
    write_transcg(src)
    metres_as_integers = src / "scene1" / "0" / "depth2-gt.png"  # 1 "unit" = 1 m, not 0.25 mm
    cv2.imwrite(str(metres_as_integers), np.full((H, W), 1, np.uint16))
    with pytest.raises(files.DepthUnitError, match="coarser unit") as e:
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "o3")
    assert str(metres_as_integers) in str(e.value)


def test_transcg_layout_with_one_scene_and_one_camera(tmp_path):
    """A small TransCG-layout dataset: no test scenes, no L515, no sample counts."""
    src = tmp_path / "src"
    layouts.write_transcg_intrinsics(src, 1, K_D435)
    (src / "metadata.json").write_text('{"train": [7], "test": []}')
    (src / "scene7").mkdir()
    (src / "scene7" / "metadata.json").write_text('{"D435_valid_perspective_list": [4, 2]}')
    for view in (4, 2):
        gt = np.full((H, W), 900, np.uint16)
        layouts.write_transcg_frame(src, 7, view, 1, rgb=layout_rgb(view), depth=gt, depth_gt=gt,
                                    mask=layout_mask(1, 1))
    prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "tfds", config="native")
    builder = tfds.builder("transcg/native", data_dir=tmp_path / "tfds")
    assert {k: v.num_examples for k, v in builder.info.splits.items()} == {"train": 2}
    source = tfds.data_source("transcg/native", split="train", data_dir=tmp_path / "tfds")
    assert [source[i]["view"] for i in range(2)] == [b"4", b"2"]
    from tdcnet_jax.data import sources

    with pytest.raises(ValueError, match="has splits \\['train'\\]"):
        sources.open_source(sources.Spec("transcg", "test"), str(tmp_path / "tfds"), False)
    with pytest.raises(FileNotFoundError, match="not prepared"):
        sources.open_source(sources.Spec("transcg", "train"), str(tmp_path / "tfds"), True)


def test_cli_prepares_and_reads_without_tensorflow(tmp_path):
    src = tmp_path / "src"
    write_transcg(src)
    run_python(f"""
        import sys
        from tdcnet_jax.commands import prepare
        prepare.main(["--dataset", "transcg", "--manual_dir", {str(src)!r},
                      "--data_dir", {str(tmp_path / 'tfds')!r}, "--config", "native"])
        import tensorflow_datasets as tfds
        source = tfds.data_source("transcg/native", split="train",
                                  data_dir={str(tmp_path / 'tfds')!r})
        assert len(source) == 4 and source[3]["depth"].dtype.name == "uint16"
        assert "tensorflow" not in sys.modules, "something imported TensorFlow"
    """)


def test_cli_dispatches_synthetic(monkeypatch, tmp_path):
    calls = []
    fake = types.ModuleType("tdcnet_jax.data.synthetic")
    fake.prepare = lambda data_dir, **kwargs: calls.append((data_dir, kwargs))
    import tdcnet_jax.data

    monkeypatch.setitem(sys.modules, "tdcnet_jax.data.synthetic", fake)
    monkeypatch.setattr(tdcnet_jax.data, "synthetic", fake, raising=False)
    prepare_command.main(["--dataset", "synthetic", "--data_dir", str(tmp_path),
                          "--num_scenes", "3", "--seed", "7"])
    prepare_command.main(["--dataset", "synthetic", "--data_dir", str(tmp_path)])
    assert calls == [(str(tmp_path), {"num_scenes": 3, "seed": 7}), (str(tmp_path), {})]
    with pytest.raises(SystemExit):
        prepare_command.main(["--dataset", "transcg", "--data_dir", str(tmp_path)])  # no manual


# -------------------------------------------------------------------------------- ClearGrasp

SYN = {"cleargrasp-dataset-train/cup-train": 2,
       "cleargrasp-dataset-test-val/synthetic-val/a-val": 1,
       "cleargrasp-dataset-test-val/synthetic-test/b-test": 1}
REAL = {"cleargrasp-dataset-test-val/real-val/d435": 1,
        "cleargrasp-dataset-test-val/real-test/d415": 1,
        "cleargrasp-dataset-test-val/real-test/d435": 1}
SYN_META = {"camera": {"field_of_view": {"x_axis_rads": 1.0, "y_axis_rads": 0.8}},
            "image": {"height_px": H, "width_px": W}}
GT_CG = 0.61234  # metres -> 3062 units of 0.2 mm


def write_cleargrasp(root):
    for folder, n in SYN.items():
        for f in range(n):
            layouts.write_cleargrasp_synthetic_frame(
                pathlib.Path(root) / folder, f, rgb=layout_rgb(f), mask=layout_mask(2, 3 + f),
                depth_gt=np.full((H, W), GT_CG, np.float32),
                meta=SYN_META if f == 0 else {})
    for folder, n in REAL.items():
        layouts.write_cleargrasp_camera_yaml(pathlib.Path(root) / folder, 10.5, 10.7, 7.9, 6.1)
        for f in range(n):
            layouts.write_cleargrasp_real_frame(
                pathlib.Path(root) / folder, 5 + f, rgb=layout_rgb(f), mask=layout_mask(4, 4),
                depth=np.where(layout_mask(4, 4), 0, 0.7).astype(np.float32),
                depth_gt=np.full((H, W), 0.75, np.float32))


@pytest.fixture(scope="module")
def cleargrasp_dir(tmp_path_factory):
    src = tmp_path_factory.mktemp("cleargrasp_src")
    dst = tmp_path_factory.mktemp("tfds_cg")
    write_cleargrasp(src)
    prepare.prepare("cleargrasp", manual_dir=src, data_dir=dst, config="native")
    return src, dst


def test_cleargrasp_splits_units_holes_intrinsics(cleargrasp_dir):
    src, dst = cleargrasp_dir

    def source(split):
        return tfds.data_source("cleargrasp/native", split=split, data_dir=dst)

    sizes = {s: len(source(s)) for s in ("synthetic_train", "synthetic_val", "synthetic_test",
                                         "real_val", "real_test")}
    assert sizes == {"synthetic_train": 2, "synthetic_val": 1, "synthetic_test": 1,
                     "real_val": 1, "real_test": 2}
    train = source("synthetic_train")
    for f in range(2):
        ex = train[f]
        assert ex["view"] == f"{f:09d}".encode() and ex["scene"] == b"cup-train"
        assert ex["depth_scale"] == pytest.approx(1 / 5000)
        gt = pp.depth_to_metres(ex["depth_gt"][..., 0], ex["depth_scale"], 0, 10)
        np.testing.assert_allclose(gt, 3062 / 5000, rtol=1e-6)  # the R channel, not G/B (-1)
        assert abs(3062 / 5000 - GT_CG) <= 1e-4
        mask = layout_mask(2, 3 + f)
        np.testing.assert_array_equal(ex["mask"][..., 0] != 0, mask)
        np.testing.assert_array_equal(ex["depth"][..., 0][mask], 0)  # holes punched
        np.testing.assert_array_equal(ex["depth"][..., 0][~mask], 3062)
        jpeg = cv2.imread(str(src / "cleargrasp-dataset-train/cup-train/rgb-imgs" /
                              f"{f:09d}-rgb.jpg"))[..., ::-1]
        np.testing.assert_array_equal(ex["rgb"], jpeg)
    fallback = (1.2112585306167603, 0.7428327202796936)  # the official default fov
    for ex, (fx_rad, fy_rad) in ((train[0], (1.0, 0.8)), (train[1], fallback)):
        fx = W / 2 / np.tan(fx_rad / 2)
        fy = H / 2 / np.tan(fy_rad / 2)
        np.testing.assert_allclose(ex["intrinsics_native"],
                                   [[fx, 0, W / 2], [0, fy, H / 2], [0, 0, 1]], rtol=1e-6)
    real = source("real_test")
    assert [e["camera"] for e in (real[0], real[1])] == [b"d415", b"d435"]
    ex = real[1]
    np.testing.assert_allclose(ex["intrinsics_native"],
                               [[10.5, 0, 7.9], [0, 10.7, 6.1], [0, 0, 1]], rtol=1e-6)
    raw = pp.depth_to_metres(ex["depth"][..., 0], ex["depth_scale"], 0, 10)
    np.testing.assert_allclose(raw[~layout_mask(4, 4)], 0.7, rtol=1e-6)
    np.testing.assert_array_equal(raw[layout_mask(4, 4)], 0)
    np.testing.assert_allclose(pp.depth_to_metres(ex["depth_gt"][..., 0], ex["depth_scale"],
                                                  0, 10), 0.75, rtol=1e-6)


def test_cleargrasp_missing_and_wrong_unit(tmp_path):
    src = tmp_path / "src"
    write_cleargrasp(src)
    shutil.rmtree(src / "cleargrasp-dataset-test-val/real-test")
    with pytest.raises(files.DatasetNotFoundError) as e:
        prepare.prepare("cleargrasp", manual_dir=src, data_dir=tmp_path / "o")
    assert "real-test" in str(e.value)
    assert "https://sites.google.com/view/cleargrasp/data" in str(e.value)
    write_cleargrasp(src)
    mm = src / "cleargrasp-dataset-test-val/real-val/d435/000000005-opaque-depth-img.exr"
    layouts.write_exr(mm, np.full((H, W), 750.0, np.float32))  # millimetres
    with pytest.raises(files.DepthUnitError, match="millimetres") as e:
        prepare.prepare("cleargrasp", manual_dir=src, data_dir=tmp_path / "o2")
    assert str(mm) in str(e.value)


def test_cleargrasp_partial_download_and_splits_from_the_command(tmp_path, capsys):
    """The test-val download without synthetic-val and real-test: the command names both in
    its one error line and which splits are complete; --splits real_val prepares that one."""
    src, dst = tmp_path / "src", tmp_path / "tfds"
    write_cleargrasp(src)
    shutil.rmtree(src / "cleargrasp-dataset-test-val/synthetic-val")
    shutil.rmtree(src / "cleargrasp-dataset-test-val/real-test")
    base = ["--dataset", "cleargrasp", "--manual_dir", str(src), "--data_dir", str(dst),
            "--config", "native"]
    assert prepare_command.main(base) == 2
    err = capsys.readouterr().err
    tv = "cleargrasp-dataset-test-val"
    assert err == (f"error: ClearGrasp: the download under {src} is incomplete; missing "
                   f"{os.path.join(tv, 'synthetic-val')}, {os.path.join(tv, 'real-test')} "
                   f"(splits synthetic_val, real_test; prepare the complete splits alone with "
                   f"--splits synthetic_train,synthetic_test,real_val) Download ClearGrasp from "
                   f"https://sites.google.com/view/cleargrasp/data and extract it so that:\n")
    assert not dst.exists() or not any(dst.rglob("*.array_record*"))
    assert prepare_command.main(base + ["--splits", "real_val,real_tset"]) == 2
    assert capsys.readouterr().err == (
        "error: splits real_tset: cleargrasp has no such split; its splits are synthetic_train, "
        "synthetic_val, synthetic_test, real_val, real_test\n")
    assert prepare_command.main(base + ["--splits", "real_val,real_test"]) == 2
    assert f"missing {os.path.join(tv, 'real-test')} (split real_test;" in \
        capsys.readouterr().err
    assert prepare_command.main(base + ["--splits", "real_val"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]  # after TFDS's own lines
    assert last == (f"cleargrasp/native: wrote {{'real_val': 1}} to "
                    f"{dst / 'cleargrasp' / 'native' / '1.0.0'}; skipped synthetic_train, "
                    f"synthetic_val, synthetic_test, real_test (not asked)")
    real_val = tfds.data_source("cleargrasp/native", split="real_val", data_dir=dst)
    assert len(real_val) == 1 and real_val[0]["camera"] == b"d435"
    np.testing.assert_allclose(real_val[0]["intrinsics_native"],
                               [[10.5, 0, 7.9], [0, 10.7, 6.1], [0, 0, 1]], rtol=1e-6)
    # prepared with real_val only: asking for another split says how to get it
    with pytest.raises(prepare.PreparationError, match="with splits real_val, without real_test"):
        prepare.prepare("cleargrasp", manual_dir=src, data_dir=dst, config="native",
                        splits=["real_test"])


# -------------------------------------------------------------------------------- Omniverse
# helpers.write_omniverse: OMNI_FILES of helpers.omniverse_arrays.


def test_omniverse_split_depth_masks_instances(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "tfds"
    write_omniverse(src)
    prepare.prepare("omniverse_object", manual_dir=src, data_dir=dst, config="all")
    train = tfds.data_source("omniverse_object/native", split="train", data_dir=dst)
    test = tfds.data_source("omniverse_object/native", split="test", data_dir=dst)
    assert len(train) == 9 and len(test) == 1  # int(0.9 * 10) sorted files
    assert test[0]["source"] == b"f2/003.h5" and train[6]["scene"] == b"f2"
    ex = train[2]
    np.testing.assert_array_equal(ex["rgb"], omniverse_arrays(2)["rgb"])
    gt_units = ex["depth_gt"][..., 0]
    assert (gt_units[0] == 50000).all() and (gt_units[7] == 2500).all()
    assert (gt_units[1:7] == 5000).all()
    transparent = omniverse_arrays(0)["instance_seg"][0].astype(bool)
    np.testing.assert_array_equal(ex["mask"][..., 0] != 0, transparent)
    np.testing.assert_array_equal(ex["depth"][..., 0], np.where(transparent, 0, gt_units))
    expect_map = omniverse_arrays(0)["instance_seg"][0] + 2 * omniverse_arrays(0)["instance_seg"][1]
    np.testing.assert_array_equal(ex["instance_map"][..., 0], expect_map)
    np.testing.assert_array_equal(ex["instance_transparent"], [True, False, False])
    np.testing.assert_allclose(ex["intrinsics_native"],
                               [[5.0, 0, 5], [0, 2 / 3 * 8, 4], [0, 0, 1]], rtol=1e-6)
    resized = tfds.data_source("omniverse_object/resized", split="train", data_dir=dst)[2]
    assert resized["depth"].shape == (240, 320, 1)
    assert resized["instance_map"].shape == (8, 10, 1)  # kept native for the redraw
    # Exactly 10 m survives the official depth_max=10 cut (strict comparison).
    np.testing.assert_array_equal(pp.depth_to_metres(gt_units, ex["depth_scale"], 0, 10)[0], 10)


def test_omniverse_missing_corrupt_wrong_unit(tmp_path):
    with pytest.raises(files.DatasetNotFoundError, match="implicit_depth"):
        prepare.prepare("omniverse_object", manual_dir=tmp_path, data_dir=tmp_path / "o")
    src = tmp_path / "src"
    write_omniverse(src)
    bad = src / OMNI_FILES[4]
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(files.CorruptFileError, match=str(bad)):
        prepare.prepare("omniverse_object", manual_dir=src, data_dir=tmp_path / "o1")
    write_omniverse(src)
    arrays = omniverse_arrays(0)
    arrays["disparity"] = np.full((8, 10), 1.0, np.float32)  # metres stored, not disparity
    layouts.write_omniverse_h5(src / OMNI_FILES[1], **arrays)
    with pytest.raises(files.DepthUnitError, match=os.path.basename(OMNI_FILES[1])):
        prepare.prepare("omniverse_object", manual_dir=src, data_dir=tmp_path / "o2")
