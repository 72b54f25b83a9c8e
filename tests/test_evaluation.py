"""tdcnet_jax.evaluation: metrics over loaders, the two baselines, table, results.json, pictures.

Truths used: ``metrics.compute_metrics`` on the whole data set concatenated (one call, no
batching, no padding), OpenCV's ``cv2.inpaint`` called directly, hand-computed metrics of tiny
frames, a linear ramp for the inpainting, OpenCV's colormap ends for the error panel, and the
host-numpy result for sharded global arrays on 2 CPU devices.
"""

from __future__ import annotations

import json

import cv2
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from conftest import REPO_ROOT, run_python
from helpers import EVAL_H as H
from helpers import EVAL_N as N
from helpers import EVAL_W as W
from helpers import cv2_inpainted, eval_batches, eval_predict_fn, make_eval_data

from tdcnet_jax import checkpoints, evaluation
from tdcnet_jax.commands import cli
from tdcnet_jax.data import files, prepare, sources
from tdcnet_jax.evaluation import metrics, set_outputs, visualize


def as_floats(tree):
    return {k: float(v) for k, v in tree.items()}


@pytest.fixture(scope="module")
def data():
    return make_eval_data()


@pytest.mark.parametrize("protocol", ["official", "full"])
def test_metrics_match_the_concatenated_data_for_any_batch_size(data, protocol):
    pred = np.asarray(eval_predict_fn(data))
    raw, gt = data["depth"], data["depth_gt"]
    # predict's default output, written out here: the raw depth where it is valid and at most
    # 2 % behind or 15 % in front of the model's, the model elsewhere.
    agreeing = np.where((raw > 0) & (raw <= 1.02 * pred) & (raw >= 0.85 * pred), raw, pred)
    outputs = {"model": pred, "predict": agreeing, "raw_depth": raw,
               "inpainted_raw_depth": cv2_inpainted(raw, data["mask"])}
    everywhere = np.ones_like(data["mask"])
    truth = {m: as_floats(metrics.compute_metrics(p, gt, data["mask"], protocol=protocol))
             for m, p in outputs.items()}
    whole = {m: as_floats(metrics.compute_metrics(p, gt, everywhere, protocol=protocol))
             for m, p in outputs.items()}
    by_size = {}
    for batch_size in (1, 3, N, N + 1):
        by_size[batch_size] = evaluation.evaluate(eval_predict_fn, eval_batches(data, batch_size),
                                                  protocol=protocol)
    for batch_size, result in by_size.items():
        assert set(result) == set(evaluation.METHODS) | {evaluation.WHOLE_FRAME}
        for method in evaluation.METHODS:
            assert set(result[method]) == set(metrics.METRIC_NAMES)
            for name in metrics.METRIC_NAMES:
                for got, want, first in (
                        (result[method][name], truth[method][name], by_size[1][method][name]),
                        (result["whole_frame"][method][name], whole[method][name],
                         by_size[1]["whole_frame"][method][name])):
                    np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-7,
                                               err_msg=f"{batch_size} {method} {name}")
                    # Bit-identical across batch sizes (one image at a time, float64 sums).
                    assert got == first, (batch_size, method, name)
    # The whole frame is not the mask: the raw depth is right outside the mask, wrong in it.
    assert by_size[1]["whole_frame"]["raw_depth"]["rmse"] < by_size[1]["raw_depth"]["rmse"]
    # The three methods really differ (the baselines are not the model).
    assert by_size[1]["raw_depth"]["rmse"] > by_size[1]["inpainted_raw_depth"]["rmse"]
    assert by_size[1]["model"]["rmse"] < by_size[1]["inpainted_raw_depth"]["rmse"]


def test_depth_norm_reports_metres(data):
    norm = 2.0
    scaled = {**data, "depth": data["depth"] / norm, "depth_gt": data["depth_gt"] / norm}
    plain = evaluation.evaluate(eval_predict_fn, eval_batches(data, 3))
    # The same model in normalized units: it sees metres / norm and answers in them.
    normed = evaluation.evaluate(
        lambda b: eval_predict_fn({**b, "depth_gt": b["depth_gt"] * norm}) / norm,
        eval_batches(scaled, 3), depth_norm=norm)
    for method in evaluation.METHODS:
        for name in metrics.METRIC_NAMES:
            np.testing.assert_allclose(normed[method][name], plain[method][name], rtol=1e-5,
                                       atol=1e-6, err_msg=f"{method} {name}")


def test_baselines_by_hand():
    """Two 8 x 8 frames (GT 1 m; a 4 x 4 mask; raw 0 on its left half, 1.08 m on its right
    half, 1 m elsewhere) and a frame with an empty mask, in batches of 2 (one padded row)."""
    gt = np.ones((3, 8, 8), np.float32)
    mask = np.zeros((3, 8, 8), bool)
    mask[:2, 2:6, 2:6] = True
    raw = np.ones((3, 8, 8), np.float32)
    raw[:2, 2:6, 2:4] = 0.0
    raw[:2, 2:6, 4:6] = 1.08
    data = {"rgb": np.zeros((3, 8, 8, 3), np.float32), "depth": raw, "depth_gt": gt,
            "mask": mask}
    out = evaluation.evaluate(lambda b: jnp.asarray(b["depth_gt"]), eval_batches(data, 2),
                              protocol="full")
    # Per masked frame: 8 pixels off by 1 m (p = 0 fails every delta), 8 by 0.08 m (ratio
    # 1.08). The empty-mask frame scores 0 everywhere and counts: averages over 3 frames.
    raw_frame = {"mse": (8 * 1.0 + 8 * 0.0064) / 16, "mae": (8 * 1.0 + 8 * 0.08) / 16,
                 "delta_1.05": 0.0, "delta_1.10": 50.0, "delta_1.25": 50.0}
    raw_frame["rmse"] = np.sqrt(raw_frame["mse"])
    raw_frame["rel"] = raw_frame["mae"]
    for name, value in raw_frame.items():
        np.testing.assert_allclose(out["raw_depth"][name], 2 * value / 3, rtol=1e-6,
                                   err_msg=name)
    # Inpainting a flat 1 m frame gives 1 m: no error, every delta passed on the masked frames.
    for name in ("mse", "rmse", "rel", "mae"):
        assert out["inpainted_raw_depth"][name] == pytest.approx(0.0, abs=1e-6)
        assert out["model"][name] == pytest.approx(0.0, abs=1e-7)
    for name in ("delta_1.05", "delta_1.10", "delta_1.25"):
        np.testing.assert_allclose(out["inpainted_raw_depth"][name], 200 / 3, rtol=1e-6)
        np.testing.assert_allclose(out["model"][name], 200 / 3, rtol=1e-6)


def test_no_valid_image_is_an_error():
    data = make_eval_data(1)
    batch = next(eval_batches(data, 1))
    batch["valid"] = np.zeros(1, bool)
    with pytest.raises(ValueError, match="no valid image"):
        evaluation.evaluate(eval_predict_fn, [batch])


def test_predict_fn_of_the_wrong_shape_is_named(data):
    with pytest.raises(ValueError, match=r"predict_fn returned shape \(3, 30, 40, 1\)"):
        evaluation.evaluate(lambda b: jnp.asarray(b["depth_gt"])[..., None], eval_batches(data, 3))


# ------------------------------------------------------------------------------- inpainting


def test_inpainting_fills_a_ramp_close_to_the_ramp():
    yy, xx = np.mgrid[:48, :64]
    ramp = (0.5 + 0.01 * xx + 0.005 * yy).astype(np.float32)
    hole = np.zeros((48, 64), bool)
    hole[20:28, 24:34] = True  # a transparent object: raw depth there is not trusted
    depth = ramp.copy()
    depth[hole] = 2.5  # a wrong reading inside the mask
    depth[5, 5] = depth[40, 50] = 0.0  # sensor holes outside it
    out = evaluation.inpaint_depth(depth, hole)
    filled = hole.copy()
    filled[5, 5] = filled[40, 50] = True
    err = np.abs(out - ramp)[filled]
    assert err.max() < 0.025 and err.mean() < 0.01  # the ramp spans 0.125 m over the hole
    np.testing.assert_array_equal(out[~filled], depth[~filled])  # the rest is untouched
    assert out.dtype == np.float32


def test_inpainted_values_stay_within_the_valid_neighbours():
    rng = np.random.default_rng(3)
    field = cv2.GaussianBlur(rng.random((60, 80)).astype(np.float32), (0, 0), 6)
    depth = (0.4 + 0.4 * (field - field.min()) / np.ptp(field)).astype(np.float32)
    mask = np.zeros((60, 80), bool)
    mask[10:35, 15:45] = True
    mask[40:55, 50:75] = True
    depth[rng.random((60, 80)) < 0.1] = 0.0
    out = evaluation.inpaint_depth(depth, mask)
    hole = mask | (depth == 0)
    valid = depth[~hole]
    assert valid.min() - 1e-6 <= out[hole].min() and out[hole].max() <= valid.max() + 1e-6
    np.testing.assert_array_equal(out[~hole], depth[~hole])


def test_inpainting_edge_cases():
    depth = np.full((6, 7), 0.8, np.float32)
    np.testing.assert_array_equal(evaluation.inpaint_depth(depth, np.zeros((6, 7), bool)), depth)
    np.testing.assert_array_equal(evaluation.inpaint_depth(depth, np.ones((6, 7), bool)),
                                  np.zeros((6, 7), np.float32))
    depth[2, 3] = np.nan
    assert evaluation.inpaint_depth(depth)[2, 3] == pytest.approx(0.8, abs=1e-6)
    with pytest.raises(ValueError, match=r"mask \(6, 6\) does not match depth \(6, 7\)"):
        evaluation.inpaint_depth(depth, np.zeros((6, 6), bool))
    # Padding rows are copied, not inpainted.
    batch = np.stack([depth, np.zeros((6, 7), np.float32)])
    out = evaluation.inpaint_batch(batch, np.zeros((2, 6, 7), bool), np.array([True, False]))
    np.testing.assert_array_equal(out[1], 0.0)


# --------------------------------------------------------------------- table and results.json


def fake_results():
    row = {"mse": 0.000144, "rmse": 0.012, "rel": 0.017, "mae": 0.008, "delta_1.05": 92.25,
           "delta_1.10": 97.86, "delta_1.25": 99.84}
    raw = {k: v * 3 for k, v in row.items()}
    inpainted = {k: v * 2 for k, v in row.items()}
    whole = {"model": inpainted, "predict": row, "raw_depth": raw, "inpainted_raw_depth": raw}
    split = {"model": row, "predict": inpainted, "raw_depth": raw,
             "inpainted_raw_depth": inpainted, "whole_frame": whole, "num_images": 5}
    other = {"model": raw, "predict": raw, "raw_depth": raw, "inpainted_raw_depth": raw}
    return {"transcg:test": split, "cleargrasp:real_test": other}


def test_format_table_prints_the_papers_columns_per_split():
    table = evaluation.format_table(fake_results())
    blocks = table.split("\n\n")
    assert len(blocks) == 2
    lines = blocks[0].splitlines()
    assert lines[0] == "transcg:test (5 images)"
    columns = ["RMSE", "REL", "MAE", "d1.05", "d1.10", "d1.25"]
    assert lines[1].split() == ["transparent", "pixels", *columns]
    labels = ["TDCNet", "predict's output", "raw depth", "inpainted raw depth"]
    assert [line.split("  ")[0] for line in lines[2:6]] == labels
    # Then the whole frame: the same rows over every valid pixel.
    assert lines[6].split() == ["every", "valid", "pixel", *columns]
    assert [line.split("  ")[0] for line in lines[7:]] == labels
    assert [float(v) for v in lines[8].split()[-6:]] == [0.012, 0.017, 0.008, 92.25, 97.86,
                                                        99.84]
    assert [float(v) for v in lines[2].split()[-6:]] == [0.012, 0.017, 0.008, 92.25, 97.86,
                                                        99.84]
    assert [float(v) for v in lines[4].split()[-6:]] == pytest.approx(
        [0.036, 0.051, 0.024, 276.75, 293.58, 299.52])
    assert blocks[1].splitlines()[0] == "cleargrasp:real_test"
    # A results.json dict prints the same (its metadata is apart from the sets).
    as_json = evaluation.results_dict(fake_results(), checkpoint="/c", step=3)
    assert evaluation.format_table(as_json) == table
    with pytest.raises(ValueError, match="no test-set results"):
        evaluation.format_table({"meta": {"protocol": "official"}, "results": {}})


def test_results_json_structure(tmp_path):
    path = evaluation.write_results(tmp_path / "sub" / "results.json", fake_results(),
                                    checkpoint=tmp_path / "ckpt", step=np.int64(1200),
                                    protocol="official", selected_by="val",
                                    image_size=(240, 320))
    content = json.loads(path.read_text())
    assert set(content) == {"meta", "results"}
    meta, sets = content["meta"], content["results"]
    assert meta["checkpoint"] == str(tmp_path / "ckpt")
    assert meta["step"] == 1200 and meta["protocol"] == "official"
    assert meta["selected_by"] == "val" and meta["image_size"] == [240, 320]
    assert set(sets) == {"transcg:test", "cleargrasp:real_test"}
    for split in ("transcg:test", "cleargrasp:real_test"):
        for method in evaluation.METHODS:
            assert set(sets[split][method]) == set(metrics.METRIC_NAMES)
    assert sets["transcg:test"]["model"]["rmse"] == 0.012
    assert sets["transcg:test"]["num_images"] == 5
    assert evaluation.read_results(path) == content
    # The metadata may also come as one dict (the trainer's call).
    again = json.loads(evaluation.write_results(
        tmp_path / "r2.json", fake_results(), {"checkpoint": "/c", "step": 5,
                                               "selected_by": "test set transcg:test"}).read_text())
    assert again["meta"]["step"] == 5 and again["meta"]["selected_by"] == "test set transcg:test"
    assert again["meta"]["protocol"] == "official"
    assert again["results"]["transcg:test"] == sets["transcg:test"]
    # A test set may be named like a metadata field: the two never share a level.
    named = evaluation.results_dict({"step": fake_results()["transcg:test"]}, step=7)
    assert named["meta"]["step"] == 7 and named["results"]["step"]["num_images"] == 5
    (tmp_path / "old.json").write_text(json.dumps({"step": 1, "transcg:test": {}}))
    with pytest.raises(ValueError, match="not a results.json of this project"):
        evaluation.read_results(tmp_path / "old.json")


def test_parse_eval_specs():
    assert sources.parse_eval_specs(" transcg:test , cleargrasp:real_test+cleargrasp:x ") == [
        "transcg:test", "cleargrasp:real_test+cleargrasp:x"]
    for bad, message in (("", "no test set"), ("transcg", "expected 'name:split'"),
                         ("a:b,a:b", "appears twice")):
        with pytest.raises(ValueError, match=message):
            sources.parse_eval_specs(bad)


def test_eval_data_config_takes_the_model_fields_from_the_checkpoint():
    data = ml_collections.ConfigDict({"image_size": (240, 320), "depth_min": 0.0,
                                      "depth_max": 10.0, "depth_norm": 1.0,
                                      "data_dir": "/somewhere", "num_workers": 2})
    data.lock()
    ckpt = {"data": {"image_size": [48, 64], "depth_min": 0.1, "depth_max": 2, "eval": "x:y"}}
    out = checkpoints.eval_data_config(data, ckpt)
    assert out.image_size == (48, 64) and out.depth_min == 0.1 and out.depth_max == 2.0
    assert out.depth_norm == 1.0 and out.data_dir == "/somewhere" and out.num_workers == 2
    with pytest.raises(checkpoints.CheckpointError, match="no data.depth_min, data.depth_max"):
        checkpoints.eval_data_config(data, {"data": {"image_size": [48, 64]}}, "ckpt")


def test_real_dataset_not_prepared_names_where_to_download(tmp_path):
    data = ml_collections.ConfigDict({"data_dir": str(tmp_path / "tfds"), "store_resized": True,
                                      "manual_dir": {"transcg": ""}})
    with pytest.raises(prepare.PreparationError) as e:
        prepare.ensure_prepared(data, ["transcg:test"])
    assert "https://graspnet.net/transcg" in str(e.value)
    assert "--config.data.manual_dir.transcg=DIR" in str(e.value)
    # With a manual_dir lacking the download: the data layer's message, kept to one line.
    (tmp_path / "empty").mkdir()
    data.manual_dir.transcg = str(tmp_path / "empty")
    with pytest.raises(files.DatasetNotFoundError) as e:
        prepare.ensure_prepared(data, ["transcg:test"])
    line = cli.one_line(e.value)
    assert "\n" not in line and "metadata.json" in line and "https://graspnet.net" in line
    with pytest.raises(ValueError, match="unknown dataset 'nope'"):
        prepare.ensure_prepared(data, ["nope:test"])


# --------------------------------------------------------------------------------- pictures


def test_visualize_relative_error_and_colours():
    gt = np.array([[1.0, 2.0, 0.005, 1.0]], np.float32)
    pred = np.array([[1.1, 1.0, 1.0, 3.0]], np.float32)
    mask = np.array([[True, True, True, False]])
    err, where = visualize.relative_error(pred, gt, mask)
    np.testing.assert_allclose(err, [[0.1, 0.5, 0.0, 0.0]], rtol=1e-6)
    np.testing.assert_array_equal(where, [[True, True, False, False]])  # GT < 1 cm left out
    jet = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_JET)[0, :, ::-1]
    values = np.array([[0.0, 0.2, 0.05]])
    pic = visualize.colorize_values(values, np.array([[True, True, False]]), 0.0, 0.1, "jet")
    np.testing.assert_array_equal(pic[0, 0], jet[0])  # zero error is a colour, not a hole
    np.testing.assert_array_equal(pic[0, 1], jet[1])  # beyond the range: saturated
    np.testing.assert_array_equal(pic[0, 2], visualize.INVALID_COLOR)
    titled = visualize.add_title(pic, "a title")
    assert titled.shape == (visualize.TITLE_HEIGHT + 1, 3, 3)
    with pytest.raises(ValueError, match="colormap 'gray'"):
        visualize.colorize_values(values, values > 0, 0, 1, "gray")


def test_error_map_pictures(tmp_path):
    data = make_eval_data(5, seed=4)
    # The 'model' is exact on the left half of the frame and 50 % too far on the right.
    right = np.zeros((H, W), bool)
    right[:, W // 2:] = True

    def predict(batch):
        gt = jnp.asarray(batch["depth_gt"])
        return jnp.where(right, 1.5 * gt, gt)

    methods = ("model", "raw_depth", "inpainted_raw_depth")  # no predict: the model is shown
    outputs = set_outputs.SetOutputs("toy:test", None, num_first=3, num_worst=0,
                                     picture_dir=tmp_path / "pics", methods=methods)
    evaluation.evaluate(predict, eval_batches(data, 2, with_ids=True), record=outputs,
                        methods=methods)
    folder = tmp_path / "pics" / "toy_test"
    names = sorted(p.name for p in folder.iterdir())
    assert [n.rsplit("_rmse", 1)[0] for n in names] == [
        "first_000_toy_test_0", "first_001_toy_test_1", "first_002_toy_test_2"]
    # The depth range is fixed once, from the first pictured batch's ground truth.
    assert outputs.depth_range == visualize.depth_range(data["depth_gt"][:2])
    panel_w, gap = W, 4
    for k, name in enumerate(names):
        picture = cv2.imread(str(folder / name))[..., ::-1]
        assert picture.shape == (visualize.TITLE_HEIGHT + H, 5 * panel_w + 4 * gap, 3)
        body = picture[visualize.TITLE_HEIGHT:]
        panels = [body[:, i * (panel_w + gap):i * (panel_w + gap) + panel_w] for i in range(5)]
        rgb_u8 = np.round(data["rgb"][k] * 255).astype(np.uint8)
        np.testing.assert_array_equal(panels[0], rgb_u8)
        # Depth panels share the set's fixed range.
        np.testing.assert_array_equal(panels[3], visualize.colorize_depth(
            data["depth_gt"][k], *outputs.depth_range))
        on = data["mask"][k] & (data["depth_gt"][k] >= 0.01)
        jet = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_JET)[0, :, ::-1]
        err = panels[4]
        if on.any():
            assert (err[on & ~right] == jet[0]).all()  # exact: level 0 of jet
            assert (err[on & right] == jet[1]).all()  # 50 % error: saturated
        grey = np.round(rgb_u8.astype(np.float32).mean(-1) / 3).astype(np.uint8)
        np.testing.assert_array_equal(err[~on][:, 0], grey[~on])


def test_pictures_show_what_predict_writes_with_the_error_over_the_whole_frame(tmp_path):
    data = make_eval_data(2, seed=4)
    right = np.zeros((H, W), bool)
    right[:, W // 2:] = True

    def predict(batch):  # 50 % too far on the right half, exact on the left
        gt = jnp.asarray(batch["depth_gt"])
        return jnp.where(right, 1.5 * gt, gt)

    outputs = set_outputs.SetOutputs("toy:test", None, num_first=2, num_worst=0,
                                     picture_dir=tmp_path / "pics")
    evaluation.evaluate(predict, eval_batches(data, 2), record=outputs)
    for k, path in enumerate(sorted((tmp_path / "pics" / "toy_test").iterdir())):
        body = cv2.imread(str(path))[visualize.TITLE_HEIGHT:, :, ::-1]
        panels = [body[:, i * (W + 4):i * (W + 4) + W] for i in range(5)]
        gt, raw = data["depth_gt"][k], data["depth"][k]
        pred = np.where(right, 1.5 * gt, gt)
        written = np.where((raw > 0) & (raw <= 1.02 * pred) & (raw >= 0.85 * pred), raw, pred)
        np.testing.assert_array_equal(panels[2], visualize.colorize_depth(
            written, *outputs.depth_range))
        jet = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_JET)[0, :, ::-1]
        # Every valid ground-truth pixel is coloured, inside the mask and out: the right half,
        # where predict keeps the model's 50 % error, is saturated everywhere.
        on = gt >= 0.01
        assert (panels[4][on & right & ~data["mask"][k]] == jet[1]).all()
        assert (panels[4][on & right & data["mask"][k]] == jet[1]).all()


# ------------------------------------------------------------------------- sharded batches


def test_global_arrays_on_two_devices_match_host_numpy():
    proc = run_python("""
        import numpy as np, jax, jax.numpy as jnp
        from helpers import TINY_MODEL, eval_batches, eval_predict_fn, make_eval_data
        from helpers import perturbed_variables
        from tdcnet_jax import evaluation, inference
        from tdcnet_jax.runtime import sharding
        from tdcnet_jax.models import TDCNet, create_model
        assert jax.device_count() == 2
        mesh = sharding.create_mesh()
        data = make_eval_data(5)
        host = evaluation.evaluate(eval_predict_fn, eval_batches(data, 4))
        glob = evaluation.evaluate(
            jax.jit(eval_predict_fn), ((sharding.host_to_global(b, mesh), ids)
                                  for b, ids in eval_batches(data, 4, with_ids=True)))
        for m in evaluation.METHODS:
            for k in host[m]:
                np.testing.assert_allclose(glob[m][k], host[m][k], rtol=1e-6, err_msg=m + k)
        model = create_model(**TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1))
        variables = perturbed_variables(model)
        rng = np.random.default_rng(0)
        batch = {"rgb": rng.random((2, 32, 32, 3), np.float32),
                 "depth": rng.uniform(0.3, 1.0, (2, 32, 32)).astype(np.float32)}
        glob = sharding.host_to_global(batch, mesh)
        sharded = inference.make_forward_fn(model, mesh=mesh)(variables, glob["rgb"],
                                                              glob["depth"])
        assert sharded.sharding.spec == sharding.batch_sharding(mesh).spec
        single = inference.make_forward_fn(model)(variables, batch["rgb"], batch["depth"])
        np.testing.assert_allclose(np.asarray(sharded), np.asarray(single), atol=1e-5)
        print("ok")
    """, devices=2, env={"PYTHONPATH": f"{REPO_ROOT / 'tests'}:{REPO_ROOT}"})
    assert proc.stdout.strip().endswith("ok")


def test_checkpoint_helpers(tmp_path):
    ckpt = tmp_path / "run" / "checkpoints" / "1200"
    assert evaluation.default_out_dir(ckpt) == tmp_path / "run" / "eval" / "step_1200"
    assert evaluation.default_out_dir(tmp_path / "conv") == tmp_path / "conv_eval"
