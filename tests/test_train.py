"""train.py end to end on a tiny config: resume after SIGKILL, SIGTERM, two processes, wrong use.

Every run is a subprocess (as a user runs it); they share one persistent compilation cache, so
only the first run of each program pays for XLA compilation.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import struct
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from conftest import xla_flags
from flax import traverse_util
from helpers import check_page, tiny_train_args

from tdcnet_jax import checkpoints
from tdcnet_jax.evaluation import per_image

pytestmark = pytest.mark.slow  # train.py end to end, as a user runs it

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory, synthetic_tfds):
    root = tmp_path_factory.mktemp("train")
    # JAX_COMPILATION_CACHE_DIR (set by conftest) is shared with the subprocesses.
    environ = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=xla_flags(1))
    environ.pop("TDCNET_DEBUG", None)
    return {"root": root, "env": environ,
            "args": tiny_train_args(synthetic_tfds)}


def _cmd(env, workdir, *extra):
    return [sys.executable, str(REPO / "train.py"), *env["args"], "--workdir", str(workdir),
            *extra]


def _run(env, workdir, *extra, timeout=900, environ=None):
    return subprocess.run(_cmd(env, workdir, *extra), capture_output=True, text=True,
                          timeout=timeout, env=environ or env["env"], cwd=REPO)


def _params(workdir, step=None):
    _, variables, _ = checkpoints.load(workdir, step)
    return traverse_util.flatten_dict(variables)


def _losses(workdir) -> dict[int, float]:
    """Train loss per step from metrics.jsonl (the last line written for each step)."""
    out = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if "train/loss" in record:
            out[record["step"]] = record["train/loss"]
    return out


def _wait_for_checkpoint(workdir, proc, timeout=900) -> int:
    deadline = time.time() + timeout
    ckpts = workdir / "checkpoints"
    while time.time() < deadline:
        steps = [int(p.name) for p in ckpts.glob("*") if p.name.isdigit()] if ckpts.is_dir() \
            else []
        if steps:
            return max(steps)
        if proc.poll() is not None:
            raise AssertionError(f"train.py ended before a checkpoint: {proc.communicate()}")
        time.sleep(0.02)
    raise AssertionError("no checkpoint appeared")


@pytest.fixture(scope="module")
def uninterrupted(env):
    workdir = env["root"] / "uninterrupted"
    proc = _run(env, workdir)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return workdir


def test_uninterrupted_run_writes_results_and_logs(uninterrupted):
    results = json.loads((uninterrupted / "results.json").read_text())
    assert list(results["results"]) == ["synthetic_transparent:test"]
    split = results["results"]["synthetic_transparent:test"]
    names = {"mse", "rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25"}
    methods = ("model", "predict", "raw_depth", "inpainted_raw_depth")
    for method in methods:  # the paper's masked metrics, and over the whole frame
        assert set(split[method]) == names and set(split["whole_frame"][method]) == names
    meta = results["meta"]
    assert meta["selected_by"].startswith("validation slice of synthetic_transparent:train")
    best = meta["step"]
    assert (uninterrupted / "checkpoints" / str(best)).is_dir()
    assert list((uninterrupted / "tensorboard").glob("events.out.tfevents.*"))
    assert list((uninterrupted / "pictures").rglob("*.png"))
    epochs = [json.loads(l) for l in (uninterrupted / "metrics.jsonl").read_text().splitlines()
              if "epoch/epoch" in l]
    assert [e["epoch/epoch"] for e in epochs] == [0, 1, 2, 3, 4]
    assert all("epoch/val_rmse" in e for e in epochs)
    # configs/synthetic.py trains the rest of the frame too (loss.outside_weight = 1)
    steps_logged = [json.loads(l) for l in (uninterrupted / "metrics.jsonl").read_text()
                    .splitlines() if "train/loss" in l]
    assert steps_logged and all(e["train/outside_depth_loss"] > 0 for e in steps_logged)
    # The best checkpoint is the one with the lowest validation RMSE.
    by_step = {e["step"]: e["epoch/val_rmse"] for e in epochs}
    assert by_step[best] == min(by_step.values())


def tensorboard_images(folder: pathlib.Path) -> list[tuple[int, str, np.ndarray]]:
    """(step, tag, RGB picture) of every image summary in the event files under ``folder``,
    read record by record (TFRecord framing: length, crc, Event proto, crc)."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, pos = path.read_bytes(), 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for value in event.summary.value:
                if value.HasField("image"):
                    png = np.frombuffer(value.image.encoded_image_string, np.uint8)
                    out.append((event.step, value.tag, cv2.imdecode(png, cv2.IMREAD_COLOR)))
    return out


def test_tensorboard_previews_every_epoch_and_the_final_report(uninterrupted):
    epochs = [json.loads(l) for l in (uninterrupted / "metrics.jsonl").read_text().splitlines()
              if "epoch/epoch" in l]
    images = tensorboard_images(uninterrupted / "tensorboard")
    assert [(step, tag) for step, tag, _ in images] == [(e["step"], "val/preview")
                                                        for e in epochs]
    for _, _, picture in images:  # 4 panels of 32 x 48 with 4-pixel gaps; frames stacked
        assert picture.shape[1] == 4 * 48 + 3 * 4 and picture.shape[0] > 32

    results = json.loads((uninterrupted / "results.json").read_text())
    split = results["results"]["synthetic_transparent:test"]
    rows = per_image.read_csv(uninterrupted / "per_image_synthetic_transparent_test.csv")
    assert len(rows["id"]) == split["num_images"]
    for method in ("model", "raw_depth", "inpainted_raw_depth"):
        for name, value in split[method].items():
            assert abs(rows[per_image.column_name(method, name)].mean() - value) < 1e-6
    check_page(uninterrupted / "report.html")
    worst = sorted((uninterrupted / "pictures").rglob("worst_*.png"))
    assert len(worst) == min(4, split["num_images"])


def test_sigkill_then_same_command_resumes_to_the_same_parameters(env, uninterrupted):
    workdir = env["root"] / "killed"
    proc = subprocess.Popen(_cmd(env, workdir), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env["env"], cwd=REPO)
    step = _wait_for_checkpoint(workdir, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    total = len([s for s in _losses(uninterrupted)])
    assert step < total

    resumed = _run(env, workdir)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    line = next(l for l in resumed.stdout.splitlines() if l.startswith("resumed from step"))
    resumed_from = int(line.split()[-1])
    assert step <= resumed_from < total
    # The resumed run saw the same batches: identical losses at every step, then parameters.
    ours, ref = _losses(workdir), _losses(uninterrupted)
    assert sorted(ours) == sorted(ref)
    for s in ref:
        assert ours[s] == pytest.approx(ref[s], rel=1e-6, abs=1e-9), s
    final = max(int(p.name) for p in (uninterrupted / "checkpoints").iterdir()
                if p.name.isdigit())
    a, b = _params(uninterrupted, final), _params(workdir, final)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_allclose(np.asarray(b[key]), np.asarray(a[key]), rtol=1e-6,
                                   atol=1e-7, err_msg=str(key))
    assert json.loads((workdir / "results.json").read_text())["meta"]["step"] == \
        json.loads((uninterrupted / "results.json").read_text())["meta"]["step"]


def test_sigterm_saves_the_step_it_stopped_at(env):
    workdir = env["root"] / "terminated"
    proc = subprocess.Popen(_cmd(env, workdir), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env["env"], cwd=REPO)
    _wait_for_checkpoint(workdir, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    line = next(l for l in (out + err).splitlines() if "SIGTERM: saved a checkpoint at step" in l)
    stopped = int(line.split("step ")[1].split(";")[0])
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == stopped
    assert not (workdir / "results.json").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_train_like_one_with_the_same_global_batch(env):
    # Pure depth loss: at initialization the prediction is nearly flat, and its surface normals
    # (the smooth loss) turn float32 reduction-order differences into different gradients.
    args = ("--max_steps=3", "--config.loss.alpha=0.0")
    single = env["root"] / "single"
    proc = _run(env, single, *args)
    assert proc.returncode == 0, proc.stderr[-3000:]

    multi = env["root"] / "multi"
    port = _free_port()
    procs = [subprocess.Popen(
        _cmd(env, multi, *args, f"--coordinator_address=127.0.0.1:{port}",
             "--num_processes=2", f"--process_id={i}"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env["env"], cwd=REPO)
        for i in range(2)]
    checksums = []
    for i, p in enumerate(procs):
        out, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
        line = next(l for l in out.splitlines() if l.startswith(f"process {i} of 2:"))
        checksums.append(line.split("parameter checksum ")[1])
    assert checksums[0] == checksums[1]  # both processes hold the same parameters
    a, b = _params(single, 3), _params(multi, 3)
    for key in a:
        # atol: the attention key bias has a mathematically zero gradient (softmax ignores a
        # constant per query); Adam scales its rounding noise up to moves of ~1e-5.
        np.testing.assert_allclose(np.asarray(b[key]), np.asarray(a[key]), rtol=1e-4,
                                   atol=5e-5, err_msg=str(key))


def _one_line_error(proc) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_wrong_use_ends_with_one_line(env, tmp_path):
    train = [sys.executable, str(REPO / "train.py")]
    run = {"capture_output": True, "text": True, "timeout": 300, "env": env["env"], "cwd": REPO}
    line = _one_line_error(subprocess.run(train + ["--workdir", str(tmp_path / "w")], **run))
    assert "--config is required" in line

    line = _one_line_error(subprocess.run(
        train + ["--config", str(REPO / "configs" / "transcg.py"), "--workdir",
                 str(tmp_path / "w"), f"--config.data.data_dir={tmp_path / 'empty_tfds'}"],
        **run))
    assert "transcg" in line and "https://graspnet.net/transcg" in line
    assert "--config.data.manual_dir.transcg" in line

    two_devices = dict(env["env"], XLA_FLAGS=xla_flags(2))
    line = _one_line_error(_run(env, tmp_path / "w2", "--config.batch_size=3",
                                environ=two_devices))
    assert "batch size 3 is not divisible by the 2 devices" in line

    line = _one_line_error(subprocess.run(
        train + ["--config", str(tmp_path / "missing.py"), "--workdir", str(tmp_path / "w")],
        **run))
    assert "missing.py" in line
