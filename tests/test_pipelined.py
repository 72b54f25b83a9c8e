"""The pipelined frame loop: overlap and bounds shown with events (no timing), errors re-raised
as they were with no thread left behind, and the predict command's folders and bags written
byte for byte as the one-at-a-time loop (depth 0) writes them."""

from __future__ import annotations

import json
import pathlib
import threading

import numpy as np
import pytest
from helpers import K_NATIVE, BagCompleter, synthetic_frame, write_bag, write_gray, write_rgb

from tdcnet_jax.commands import predict as predict_command
from tdcnet_jax.data import camera
from tdcnet_jax.predict import frame_files, ros_bags
from tdcnet_jax.predict.frames import InputError
from tdcnet_jax.predict.pipelined import atomic_path, pipelined

WAIT = 30.0  # seconds: only ever waited in full when the pipeline is wrong


class Stages:
    """Hand-made stages that log what they do (item numbers) and can be held on events."""

    def __init__(self):
        self.lock = threading.Lock()
        self.reads, self.computes, self.writes = [], [], []
        self.read_called = {k: threading.Event() for k in range(64)}
        self.compute_called = {k: threading.Event() for k in range(64)}
        self.write_called = {k: threading.Event() for k in range(64)}
        self.threads: dict[str, set] = {"read": set(), "compute": set(), "write": set()}

    def _log(self, stage, log, events, k):
        with self.lock:
            log.append(k)
            self.threads[stage].add(threading.get_ident())
        events[k].set()

    def read(self, k):
        self._log("read", self.reads, self.read_called, k)
        return ("read", k)

    def compute(self, value):
        assert value[0] == "read"
        self._log("compute", self.computes, self.compute_called, value[1])
        return ("computed", value[1])

    def write(self, value):
        assert value[0] == "computed"
        self._log("write", self.writes, self.write_called, value[1])


def test_reads_ahead_and_writes_behind_while_compute_runs():
    stages = Stages()
    seen = {}

    def compute(value):
        if value[1] == 1:  # the plain loop would wait here for ever: read(2), write(0) are later
            seen["read 2"] = stages.read_called[2].wait(WAIT)
            seen["write 0"] = stages.write_called[0].wait(WAIT)
        return stages.compute(value)

    pipelined(range(6), stages.read, compute, stages.write, depth=2)
    assert seen == {"read 2": True, "write 0": True}
    assert stages.reads == stages.computes == stages.writes == list(range(6))
    main = threading.get_ident()
    assert stages.threads["compute"] == {main}
    assert main not in stages.threads["read"] | stages.threads["write"]
    assert stages.threads["read"].isdisjoint(stages.threads["write"])


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_read_is_at_most_depth_items_ahead(depth):
    stages = Stages()
    ahead = []  # computes started when each read started: >= k - depth (k - depth + 1 taken)
    seen = {}

    def read(k):
        ahead.append(k - len(stages.computes))
        return stages.read(k)

    def compute(value):
        if value[1] == 0:
            seen["reached"] = stages.read_called[depth].wait(WAIT)  # depth items ahead ...
            # ... and no further while the model is held (can only pass wrongly, never fail so)
            seen["beyond"] = stages.read_called[depth + 1].wait(0.2)
        return stages.compute(value)

    pipelined(range(depth + 6), read, compute, stages.write, depth=depth)
    assert seen == {"reached": True, "beyond": False}
    assert max(ahead) <= depth
    assert stages.writes == list(range(depth + 6))


@pytest.mark.parametrize("depth", [1, 2])
def test_at_most_depth_results_wait_for_write(depth):
    stages = Stages()
    seen = {}

    def write(value):
        if value[1] == 0:  # held: compute fills the depth places behind it, then waits
            seen["reached"] = stages.compute_called[depth + 1].wait(WAIT)
            seen["beyond"] = stages.compute_called[depth + 2].wait(0.2)
        stages.write(value)

    pipelined(range(depth + 6), stages.read, stages.compute, write, depth=depth)
    assert seen == {"reached": True, "beyond": False}
    assert stages.writes == list(range(depth + 6))


class Boom(Exception):
    pass


@pytest.mark.parametrize("stage", ["items", "read", "compute", "write"])
def test_an_error_in_any_stage_is_raised_as_it_was_and_no_thread_is_left(stage):
    stages = Stages()
    error = Boom(stage)
    before = threading.active_count()

    def items():
        for k in range(20):
            if stage == "items" and k == 3:
                raise error
            yield k

    def failing(name, fn):
        def call(value):
            k = value if name == "read" else value[1]
            if stage == name and k == 3:
                raise error
            return fn(value)
        return call

    with pytest.raises(Boom) as raised:
        pipelined(items(), failing("read", stages.read), failing("compute", stages.compute),
                  failing("write", stages.write), depth=2)
    assert raised.value is error
    assert threading.active_count() == before  # joined, not left running
    # what came before the failing item is written, as the plain loop writes it; nothing after
    assert stages.writes == [0, 1, 2]
    # bounded: a failed write(3) is seen by the model at its next place (items 0..6 computed)
    # and by the reader depth 2 ahead of what the model took
    assert max(stages.computes) <= {"items": 2, "read": 2, "compute": 2, "write": 6}[stage]
    assert max(stages.reads) <= {"items": 2, "read": 2, "compute": 5, "write": 8}[stage]


def test_items_stopped_early_are_closed_on_the_reader_thread_before_the_call_ends():
    closed = []

    def items():
        try:
            yield from range(100)
        finally:
            closed.append(threading.get_ident())

    def compute(k):
        if k == 1:
            raise Boom("model")
        return k

    with pytest.raises(Boom):
        pipelined(items(), lambda k: k, compute, lambda r: None, depth=2)
    assert len(closed) == 1 and closed[0] != threading.get_ident()


def test_a_failed_write_stops_the_reader_and_the_model():
    stages = Stages()
    error = Boom("disk full")

    def write(value):
        raise error

    with pytest.raises(Boom) as raised:
        pipelined(range(1000), stages.read, stages.compute, write, depth=2)
    assert raised.value is error
    assert len(stages.reads) <= 8 and len(stages.computes) <= 5  # stopped within the bounds


def test_ctrl_c_in_the_model_stops_every_stage():
    stages = Stages()
    before = threading.active_count()

    def compute(value):
        if value[1] == 2:
            raise KeyboardInterrupt
        return stages.compute(value)

    with pytest.raises(KeyboardInterrupt):
        pipelined(range(50), stages.read, compute, stages.write, depth=2)
    assert threading.active_count() == before
    assert stages.writes == stages.computes[:len(stages.writes)] and len(stages.writes) <= 2


def test_depth_0_is_the_plain_loop_on_this_thread():
    stages = Stages()
    pipelined(range(4), stages.read, stages.compute, stages.write, depth=0)
    assert stages.reads == stages.writes == list(range(4))
    assert set().union(*stages.threads.values()) == {threading.get_ident()}
    with pytest.raises(ValueError, match="depth -1"):
        pipelined(range(4), stages.read, stages.compute, stages.write, depth=-1)


@pytest.mark.parametrize("fail", [False, True])
def test_write_scope_wraps_the_writes_on_the_writer_thread(fail):
    stages = Stages()
    scope_log = []

    class Scope:
        def __enter__(self):
            scope_log.append(("enter", threading.get_ident(), list(stages.writes)))

        def __exit__(self, kind, value, tb):
            scope_log.append(("exit", threading.get_ident(), list(stages.writes), kind))

    def write(value):
        if fail and value[1] == 2:
            raise Boom("write")
        stages.write(value)

    if fail:
        with pytest.raises(Boom):
            pipelined(range(4), stages.read, stages.compute, write, write_scope=Scope)
    else:
        pipelined(range(4), stages.read, stages.compute, write, write_scope=Scope)
    (_, enter_thread, enter_writes), (_, exit_thread, exit_writes, kind) = scope_log
    assert enter_thread == exit_thread == next(iter(stages.threads["write"]))
    assert enter_writes == [] and exit_writes == ([0, 1] if fail else [0, 1, 2, 3])
    assert kind is (Boom if fail else None)


def test_atomic_path_renames_whole_files_and_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "a.png"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp.name.startswith(".a.")
        tmp.write_bytes(b"new")
        assert not target.exists()
    assert target.read_bytes() == b"new"
    with pytest.raises(Boom), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise Boom
    assert target.read_bytes() == b"new" and sorted(tmp_path.iterdir()) == [target]


# ------------------------------------------------------------------- the predict command


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint) -> pathlib.Path:
    return tiny_checkpoint


def _files(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("frames")
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    for i, stem in enumerate("abcde"):
        f = synthetic_frame(30 + i)
        write_rgb(root / "rgb" / f"{stem}.png", f["rgb"])
        write_gray(root / "depth" / f"{stem}.png", f["depth"])
    (root / "K.json").write_text(json.dumps(K_NATIVE.tolist()))
    return root


def _predict(monkeypatch, capsys, depth, argv) -> str:
    monkeypatch.setattr(predict_command, "PIPELINE_DEPTH", depth)
    capsys.readouterr()
    assert predict_command.main(argv) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("batch_size", [1, 2])
def test_cli_folders_write_what_the_plain_loop_writes(ckpt, folders, tmp_path, monkeypatch,
                                                      capsys, batch_size):
    outs = {}
    for depth in (0, 2):
        out = tmp_path / f"out{depth}"
        text = _predict(monkeypatch, capsys, depth, [
            "--ckpt", str(ckpt), "--rgb", str(folders / "rgb"), "--depth",
            str(folders / "depth"), "--out", str(out), "--intrinsics", str(folders / "K.json"),
            "--batch_size", str(batch_size), "--compile_cache", "none"])
        outs[depth] = (text.replace(str(out), "OUT"), _files(out))
    assert len(outs[2][1]) == 5 * 4  # png, npy, preview, ply per frame
    assert outs[2] == outs[0]  # the same lines in the same order, the same bytes


WHOLE_AB = ["a.npy", "a.ply", "a.png", "a_preview.png", "b.npy", "b.ply", "b.png",
            "b_preview.png"]


def _folders_argv(ckpt, folders, out):
    return ["--ckpt", str(ckpt), "--rgb", str(folders / "rgb"), "--depth", str(folders / "depth"),
            "--out", str(out), "--intrinsics", str(folders / "K.json"), "--compile_cache", "none"]


def test_cli_folders_a_failed_write_leaves_only_whole_frames(ckpt, folders, tmp_path,
                                                             monkeypatch):
    calls = []
    real = camera.write_ply
    error = OSError("could not write (disk full)")

    def write_ply(path, *cloud):
        calls.append(path)
        if len(calls) == 3:  # frame c's last file, after its other three
            pathlib.Path(path).write_bytes(b"half a cloud")
            raise error
        return real(path, *cloud)

    monkeypatch.setattr(camera, "write_ply", write_ply)
    monkeypatch.setattr(predict_command, "PIPELINE_DEPTH", 2)
    out = tmp_path / "out"
    with pytest.raises(OSError) as raised:  # not a user error: raised as it was
        predict_command.main(_folders_argv(ckpt, folders, out))
    assert raised.value is error
    # frames a and b whole; nothing of c (nor a temporary file) and nothing after it
    assert sorted(p.name for p in out.iterdir()) == WHOLE_AB


def test_cli_folders_a_bad_read_ends_with_one_line(ckpt, folders, tmp_path, monkeypatch,
                                                   capsys):
    real = frame_files.load_frame
    seen = []

    def load_frame(job, *args):
        seen.append(job.rgb.stem)
        if seen.count("c") == 2:  # changed on disk after the checks
            raise InputError(f"{job.depth}: unreadable depth image")
        return real(job, *args)

    monkeypatch.setattr(frame_files, "load_frame", load_frame)
    monkeypatch.setattr(predict_command, "PIPELINE_DEPTH", 2)
    # frames past the check pass's memory budget are read again when their turn comes
    monkeypatch.setattr(predict_command, "CHECKED_FRAMES_BYTES", 0)
    out = tmp_path / "out"
    assert predict_command.main(_folders_argv(ckpt, folders, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if line.startswith("error:")] == [
        f"error: {folders / 'depth' / 'c.png'}: unreadable depth image"]
    assert sorted(p.name for p in out.iterdir()) == WHOLE_AB


def test_cli_folders_read_each_frame_once_within_the_budget(ckpt, folders, tmp_path,
                                                            monkeypatch):
    real, seen = frame_files.load_frame, []

    def load_frame(job, *args):
        seen.append(job.rgb.stem)
        return real(job, *args)

    monkeypatch.setattr(frame_files, "load_frame", load_frame)
    outs = {}
    for budget in (0, 1 << 29):
        monkeypatch.setattr(predict_command, "CHECKED_FRAMES_BYTES", budget)
        seen.clear()
        outs[budget] = tmp_path / f"out{budget}"
        assert predict_command.main(_folders_argv(ckpt, folders, outs[budget])) == 0
        stems = sorted(set(seen))
        assert sorted(seen) == sorted(stems * (2 if budget == 0 else 1))
    for path in sorted(outs[0].iterdir()):  # the same files, byte for byte
        assert path.read_bytes() == (outs[1 << 29] / path.name).read_bytes(), path.name


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
@pytest.mark.parametrize("copy_input", [False, True])
@pytest.mark.parametrize("batch_size", [1, 2])
def test_bags_written_byte_for_byte_as_the_plain_loop(tmp_path, ros1, copy_input, batch_size):
    src = write_bag(tmp_path / ("in.bag" if ros1 else "in"), ros1, n=5)
    outs = []
    for depth in (0, 2):
        dst = tmp_path / (f"out{depth}.bag" if ros1 else f"out{depth}")
        summary = ros_bags.complete_bag(BagCompleter(), src, dst, copy_input=copy_input,
                                        batch_size=batch_size, log=lambda s: None,
                                        pipeline_depth=depth)
        assert summary.pairs == 5
        files = ({"bag": dst.read_bytes()} if ros1 else
                 {name.replace(f"out{depth}", "out"): data
                  for name, data in _files(dst).items()})
        outs.append({name: data.replace(f"out{depth}".encode(), b"out")
                     for name, data in files.items()})
    assert outs[1] == outs[0]


@pytest.mark.parametrize("depth", [0, 2])
def test_bag_an_error_in_the_model_removes_the_output(tmp_path, depth):
    src = write_bag(tmp_path / "in", False, n=5)
    error = Boom("model")
    calls = []
    before = threading.active_count()

    def complete(rgbs, depths):
        calls.append(len(rgbs))
        if len(calls) == 2:
            raise error
        return BagCompleter()(rgbs, depths)

    with pytest.raises(Boom) as raised:
        ros_bags.complete_bag(complete, src, tmp_path / "out", log=lambda s: None,
                              pipeline_depth=depth)
    assert raised.value is error and not (tmp_path / "out").exists()
    assert threading.active_count() == before


def test_cli_bag_same_bytes_with_and_without_the_pipeline(ckpt, tmp_path, monkeypatch,
                                                          capsys):
    src = write_bag(tmp_path / "in.bag", True, n=4, color_enc="bgr8")
    outs = []
    for depth in (0, 2):
        dst = tmp_path / f"out{depth}.bag"
        text = _predict(monkeypatch, capsys, depth, [
            "--ckpt", str(ckpt), "--bag", str(src), "--out", str(dst), "--batch_size", "2",
            "--compile_cache", "none"])
        lines = [line for line in text.replace(str(dst), "OUT").splitlines()
                 if "frames/s" not in line]
        outs.append((lines, dst.read_bytes().replace(dst.name.encode(), b"OUT")))
    assert outs[1] == outs[0]
    assert np.frombuffer(outs[0][1], np.uint8).size > 0
