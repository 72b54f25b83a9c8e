"""The fault corpus: faults a user meets, run through the five commands, as a table.

    python tests/fault_corpus.py                     # writes tests/fault_corpus.md
    python tests/fault_corpus.py --only convert      # rerun some cases, update their rows
    python tests/fault_corpus.py --keep /tmp/corpus  # keep the fixtures (reused when present)

Each case is a command line run in a fresh process; "seen" is what it printed: the exit status,
then its ``error:`` line (or the lines that matter for a case that must succeed). A case is
handled when the exit status is the expected one, no traceback was printed, an error is one
``error:`` line holding the expected words (progress bars aside, nothing else on stderr), and
nothing was written where nothing may be.

The fixtures (a tiny synthetic dataset, a tiny training run, bad downloads, frames) are built
first with the same commands; a run takes several minutes on a laptop's CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

PY = sys.executable
TRAIN = [PY, str(REPO / "train.py")]
EVALUATE = [PY, str(REPO / "evaluate.py")]
PREDICT = [PY, "-m", "tdcnet_jax.predict"]
CONVERT = [PY, "-m", "tdcnet_jax.convert"]
PREPARE = [PY, "-m", "tdcnet_jax.data.prepare"]
NOISE = ("WARNING: All log messages before absl::InitializeLog()", "E0000 00:00:", "W0000 00:00:",
         "I0000 00:00:")


@dataclasses.dataclass
class Case:
    cli: str
    name: str
    cmd: list[str]
    expect: list[str]  # words the error line (or, rc 0, the output) must hold
    rc: int = 2
    absent: list[pathlib.Path] = dataclasses.field(default_factory=list)  # must not appear
    unchanged: list[pathlib.Path] = dataclasses.field(default_factory=list)  # left as it was
    timeout: int = 900


def _run(cmd, timeout=900, env=None):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO,
                          env=env)


def _env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    env.pop("TDCNET_DEBUG", None)
    return env


def _snapshot(path: pathlib.Path):
    if not path.exists():
        return None
    if path.is_file():
        return ("file", path.stat().st_size, path.stat().st_mtime_ns)
    return tuple(sorted((str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns)
                        for p in path.rglob("*") if p.is_file()))


# ------------------------------------------------------------------------------- fixtures


def build_fixtures(root: pathlib.Path) -> dict:
    """Everything the cases read; returns named paths. Reuses what a --keep folder holds."""
    # conftest sets the test suite's JAX settings in os.environ (rbg keys, XLA at -O0, one
    # persistent compilation cache), which _env() hands to the commands run here.
    import conftest  # noqa: F401
    from helpers import damage, tiny_train_args, write_bad_downloads

    from tdcnet_jax.data import layouts

    env = _env()
    fx = {"root": root, "tfds": root / "tfds", "run": root / "run"}
    if not (fx["tfds"] / "prepared").exists():
        proc = _run(PREPARE + ["--dataset", "synthetic", "--data_dir", str(fx["tfds"]),
                               "--num_scenes", "8", "--seed", "3"], env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        (fx["tfds"] / "prepared").touch()
    tiny = tiny_train_args(fx["tfds"])
    fx["tiny"] = tiny
    if not (fx["run"] / "checkpoints" / "4").is_dir():
        proc = _run(TRAIN + tiny + ["--workdir", str(fx["run"]), "--max_steps=4"], env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
    # One damaged copy of the run per kind of damage (remade each time: the cases repair them).
    for kind in ("weights_cut_short", "item_folder_deleted", "step_folder_emptied",
                 "metadata_cut_short", "step_metadata_cut_short", "eval_weights_cut_short",
                 "predict_metadata_cut_short"):
        copy = root / f"run_{kind}"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(fx["run"], copy, ignore=shutil.ignore_patterns("jax_cache"))
        step4 = copy / "checkpoints" / "4"
        if kind == "step_metadata_cut_short":
            meta = step4 / "_CHECKPOINT_METADATA"
            meta.write_bytes(meta.read_bytes()[:40])
        else:
            damage(step4, kind.removeprefix("eval_").removeprefix("predict_"))
        fx[kind] = copy
    # A single model checkpoint (what convert writes) and a damaged copy.
    single = root / "single"
    if not single.is_dir():
        shutil.copytree(fx["run"] / "checkpoints" / "4", single)
    fx["single"] = single
    bad_single = root / "single_damaged"
    shutil.rmtree(bad_single, ignore_errors=True)
    shutil.copytree(single, bad_single)
    damage(bad_single, "weights_cut_short")
    fx["single_damaged"] = bad_single

    bad = root / "downloads"
    bad.mkdir(exist_ok=True)
    import torch

    write_bad_downloads(bad, torch)
    fx["downloads"] = bad
    (bad / "not_a_checkpoint.tar").write_bytes(b"not a checkpoint")

    frames = root / "frames"
    frames.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3)).astype(np.uint8)
    depth = rng.integers(400, 1500, (48, 64)).astype(np.uint16)
    layouts.write_rgb(frames / "rgb.png", rgb)
    layouts._png(frames / "depth.png", depth)
    layouts._png(frames / "depth_small.png", depth[::2, ::2].copy())
    layouts._png(frames / "depth_8bit.png", (depth // 8).astype(np.uint8))
    nan = depth.astype(np.float32) / 1000
    nan[:10] = np.nan
    np.save(frames / "depth_nan.npy", nan)
    fx["frames"] = frames

    a_file = root / "a_file.txt"
    a_file.write_text("a file, not a folder")
    fx["a_file"] = a_file
    results = root / "eval_out"
    results.mkdir(exist_ok=True)
    (results / "results.json").write_text("{}")
    fx["results"] = results

    transcg = root / "transcg_mismatch"
    if not transcg.is_dir():
        from helpers import LAYOUT_H, LAYOUT_W, write_transcg

        write_transcg(transcg)
        layouts._png(transcg / "scene1" / "3" / "depth1.png",
                     np.full((LAYOUT_H // 2, LAYOUT_W // 2), 800, np.uint16))
    fx["transcg_mismatch"] = transcg
    return fx


# ---------------------------------------------------------------------------------- cases


def cases(fx: dict) -> list[Case]:
    root, tiny, dl, fr = fx["root"], fx["tiny"], fx["downloads"], fx["frames"]
    synthetic_eval = ["--config", str(REPO / "configs" / "synthetic.py"),
                      f"--config.data.data_dir={fx['tfds']}",
                      "--config.data.synthetic.num_scenes=8", "--config.data.synthetic.seed=3",
                      "--config.data.num_workers=0", "--split", "synthetic_transparent:test",
                      "--num_pictures", "0"]
    predict = ["--rgb", str(fr / "rgb.png"), "--depth", str(fr / "depth.png")]
    out = root / "outputs"
    out.mkdir(parents=True, exist_ok=True)  # so that each case can also be rerun alone
    c = []

    def add(*args, **kwargs):
        c.append(Case(*args, **kwargs))

    fresh = iter(root / f"never_{i}" for i in range(1000))  # a workdir per case

    def no_image_size(args):  # a tuple given twice is concatenated by ml_collections
        return [a for a in args if not a.startswith("--config.data.image_size")]

    # ---- train.py
    add("train.py", "no --config", TRAIN + ["--workdir", str(w := next(fresh))],
        ["--config is required"], absent=[w])
    add("train.py", "no --workdir", TRAIN + tiny, ["--workdir is required"])
    add("train.py", "--config file missing",
        TRAIN + ["--config", str(root / "nope.py"), "--workdir", str(w := next(fresh))],
        ["nope.py"], absent=[w])
    add("train.py", "typo in a field: --config.batchsize=4",
        TRAIN + tiny + ["--workdir", str(w := next(fresh)), "--config.batchsize=4"],
        ["--config.batchsize", 'Did you mean "batch_size"'], absent=[w])
    add("train.py", "typo in a nested field: --config.optim.lrr=1",
        TRAIN + tiny + ["--workdir", str(w := next(fresh)), "--config.optim.lrr=1"],
        ["--config.optim.lrr", 'Did you mean "lr"'], absent=[w])
    add("train.py", "--config.batch_size=0", TRAIN + tiny + ["--workdir", str(w := next(fresh)),
                                                             "--config.batch_size=0"],
        ["--config.batch_size=0", ">= 1"], absent=[w])
    add("train.py", "--config.batch_size=abc (not a number)",
        TRAIN + tiny + ["--workdir", str(w := next(fresh)), "--config.batch_size=abc"],
        ["batch_size"], absent=[w])
    add("train.py", "--config.data.image_size=8,8", TRAIN + no_image_size(tiny) + [
        "--workdir", str(w := next(fresh)), "--config.data.image_size=8,8"], ["image_size=8,8"],
        absent=[w])
    add("train.py", "--config.num_epochs=0", TRAIN + tiny + ["--workdir", str(w := next(fresh)),
                                                             "--config.num_epochs=0"],
        ["--config.num_epochs=0"], absent=[w])
    add("train.py", "--config.data.val_fraction=1.5", TRAIN + tiny + [
        "--workdir", str(w := next(fresh)), "--config.data.val_fraction=1.5"],
        ["val_fraction=1.5"], absent=[w])
    add("train.py", "--config.optim.lr=-1", TRAIN + tiny + ["--workdir", str(w := next(fresh)),
                                                            "--config.optim.lr=-1.0"],
        ["--config.optim.lr=-1"], absent=[w])
    add("train.py", "--workdir is a file", TRAIN + tiny + ["--workdir", str(fx["a_file"])],
        [str(fx["a_file"]), "file"], unchanged=[fx["a_file"]])
    add("train.py", "--workdir below a file",
        TRAIN + tiny + ["--workdir", str(fx["a_file"] / "run")], [str(fx["a_file"])])
    add("train.py", "TransCG not downloaded",
        TRAIN + ["--config", str(REPO / "configs" / "transcg.py"), "--workdir",
                 str(next(fresh)), f"--config.data.data_dir={root / 'empty_tfds'}"],
        ["transcg", "https://graspnet.net/transcg"])
    for kind in ("weights_cut_short", "item_folder_deleted", "step_folder_emptied",
                 "metadata_cut_short", "step_metadata_cut_short"):
        add("train.py", f"newest checkpoint damaged: {kind.replace('_', ' ')}",
            TRAIN + tiny + ["--workdir", str(fx[kind]), "--max_steps=2"],
            ["is damaged", "set aside as 4.damaged", "resumed from step 2"], rc=0)
    add("train.py", "resume with another model config", TRAIN + tiny + [
        "--workdir", str(fx["run"]), "--config.model.embed_dim=16", "--max_steps=4"],
        ["embed_dim"], unchanged=[fx["run"] / "checkpoints"])

    # ---- evaluate.py
    add("evaluate.py", "no --ckpt", EVALUATE, ["--ckpt is required"])
    add("evaluate.py", "--ckpt does not exist", EVALUATE + ["--ckpt", str(root / "nowhere")],
        ["does not exist"])
    add("evaluate.py", "--ckpt is an unconverted .tar",
        EVALUATE + ["--ckpt", str(dl / "good.tar")], ["python -m tdcnet_jax.convert"])
    add("evaluate.py", "newest step damaged (weights cut short)",
        EVALUATE + ["--ckpt", str(fx["eval_weights_cut_short"]), "--out", str(out / "e1")]
        + synthetic_eval, ["is damaged", "using step 2"], rc=0)
    add("evaluate.py", "damaged single checkpoint",
        EVALUATE + ["--ckpt", str(fx["single_damaged"]), "--out", str(out / "e2")]
        + synthetic_eval, ["is damaged", "cut short"], absent=[out / "e2"])
    add("evaluate.py", "--out holds results.json already",
        EVALUATE + ["--ckpt", str(fx["single"]), "--out", str(fx["results"])] + synthetic_eval,
        ["results.json", "--force"], unchanged=[fx["results"]])
    add("evaluate.py", "--out is a file",
        EVALUATE + ["--ckpt", str(fx["single"]), "--out", str(fx["a_file"])] + synthetic_eval,
        [str(fx["a_file"])], unchanged=[fx["a_file"]])
    add("evaluate.py", "--out is the checkpoint folder",
        EVALUATE + ["--ckpt", str(fx["single"]), "--out", str(fx["single"])] + synthetic_eval,
        ["checkpoint"], unchanged=[fx["single"]])
    add("evaluate.py", "unknown test set", EVALUATE + ["--ckpt", str(fx["single"])]
        + synthetic_eval[:-4] + ["--split", "nosuchset:test"], ["nosuchset"])
    add("evaluate.py", "--step that does not exist",
        EVALUATE + ["--ckpt", str(fx["run"]), "--step", "99"] + synthetic_eval, ["no step 99"])
    add("evaluate.py", "--protocol wrong", EVALUATE + ["--ckpt", str(fx["single"]),
                                                       "--protocol", "best"], ["protocol"])
    add("evaluate.py", "typo in a config field", EVALUATE + ["--ckpt", str(fx["single"])]
        + synthetic_eval + ["--config.eval_batchsize=2"], ['Did you mean "eval_batch_size"'])

    # ---- predict
    add("predict", "newest step damaged (model/_METADATA cut short)",
        PREDICT + ["--ckpt", str(fx["predict_metadata_cut_short"]), *predict, "--out",
                   str(out / "p1.png")], ["is damaged", "using step 2"], rc=0)
    add("predict", "damaged single checkpoint", PREDICT + [
        "--ckpt", str(fx["single_damaged"]), *predict, "--out", str(out / "p2.png")],
        ["is damaged"], absent=[out / "p2.png"])
    add("predict", "--out below a file", PREDICT + [
        "--ckpt", str(fx["single"]), *predict, "--out", str(fx["a_file"] / "p.png")],
        [str(fx["a_file"])])
    add("predict", "--out is the --rgb input", PREDICT + [
        "--ckpt", str(fx["single"]), *predict, "--out", str(fr / "rgb.png")], ["rgb.png"],
        unchanged=[fr / "rgb.png"])
    add("predict", "depth of another size than rgb", PREDICT + [
        "--ckpt", str(fx["single"]), "--rgb", str(fr / "rgb.png"), "--depth",
        str(fr / "depth_small.png"), "--out", str(out / "p3.png")], ["size"],
        absent=[out / "p3.png"])
    add("predict", "8-bit depth PNG", PREDICT + [
        "--ckpt", str(fx["single"]), "--rgb", str(fr / "rgb.png"), "--depth",
        str(fr / "depth_8bit.png"), "--out", str(out / "p4.png")], ["8-bit"],
        absent=[out / "p4.png"])
    add("predict", "missing rgb file", PREDICT + [
        "--ckpt", str(fx["single"]), "--rgb", str(fr / "nope.png"), "--depth",
        str(fr / "depth.png"), "--out", str(out / "p5.png")], ["nope.png"])
    add("predict", "NaN depth (missing pixels)", PREDICT + [
        "--ckpt", str(fx["single"]), "--rgb", str(fr / "rgb.png"), "--depth",
        str(fr / "depth_nan.npy"), "--out", str(out / "p6.png")], ["p6.png"], rc=0)
    add("predict", "--ckpt an unconverted .tar", PREDICT + [
        "--ckpt", str(dl / "good.tar"), *predict, "--out", str(out / "p7.png")],
        ["python -m tdcnet_jax.convert"])

    # ---- convert
    for name, words in (("cut.npz", ["not a readable .npz", "interrupted"]),
                        ("page.7z", ["HTML", "interrupted"]),
                        ("page.npz", ["HTML", "interrupted"]),
                        ("empty.npz", ["empty", "interrupted"]),
                        ("objects.npz", ["pickled Python objects"]),
                        ("wrong.npz", ["missing keys"]),
                        ("cut.tar", ["could not read", "interrupted"]),
                        ("pickled.tar", ["pickled Python objects"]),
                        ("cut.7z", ["not a readable .7z", "interrupted"]),
                        ("not_a_checkpoint.tar", ["could not read"])):
        target = out / f"c_{name}"
        add("convert", f"bad download: {name}", CONVERT + ["--torch", str(dl / name), "--out",
                                                           str(target)],
            [str(dl / name), *words], absent=[target])
    add("convert", "file does not exist", CONVERT + ["--torch", str(dl / "nope.npz"), "--out",
                                                     str(out / "c_none")], ["does not exist"],
        absent=[out / "c_none"])
    add("convert", "--out holds a checkpoint (no --force)", CONVERT + [
        "--torch", str(dl / "cut.npz"), "--out", str(fx["single"])], ["--force"],
        unchanged=[fx["single"]])
    add("convert", "--force onto a checkpoint with a bad input", CONVERT + [
        "--torch", str(dl / "cut.npz"), "--out", str(fx["single"]), "--force"],
        ["not a readable .npz"], unchanged=[fx["single"]])
    add("convert", "--out is the input file", CONVERT + [
        "--torch", str(dl / "good.npz"), "--out", str(dl / "good.npz")], ["input"],
        unchanged=[dl / "good.npz"])

    # ---- prepare
    prepared = fx["tfds"]
    add("prepare", "synthetic with other --num_scenes into a prepared folder", PREPARE + [
        "--dataset", "synthetic", "--data_dir", str(prepared), "--num_scenes", "5"],
        ["num_scenes"], unchanged=[prepared / "synthetic_transparent"])
    add("prepare", "synthetic --num_scenes 0", PREPARE + [
        "--dataset", "synthetic", "--data_dir", str(root / "syn0"), "--num_scenes", "0"],
        ["--num_scenes"], absent=[root / "syn0" / "synthetic_transparent"])
    add("prepare", "TransCG frame with depth of another size", PREPARE + [
        "--dataset", "transcg", "--manual_dir", str(fx["transcg_mismatch"]), "--data_dir",
        str(root / "tfds_mismatch")], ["depth1.png", "rgb1.png", "one size"])
    add("prepare", "TransCG download missing", PREPARE + [
        "--dataset", "transcg", "--manual_dir", str(root / "nowhere"), "--data_dir",
        str(root / "tfds_none")], ["metadata.json", "https://graspnet.net/transcg"])
    add("prepare", "no --manual_dir for a real dataset", PREPARE + [
        "--dataset", "transcg", "--data_dir", str(root / "tfds_none")], ["--manual_dir"])
    add("prepare", "unknown dataset", PREPARE + ["--dataset", "nyu", "--data_dir",
                                                 str(root / "tfds_none")], ["nyu"])
    add("prepare", "--data_dir is a file", PREPARE + [
        "--dataset", "synthetic", "--data_dir", str(fx["a_file"]), "--num_scenes", "2"],
        [str(fx["a_file"])], unchanged=[fx["a_file"]])

    # ---- predict --backend (last, so that the rows above keep their numbers)
    add("predict", "--precision bf16 with --backend jax", PREDICT + [
        "--ckpt", str(fx["single"]), *predict, "--out", str(out / "p8.png"), "--precision",
        "bf16"], ["--precision bf16", "--backend openvino"], absent=[out / "p8.png"])
    add("predict", "--backend openvino on a checkpoint, not an exported model", PREDICT + [
        "--ckpt", str(fx["single"]), *predict, "--out", str(out / "p9.png"), "--backend",
        "openvino"], ["no model.onnx", "python -m tdcnet_jax.export"], absent=[out / "p9.png"])
    return c


# --------------------------------------------------------------------------------- runner


def _progress(line: str) -> bool:
    """TFDS's and tqdm's progress output (not an error report)."""
    line = line.strip().removeprefix("\x1b[A").strip()
    return (not line or line.startswith(("Downloading and preparing dataset", "Generating ",
                                          "Shuffling ", "Dataset ")) or "it/s]" in line
            or "examples/s]" in line or "splits/s]" in line)


def judge(case: Case, proc, before: dict) -> tuple[bool, str]:
    err = [line for line in proc.stderr.replace("\r", "\n").splitlines()
           if line.strip() and not line.startswith(NOISE) and not _progress(line)]
    errors = [line for line in err if line.startswith("error:")]
    text = proc.stdout + proc.stderr
    problems = []
    if proc.returncode != case.rc:
        problems.append(f"exit {proc.returncode}")
    if "Traceback" in proc.stderr:
        problems.append("traceback")
    if "Event loop is closed" in proc.stderr or "resource_tracker" in proc.stderr:
        problems.append("noise at exit")
    if case.rc != 0:
        if len(errors) != 1:
            problems.append(f"{len(errors)} error lines")
        if len(err) != len(errors):
            problems.append(f"{len(err) - len(errors)} other stderr lines")
        haystack = errors[0] if errors else text
    else:
        haystack = text
    missing = [w for w in case.expect if w not in haystack]
    if missing:
        problems.append(f"missing {missing}")
    for p in case.absent:
        if p.exists():
            problems.append(f"wrote {p.name}")
    for p in case.unchanged:
        if _snapshot(p) != before[p]:
            problems.append(f"changed {p.name}")
    if case.rc != 0:
        seen = errors[0] if len(errors) == 1 else (err[-1] if err else "(nothing on stderr)")
    else:
        keep = [line for line in text.splitlines() if any(w in line for w in case.expect)]
        seen = " / ".join(dict.fromkeys(keep)) or text.strip().splitlines()[-1:]
    return not problems, f"exit {proc.returncode}: {seen}" + (
        f" [NOT HANDLED: {', '.join(problems)}]" if problems else "")


def _cell(text: str, root: pathlib.Path, limit: int = 400) -> str:
    text = str(text).replace(str(root), "$T").replace(str(REPO), "$REPO").replace("|", "\\|")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "tests" / "fault_corpus.md"))
    parser.add_argument("--keep", default=None, help="fixture folder (kept; reused)")
    parser.add_argument("--only", default=None,
                        help="rerun the cases whose command or name holds this text, and update "
                             "their rows in an existing --out table")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.keep or tempfile.mkdtemp(prefix="tdcnet_fault_corpus_"))
    root.mkdir(parents=True, exist_ok=True)
    started = time.time()
    fx = build_fixtures(root)
    env = _env()
    rows, handled = [], 0
    every = cases(fx)
    todo = [(i, c) for i, c in enumerate(every, 1)
            if args.only is None or args.only in c.cli or args.only in c.name]
    for i, case in todo:
        before = {p: _snapshot(p) for p in case.unchanged}
        t = time.time()
        try:
            proc = _run(case.cmd, case.timeout, env)
            ok, seen = judge(case, proc, before)
        except subprocess.TimeoutExpired:
            ok, seen = False, f"timed out after {case.timeout} s [NOT HANDLED]"
        handled += ok
        expected = (f"exit {case.rc}"
                    + (", one `error:` line with " if case.rc else ", output with ")
                    + ", ".join(f"`{w}`" for w in case.expect))
        if case.absent:
            expected += "; nothing written"
        if case.unchanged:
            expected += "; " + ", ".join(p.name for p in case.unchanged) + " untouched"
        rows.append((i, case.cli, case.name, expected, seen, ok))
        print(f"[{i}/{len(every)}] {'ok ' if ok else 'BAD'} {case.cli}: {case.name} "
              f"({time.time() - t:.0f} s)", flush=True)
        if not ok:
            print("      " + _cell(seen, root, 600), flush=True)
    out_path = pathlib.Path(args.out)
    table = {}  # case number -> row
    if args.only is not None and out_path.is_file():
        for line in out_path.read_text().splitlines():
            cells = line.split(" | ")
            if line.startswith("| ") and cells[0][2:].isdigit():
                table[int(cells[0][2:])] = line
    for i, cli_name, name, expected, seen, ok in rows:
        table[i] = (f"| {i} | {cli_name} | {_cell(name, root)} | {_cell(expected, root)} | "
                    f"{_cell(seen, root)} | {'yes' if ok else '**no**'} |")
    total_ok = sum(row.endswith("| yes |") for row in table.values())
    lines = [
        "# Fault corpus",
        "",
        f"Produced by `python tests/fault_corpus.py` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
        + (f", rows {', '.join(str(r[0]) for r in rows)} rerun with --only {args.only!r}"
           if args.only is not None else f", {time.time() - started:.0f} s")
        + f"): {total_ok} of {len(table)} cases handled. `$T` is the fixture folder, `$REPO` "
        "the repository.",
        "",
        "| # | command | case | expected | seen | handled |",
        "|---|---|---|---|---|---|",
        *(table[i] for i in sorted(table)),
    ]
    out_path.write_text("\n".join(lines) + "\n")
    print(f"wrote {out_path}: {total_ok} of {len(table)} handled ({handled} of {len(rows)} "
          f"run now)")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if total_ok == len(table) else 1


if __name__ == "__main__":
    sys.exit(main())
