"""evaluate.py end to end on a tiny synthetic test split (10 scenes: 4 test images), and its
wrong-use messages.

Truths used: the model applied directly (``model.apply``) to the pipeline's batches and
``metrics.compute_metrics`` on them concatenated; OpenCV's ``cv2.inpaint`` called directly; the
checkpoint config's image size as the shape of what the pipeline yields and of the pictures.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import cv2
import jax
import ml_collections
import numpy as np
import pytest
from helpers import REPO_ROOT, check_page, cv2_inpainted, save_tiny_checkpoint
from helpers import TINY_CKPT_HW as TINY_HW

from configs import default
from tdcnet_jax import checkpoints, evaluation
from tdcnet_jax.checkpoints import convert
from tdcnet_jax.data import pipeline
from tdcnet_jax.evaluation import metrics, per_image, set_outputs, visualize

SPLIT = "synthetic_transparent:test"
CONFIG_FILE = '''
from configs import default


def get_config():
    config = default.get_config()
    config.data.data_dir = {data_dir!r}
    config.data.num_workers = 0
    config.data.eval = "{split}"
    config.data.synthetic.num_scenes = 10
    config.data.synthetic.seed = 0
    config.eval_batch_size = 3
    return config
'''


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "evaluate.py", *map(str, args)], cwd=REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=600)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("evaluate_cli")
    config = root / "eval_config.py"
    config.write_text(CONFIG_FILE.format(data_dir=str(root / "tfds"), split=SPLIT))
    return {"root": root, "data_dir": root / "tfds", "config": config}


@pytest.fixture(scope="module")
def tiny_ckpt(env) -> pathlib.Path:
    """helpers' tiny checkpoint with this file's settings (not conftest's ``tiny_checkpoint``):
    depth range [0, 10] m, weights of seed 1, the eval split and batch size in its config."""
    return save_tiny_checkpoint(env["root"] / "tiny", depth_max=10.0, seed=1,
                                data={"eval": SPLIT}, eval_batch_size=3)


@pytest.fixture(scope="module")
def tiny_run(env, tiny_ckpt):
    """The first run: the synthetic data set is not there yet and gets prepared."""
    assert not env["data_dir"].exists()
    out = env["root"] / "tiny_out"
    proc = run_cli("--ckpt", tiny_ckpt, "--config", env["config"], "--num_pictures", 2,
                   "--num_worst", 2, "--out", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc, out


@pytest.fixture(scope="module")
def official_ckpt(env, ref_cases_dir) -> pathlib.Path:
    state_dict = dict(np.load(ref_cases_dir / "seed1_96x128_b2" / "state_dict.npz"))
    variables = convert.from_torch_state_dict(state_dict)
    return checkpoints.save_model(env["root"] / "official", variables,
                                    convert.official_config())


def local_data_config(env) -> ml_collections.ConfigDict:
    """configs/default.py data pointed at the test data set, read in this process."""
    data = default.get_config().data
    data.data_dir = str(env["data_dir"])
    data.num_workers = 0
    return data


def pipeline_arrays(data_config, spec: str, image_size) -> dict[str, np.ndarray]:
    data = ml_collections.ConfigDict(data_config.to_dict())
    data.image_size = tuple(image_size)
    batch, ids = next(iter(pipeline.make_eval_loader(data, spec, 64, with_ids=True)))
    keep = batch["valid"]
    out = {k: np.asarray(batch[k])[keep] for k in ("rgb", "depth", "depth_gt", "mask")}
    out["id"] = [str(i.decode() if isinstance(i, bytes) else i) for i in np.asarray(ids)[keep]]
    return out


def assert_metrics_close(got: dict, want: dict, rtol=2e-6, atol=1e-6):
    assert set(got) == set(metrics.METRIC_NAMES)
    for name in metrics.METRIC_NAMES:
        np.testing.assert_allclose(got[name], float(want[name]), rtol=rtol, atol=atol,
                                   err_msg=name)


def test_tiny_checkpoint_end_to_end(env, tiny_ckpt, tiny_run):
    proc, out = tiny_run
    # Prepared on first use, with the config's generator settings.
    assert (env["data_dir"] / "synthetic_transparent" / "resized").is_dir()
    assert f"{SPLIT} (4 images)" in proc.stdout
    # the paper's rows, then the whole frame's
    assert proc.stdout.count("inpainted raw depth") == 2
    assert proc.stdout.count("predict's output") == 2

    content = json.loads((out / "results.json").read_text())
    meta, results = content["meta"], content["results"]
    assert meta["checkpoint"] == str(tiny_ckpt) and meta["step"] is None
    assert meta["protocol"] == "official" and meta["image_size"] == list(TINY_HW)
    assert list(results) == [SPLIT]
    assert set(results[SPLIT]) == set(evaluation.METHODS) | {"num_images", "whole_frame"}
    assert results[SPLIT]["num_images"] == 4

    # Independent truth: the pipeline at the checkpoint's image size, the model applied
    # directly, the metrics of the four images at once.
    arrays = pipeline_arrays(local_data_config(env), SPLIT, TINY_HW)
    assert arrays["depth"].shape == (4, *TINY_HW)  # the pipeline honours data.image_size
    model, variables, _ = checkpoints.load(tiny_ckpt)
    pred = jax.jit(lambda v, r, d: model.apply(v, r, d, train=False))(
        variables, arrays["rgb"], arrays["depth"])
    gt, mask = arrays["depth_gt"], arrays["mask"]
    assert_metrics_close(results[SPLIT]["model"], metrics.compute_metrics(pred, gt, mask),
                         rtol=1e-5)
    assert_metrics_close(results[SPLIT]["raw_depth"],
                         metrics.compute_metrics(arrays["depth"], gt, mask))
    assert_metrics_close(results[SPLIT]["inpainted_raw_depth"], metrics.compute_metrics(
        cv2_inpainted(arrays["depth"], mask), gt, mask))
    # predict's output (the raw depth where valid, at most 2 % behind and 15 % in front of the
    # model's), and every method again over every pixel of valid ground truth.
    raw, pred_np = arrays["depth"], np.asarray(pred)
    agreeing = np.where((raw > 0) & (raw <= 1.02 * pred_np) & (raw >= 0.85 * pred_np), raw,
                        pred_np)
    assert_metrics_close(results[SPLIT]["predict"], metrics.compute_metrics(agreeing, gt, mask),
                         rtol=1e-5)
    everywhere = np.ones_like(mask)
    for method, output in (("model", pred_np), ("predict", agreeing), ("raw_depth", raw),
                           ("inpainted_raw_depth", cv2_inpainted(raw, mask))):
        assert_metrics_close(results[SPLIT]["whole_frame"][method],
                             metrics.compute_metrics(output, gt, everywhere), rtol=1e-5)

    # Per-image file: one row per test frame, the official grid's values by hand, averaging to
    # results.json's.
    rows = per_image.read_csv(out / "per_image_synthetic_transparent_test.csv")
    assert rows["id"] == arrays["id"] and list(rows["index"]) == [0, 1, 2, 3]
    by_image = jax.jit(metrics.per_image_metrics)(pred, gt, mask)
    np.testing.assert_allclose(rows["model_rmse"], np.asarray(by_image["rmse"]), rtol=1e-5,
                               atol=1e-7)
    h, w = TINY_HW
    grid = np.ix_(np.arange(4), (np.arange(144) * h) // 144, (np.arange(256) * w) // 256)
    np.testing.assert_array_equal(rows["masked_pixels"],
                                  (mask[grid] & (gt[grid] >= 0.01)).sum(axis=(1, 2)))
    for method in evaluation.METHODS:
        for name in metrics.METRIC_NAMES:
            column = rows[per_image.column_name(method, name)]
            assert abs(column.mean() - results[SPLIT][method][name]) < 1e-6, (method, name)
            column = rows[per_image.column_name(f"{method}_whole_frame", name)]
            assert abs(column.mean() - results[SPLIT]["whole_frame"][method][name]) < 1e-6

    # Pictures: the first two frames, and the two of highest RMSE (hand-sorted truth), named
    # with their ids and RMSE.
    rmse = np.asarray(by_image["rmse"], np.float64)
    worst = sorted(range(4), key=lambda i: -rmse[i])[:2]
    folder = out / "pictures" / "synthetic_transparent_test"
    stems = [set_outputs.file_stem(i) for i in arrays["id"]]
    want = [f"first_{k:03d}_{stems[k]}_rmse{rows['model_rmse'][k]:.4f}.png" for k in (0, 1)]
    want += [f"worst_{r:02d}_{stems[i]}_rmse{rows['model_rmse'][i]:.4f}.png"
             for r, i in enumerate(worst, start=1)]
    assert sorted(p.name for p in folder.iterdir()) == sorted(want)
    for p in folder.iterdir():
        assert cv2.imread(str(p)).shape == (visualize.TITLE_HEIGHT + TINY_HW[0],
                                            5 * TINY_HW[1] + 16, 3)
    page = check_page(out / "report.html")
    text = " ".join(page.text)
    assert all(arrays["id"][i] in text for i in worst)
    assert f"report: {out / 'report.html'}" in proc.stdout
    # Progress in a log (stderr is a pipe here): a line per 10 %, here the generation's scenes.
    assert "generate scenes: 100% 10/10 scene" in proc.stderr


def test_converted_official_checkpoint_end_to_end(env, tiny_run, official_ckpt):
    split = "synthetic_transparent:test[:2]"  # two images through the full model at 240x320
    proc = run_cli("--ckpt", official_ckpt, "--config", env["config"], "--split", split,
                   "--batch_size", 2, "--num_pictures", 1, "--num_worst", 0, "--protocol",
                   "full", "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{split} (2 images)" in proc.stdout
    assert "%" not in proc.stderr  # --quiet: no progress lines
    out = official_ckpt.with_name("official_eval")  # the default: beside the checkpoint
    content = json.loads((out / "results.json").read_text())
    meta, results = content["meta"], content["results"]
    assert meta["image_size"] == [240, 320] and list(results) == [split]
    assert meta["protocol"] == "full"
    model = results[split]["model"]
    assert all(np.isfinite(v) for v in model.values()) and model["rmse"] > 0
    arrays = pipeline_arrays(local_data_config(env), split, (240, 320))
    assert_metrics_close(results[split]["raw_depth"], metrics.compute_metrics(
        arrays["depth"], arrays["depth_gt"], arrays["mask"], protocol="full"))
    (picture,) = (out / "pictures").rglob("*.png")
    assert cv2.imread(str(picture)).shape == (visualize.TITLE_HEIGHT + 240, 5 * 320 + 16, 3)


# ------------------------------------------------------------------------------- wrong use


def test_flag_errors_are_one_line(env):
    assert "--ckpt is required" in one_error_line(run_cli())
    assert "--protocol=foo" in one_error_line(run_cli("--ckpt", "x", "--protocol", "foo"))
    line = one_error_line(run_cli("--ckpt", "x", "--config", env["root"] / "missing.py"))
    assert "Failed loading config file" in line and "missing.py" in line


def test_missing_and_foreign_checkpoints(env):
    assert "does not exist" in one_error_line(run_cli("--ckpt", env["root"] / "nothing"))
    foreign = env["root"] / "foreign"
    (foreign / "model").mkdir(parents=True)
    (foreign / "notes.txt").write_text("not a checkpoint")
    assert "is not a tdcnet_jax checkpoint" in one_error_line(run_cli("--ckpt", foreign))


def test_converted_checkpoint_needs_split_or_config(official_ckpt):
    line = one_error_line(run_cli("--ckpt", official_ckpt))
    assert "names no test sets" in line and "--split" in line


def test_dataset_not_prepared_names_where_to_download(env, tiny_ckpt):
    line = one_error_line(run_cli("--ckpt", tiny_ckpt, "--config", env["config"],
                                  "--split", "transcg:test"))
    assert "transcg/resized is not prepared" in line and "https://graspnet.net/transcg" in line


def test_bad_split_names(env, tiny_ckpt, tiny_run):
    line = one_error_line(run_cli("--ckpt", tiny_ckpt, "--config", env["config"],
                                  "--split", "synthetic_transparent:val"))
    assert "has splits ['test', 'train']" in line
    data = local_data_config(env)
    for split, message in (("synthetic_transparent", "expected 'name:split'"),
                           ("nope:test", "unknown dataset 'nope'"), (" , ", "no test set")):
        with pytest.raises(evaluation.EvaluationError, match=message):
            evaluation.evaluate_checkpoint(tiny_ckpt, data, splits=split)


def test_synthetic_settings_default_to_the_checkpoints(env, tiny_ckpt, tiny_run):
    data = local_data_config(env)  # the 10 scenes of tiny_run are there
    # The tiny checkpoint's config has no data.synthetic: the defaults (300 scenes) are refused.
    with pytest.raises(evaluation.EvaluationError, match="generated with"):
        evaluation.evaluate_checkpoint(tiny_ckpt, data, out_dir=env["root"] / "refused")
    config = checkpoints.load_config(tiny_ckpt)
    config["data"]["synthetic"] = {"num_scenes": 10, "seed": 0, "sensors": "D435,L515"}
    _, variables, _ = checkpoints.load(tiny_ckpt)
    path = checkpoints.save_model(env["root"] / "tiny_synthetic", variables, config)
    done = evaluation.evaluate_checkpoint(path, data, num_pictures=0, num_worst=0)
    assert set(done.results) == {SPLIT} and done.results[SPLIT]["model"]["rmse"] > 0


def test_checkpoint_config_without_data_fields(env, tiny_ckpt):
    bare = checkpoints.load_config(tiny_ckpt)
    bare["data"] = {"eval": SPLIT}
    model, variables, _ = checkpoints.load(tiny_ckpt)
    path = checkpoints.save_model(env["root"] / "bare", variables, bare)
    with pytest.raises(evaluation.EvaluationError, match="no data.image_size"):
        evaluation.evaluate_checkpoint(path, local_data_config(env))
