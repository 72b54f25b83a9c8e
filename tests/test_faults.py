"""Faults a user meets: damaged checkpoints, bad downloads, mismatched frames, config mistakes,
orphaned workers. (tests/fault_corpus.py runs the wider corpus through the five commands.)"""

from __future__ import annotations

import asyncio
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import xla_flags
from helpers import LAYOUT_H as H
from helpers import LAYOUT_W as W
from helpers import (
    FakeState,
    assert_same_tree,
    damage,
    fake_state,
    layout_mask,
    layout_rgb,
    tiny_train_args,
    write_bad_downloads,
    write_transcg,
)

from tdcnet_jax import checkpoints
from tdcnet_jax.commands import convert as convert_command
from tdcnet_jax.commands import prepare as prepare_command
from tdcnet_jax.configs import validation
from tdcnet_jax.data import files, layouts, prepare
from tdcnet_jax.data.cleargrasp import ClearGrasp

REPO = pathlib.Path(__file__).resolve().parents[1]
DAMAGES = ("weights_cut_short", "item_folder_deleted", "step_folder_emptied",
           "metadata_cut_short")


# ------------------------------------------------------------------ training checkpoints


def _save_steps(directory: pathlib.Path) -> dict[int, FakeState]:
    states = {2: fake_state(2), 4: fake_state(4)}
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        for step, state in states.items():
            ckpt.save(step, state, {"model": {}}, {"next_batch": step}, {"epochs_done": step})
    return states


@pytest.mark.parametrize("kind", DAMAGES)
def test_damaged_newest_step_is_set_aside_and_the_previous_one_restored(tmp_path, kind,
                                                                        capsys):
    directory = tmp_path / "checkpoints"
    states = _save_steps(directory)
    damage(directory / "4", kind)
    capsys.readouterr()
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert ckpt.latest_step() == 2 and ckpt.all_steps() == [2]
        restored, data_state, host = ckpt.restore(2, fake_state(99))
    assert_same_tree(restored, states[2])  # exactly what the run saved at step 2
    assert data_state == {"next_batch": 2} and host == {"epochs_done": 2}
    assert len(lines) == 1, lines
    assert str(directory / "4") in lines[0] and "resuming from step 2" in lines[0]
    expected = {"weights_cut_short": "is cut short", "item_folder_deleted": "'train/' is missing",
                "step_folder_emptied": "the folder is empty",
                "metadata_cut_short": "model/_METADATA is cut short"}[kind]
    assert expected in lines[0]
    assert (directory / "4.damaged").is_dir()  # set aside, not deleted
    if kind != "step_folder_emptied":
        assert (directory / "4.damaged" / "model").is_dir()


def test_resume_with_another_model_names_the_fields_that_differ(tmp_path):
    directory = tmp_path / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        ckpt.save(2, fake_state(2),
                  {"model": {"embed_dim": 8, "branches": {"swin": {"depths": [1]}}}}, {}, {})
    wider = fake_state(3).replace(params={"conv": {"kernel": jnp.zeros((3, 3, 4, 16)),
                                               "bias": jnp.zeros((16,))}})
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        with pytest.raises(checkpoints.CheckpointError) as e:
            ckpt.restore(2, wider, {"model": {"embed_dim": 16,
                                              "branches": {"swin": {"depths": [1]}}}})
    assert str(directory / "2") in str(e.value)
    assert "(model.embed_dim: 8 saved, 16 now)" in str(e.value)
    assert (directory / "2").is_dir()  # a config mistake is not damage: nothing set aside


def test_a_save_cut_off_before_its_rename_is_invisible(tmp_path, monkeypatch):
    from orbax.checkpoint._src.path import atomicity, atomicity_defaults

    directory = tmp_path / "checkpoints"
    assert atomicity_defaults.get_default_temporary_path_class(directory) is \
        atomicity.AtomicRenameTemporaryPath
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        ckpt.save(2, fake_state(2), {"model": {}}, {}, {})

    async def killed(self):  # every item written, the final rename never happens
        raise KeyboardInterrupt("killed during the save")

    monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", killed)
    ckpt = checkpoints.TrainCheckpointManager(directory)
    with pytest.raises(BaseException, match="killed during the save"):
        ckpt.save(4, fake_state(4), {"model": {}}, {}, {})
    monkeypatch.undo()
    assert any(".orbax-checkpoint-tmp" in p.name for p in directory.iterdir())
    with checkpoints.TrainCheckpointManager(directory) as again:
        assert again.all_steps() == [2] and again.set_aside == []
        restored, _, _ = again.restore(2, fake_state(0))
        again.save(4, fake_state(4), {"model": {}}, {}, {})  # orbax's cleanup is done by then
    assert_same_tree(restored, fake_state(2))
    assert sorted(p.name for p in directory.iterdir()) == ["2", "4"]  # the leftover is gone


def test_resolve_skips_a_damaged_newest_step_and_refuses_a_damaged_single_checkpoint(
        tmp_path, capsys):
    directory = tmp_path / "run" / "checkpoints"
    _save_steps(directory)
    damage(directory / "4", "metadata_cut_short")
    capsys.readouterr()
    assert checkpoints.resolve(tmp_path / "run") == directory / "2"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(directory / "4") in err[0] and "using step 2" in err[0]
    with pytest.raises(checkpoints.CheckpointError, match=r"step folder .*4 is damaged"):
        checkpoints.resolve(tmp_path / "run", step=4)

    single = tmp_path / "single"
    shutil.copytree(directory / "2", single)
    damage(single, "weights_cut_short")
    with pytest.raises(checkpoints.CheckpointError) as e:
        checkpoints.resolve(single)
    assert str(single) in str(e.value) and "is cut short" in str(e.value)
    assert "\n" not in str(e.value)


def test_abandoned_read_callbacks_stay_off_stderr(capsys):
    checkpoints.quiet_abandoned_reads()
    loop = asyncio.new_event_loop()
    loop.close()
    try:
        loop.call_soon_threadsafe(print)
    except RuntimeError:
        exc_type, exc, tb = sys.exc_info()
    # What tensorstore's callback thread prints: a traceback of asyncio's frames alone.
    sys.excepthook(exc_type, exc, tb.tb_next)
    assert "Event loop is closed" not in capsys.readouterr().err
    try:
        raise RuntimeError("Event loop is closed")
    except RuntimeError:
        sys.excepthook(*sys.exc_info())  # raised by user code: still shown
    assert "Event loop is closed" in capsys.readouterr().err


# ------------------------------------------------------------------------ convert inputs


def test_convert_refuses_each_bad_file_in_one_line_and_writes_nothing(tmp_path, torch_module,
                                                                      capsys):
    cases = write_bad_downloads(tmp_path, torch_module)
    for name, expected in cases.items():
        out = tmp_path / f"out_{name}"
        capsys.readouterr()
        assert convert_command.main(["--torch", str(tmp_path / name), "--out", str(out)]) == 2, name
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("error: "), (name, err)
        assert str(tmp_path / name) in err[0] and expected in err[0], (name, err)
        if name not in ("objects.npz", "wrong.npz", "pickled.tar"):
            assert "interrupted" in err[0], (name, err)
        assert not out.exists(), name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out_")]


def test_convert_checks_its_output_before_reading(tmp_path, capsys):
    source = tmp_path / "missing_but_never_read.npz"
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    occupied = tmp_path / "occupied"
    (occupied / "model").mkdir(parents=True)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    cases = {str(a_file): "is a file", str(occupied): "use --force",
             str(tmp_path): "is (or holds) the input"}
    if os.geteuid() != 0:  # root writes anywhere
        cases[str(locked / "out")] = "cannot write in"
    for out, expected in cases.items():
        capsys.readouterr()
        assert convert_command.main(["--torch", str(source), "--out", out]) == 2
        err = capsys.readouterr().err
        assert expected in err and "does not exist" not in err, (out, err)
    assert (occupied / "model").is_dir()  # an occupied --out is left as it was


# ------------------------------------------------------------------------------- builders


def test_transcg_frame_with_depth_of_another_size_is_refused_by_name(tmp_path):
    src = tmp_path / "src"
    write_transcg(src)
    small = src / "scene1" / "3" / "depth1.png"
    layouts._png(small, np.full((H // 2, W // 2), 800, np.uint16))
    with pytest.raises(files.CorruptFileError) as e:
        prepare.prepare("transcg", manual_dir=src, data_dir=tmp_path / "out")
    message = str(e.value)
    assert str(small) in message and str(src / "scene1" / "3" / "rgb1.png") in message
    assert f"{W // 2}x{H // 2}" in message and f"{W}x{H}" in message


@pytest.mark.parametrize("kind", ["synthetic", "real"])
def test_cleargrasp_frame_with_files_of_different_sizes_is_refused(tmp_path, kind):
    from tdcnet_jax.data.cleargrasp import Frame

    builder = ClearGrasp(config="native", data_dir=str(tmp_path / "tfds"))
    if kind == "synthetic":
        folder = tmp_path / "scene"
        layouts.write_cleargrasp_synthetic_frame(
            folder, 0, rgb=layout_rgb(0), mask=layout_mask(2, 3),
            depth_gt=np.full((H * 2, W * 2), 0.6, np.float32))
        frame = Frame("synthetic", "scene", "000000000", "scene", "synthetic")
        wrong = folder / "depth-imgs-rectified" / "000000000-depth-rectified.exr"
    else:
        folder = tmp_path / "d435"
        layouts.write_cleargrasp_real_frame(
            folder, 0, rgb=layout_rgb(0), mask=layout_mask(4, 4),
            depth=np.full((H, W), 0.7, np.float32), depth_gt=np.full((H, W * 2), 0.75,
                                                                      np.float32))
        layouts.write_cleargrasp_camera_yaml(folder, 10.0, 10.0, 8.0, 6.0)
        frame = Frame("real", "d435", "000000000", "real-val", "d435")
        wrong = folder / "000000000-opaque-depth-img.exr"
    with pytest.raises(files.CorruptFileError, match="must have one size") as e:
        builder.load_example(tmp_path, frame)
    assert str(wrong) in str(e.value)


# ---------------------------------------------------------------------------- config checks


@pytest.mark.parametrize("field, value, expected", [
    ("batch_size", 0, "--config.batch_size=0: expected an integer >= 1"),
    ("data.image_size", (8, 8), "--config.data.image_size=8,8: expected 2 integers >= 16"),
    ("num_epochs", 0, "--config.num_epochs=0: expected an integer >= 1"),
    ("data.val_fraction", 1.0, "--config.data.val_fraction=1.0: expected a finite number >= 0"),
    ("optim.lr", float("nan"), "--config.optim.lr=nan: expected a finite number > 0"),
    ("data.depth_max", 0.0, "--config.data.depth_max=0.0: expected a finite number > 0"),
    ("model.branches.swin.num_heads", (1, 1),
     "--config.model.branches.swin.num_heads=1,1: expected one head count per"),
])
def test_config_values_out_of_range_are_named(field, value, expected):
    from tdcnet_jax.configs import synthetic

    config = synthetic.get_config()
    validation.validate(config)  # the shipped config passes
    *parents, leaf = field.split(".")
    node = config
    for name in parents:
        node = node[name]
    node[leaf] = value
    with pytest.raises(validation.ConfigError) as e:
        validation.validate(config)
    assert str(e.value).startswith(expected), str(e.value)


# ------------------------------------------------------------------ train.py end to end

@pytest.fixture(scope="module")
def train_env(synthetic_tfds):
    """test_train.py's tiny run (the same programs: one compilation serves both files)."""
    environ = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1))
    environ.pop("TDCNET_DEBUG", None)
    return environ, tiny_train_args(synthetic_tfds)


def _train(train_env, workdir, *extra, popen=False):
    environ, args = train_env
    cmd = [sys.executable, str(REPO / "train.py"), *args, "--workdir", str(workdir), *extra]
    if popen:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=environ, cwd=REPO)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=environ,
                          cwd=REPO)


def _clean_exit(proc) -> None:
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resource_tracker" not in proc.stderr and "leaked" not in proc.stderr
    assert "Event loop is closed" not in proc.stderr and "Traceback" not in proc.stderr


def _flat(variables) -> dict:
    return {jax.tree_util.keystr(k): np.asarray(v)
            for k, v in jax.tree_util.tree_leaves_with_path(variables)}


@pytest.mark.slow
def test_train_resumes_past_a_damaged_step_to_the_same_parameters(train_env, tmp_path):
    workdir = tmp_path / "run"
    first = _train(train_env, workdir, "--max_steps=4", "--config.data.num_workers=1")
    _clean_exit(first)
    _, undamaged, _ = checkpoints.load(workdir, 4)
    damage(workdir / "checkpoints" / "4", "weights_cut_short")

    # evaluate.py and predict load through resolve: the newest good step, said on stderr.
    directory = checkpoints.resolve(workdir)
    assert directory == workdir / "checkpoints" / "2"

    # (The batches do not depend on the number of workers.)
    again = _train(train_env, workdir, "--max_steps=4", "--config.data.num_workers=0")
    _clean_exit(again)
    warning = [line for line in again.stderr.splitlines() if "is damaged" in line]
    assert len(warning) == 1 and "set aside as 4.damaged" in warning[0], again.stderr[-2000:]
    assert "resumed from step 2" in again.stdout
    assert (workdir / "checkpoints" / "4.damaged").is_dir()
    _, redone, _ = checkpoints.load(workdir, 4)
    a, b = _flat(undamaged), _flat(redone)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(b[key], a[key], err_msg=key)


def _children(pid: int) -> list[int]:
    out = []
    for entry in pathlib.Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out += [int(entry.name), *_children(int(entry.name))]
    return out


def _running(pid: int) -> bool:
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended (only its exit status waits for a reaper)


@pytest.mark.slow
@pytest.mark.skipif(not pathlib.Path("/proc/self/stat").exists(), reason="needs /proc")
def test_kill_9_of_training_leaves_no_worker_running(train_env, tmp_path):
    workdir = tmp_path / "killed"
    proc = _train(train_env, workdir, "--config.data.num_workers=2", popen=True)
    children = []
    try:
        deadline = time.time() + 600
        metrics = workdir / "metrics.jsonl"
        while not (metrics.is_file() and metrics.read_text().strip()):  # workers delivered
            assert proc.poll() is None and time.time() < deadline, proc.communicate()
            time.sleep(0.1)
        children = _children(proc.pid)
        assert len(children) >= 2, children  # the grain workers (and resource tracker)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
        # The workers poll for their parent every PARENT_POLL_S; on a loaded machine a poll and
        # the exit it starts can wait for a core, so the bound is a minute, not the poll time.
        killed_at = time.time()
        while any(_running(c) for c in children) and time.time() - killed_at < 60:
            time.sleep(0.1)
        assert not [c for c in children if _running(c)], "processes outlived the kill"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=60)
        for c in children:
            if _running(c):
                os.kill(c, signal.SIGKILL)



# ----------------------------------------------------------- the commands' one error path

DATA_CONFIG = {"image_size": [32, 48], "depth_min": 0.0, "depth_max": 10.0}


def _one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-3000:]
    return lines[0]


@pytest.mark.parametrize("override, expected", [
    ("--config.batchsize=4", '--config.batchsize: no such config field. Did you mean '
                             '"batch_size" instead of "batchsize"?'),
    ("--config.batch_size=0", "--config.batch_size=0: expected an integer >= 1"),
])
def test_train_refuses_config_mistakes_in_one_line_before_any_work(train_env, tmp_path,
                                                                   override, expected):
    workdir = tmp_path / "never"
    line = _one_error_line(_train(train_env, workdir, override))
    assert line == f"error: {expected}"
    assert not workdir.exists()


def test_train_refuses_a_model_flag_that_the_init_from_weights_do_not_fit(train_env, tmp_path,
                                                                          tiny_checkpoint):
    workdir = tmp_path / "never"
    line = _one_error_line(_train(train_env, workdir, f"--config.init_from={tiny_checkpoint}",
                                  "--config.model.embed_dim=16"))
    assert line == (f"error: init_from {tiny_checkpoint}: model.embed_dim is 8 in its config, 16 "
                    f"on the command line; drop --config.model.embed_dim to fine-tune its "
                    f"architecture, or set --config.init_from_strict=False to take only the "
                    f"tensors that fit")
    assert not workdir.exists()
    line = _one_error_line(_train(train_env, workdir,
                                  f"--config.init_from={tmp_path / 'no_such_run'}"))
    assert str(tmp_path / "no_such_run") in line
    assert not workdir.exists()


def test_train_refuses_a_workdir_that_is_a_file(train_env, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    line = _one_error_line(_train(train_env, a_file))
    assert f"--workdir: {a_file} is a file" in line


def _fake_checkpoint(tmp_path) -> pathlib.Path:
    directory = tmp_path / "run" / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory) as ckpt:
        ckpt.save(2, fake_state(2), {"model": {"no_such_attribute": 1}, "data": DATA_CONFIG},
                  {}, {})
    return directory / "2"


def test_evaluate_checks_its_output_before_loading_the_model(tmp_path):
    from tdcnet_jax import evaluation

    checkpoint = _fake_checkpoint(tmp_path)
    occupied = tmp_path / "eval"
    occupied.mkdir()
    (occupied / "results.json").write_text("{}")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out, expected in ((occupied, "exists already; give --force"),
                          (checkpoint / "eval", "is inside the checkpoint"),
                          (a_file, "is a file"), (a_file / "eval", "cannot be made")):
        with pytest.raises(evaluation.EvaluationError, match=expected):
            evaluation.evaluate_checkpoint(checkpoint, None, splits="synthetic_transparent:test",
                                           out_dir=out)
    assert (occupied / "results.json").read_text() == "{}"
    # With force the check passes and the work goes on (to this fake model, which is refused).
    with pytest.raises(checkpoints.CheckpointError, match="does not build a TDCNet"):
        evaluation.evaluate_checkpoint(checkpoint, None, splits="synthetic_transparent:test",
                                       out_dir=occupied, force=True)


def test_predict_checks_its_output_folder_before_running_the_model(tmp_path, capsys):
    from tdcnet_jax.commands import predict as predict_cli

    checkpoint = _fake_checkpoint(tmp_path)
    rgb, depth = tmp_path / "rgb.png", tmp_path / "depth.png"
    layouts.write_rgb(rgb, layout_rgb(0))
    layouts._png(depth, np.full((H, W), 800, np.uint16))
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    # The fake checkpoint's model cannot be built: each refusal comes before the model.
    for out, expected in ((a_file / "out.png", str(a_file)),
                          (rgb, "would overwrite an input file")):
        capsys.readouterr()
        status = predict_cli.main(["--ckpt", str(checkpoint), "--rgb", str(rgb), "--depth",
                                   str(depth), "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert status == 2 and len(err) == 1 and expected in err[0], err


def test_prepare_refuses_other_synthetic_settings_in_one_line(synthetic_tfds, tmp_path, capsys):
    before = sorted(p.name for p in (synthetic_tfds / "synthetic_transparent").rglob("*"))
    for argv, expected in (
            (["--data_dir", str(synthetic_tfds), "--num_scenes", "5"], "use another data_dir"),
            (["--data_dir", str(tmp_path / "zero"), "--num_scenes", "0"],
             "--num_scenes 0: expected an integer >= 1")):
        capsys.readouterr()
        assert prepare_command.main(["--dataset", "synthetic", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and expected in err[0], err
    assert sorted(p.name for p in (synthetic_tfds / "synthetic_transparent").rglob("*")) == before
    assert not (tmp_path / "zero" / "synthetic_transparent").exists()
