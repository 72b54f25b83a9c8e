"""Seeing results: the per-image CSV, the worst frames, report.html in Chromium, the predict
preview's colour bars, progress reporting.

Truths used: means and sorts computed here with numpy / ``sorted`` on the same values; Python's
``html.parser`` and the file system for the page (``helpers.check_page``); pixels of a
headless-Chromium screenshot for what the page shows; OpenCV's colour-map ends for the colour
bars.
"""

from __future__ import annotations

import functools
import io
import os
import pathlib
import shutil
import subprocess

import cv2
import jax
import numpy as np
import pytest
from conftest import _missing
from helpers import check_page

from tdcnet_jax.evaluation import per_image, report, visualize
from tdcnet_jax.runtime import progress

METHODS = ("model", "raw_depth", "inpainted_raw_depth")
METRICS = ("mse", "rmse", "rel", "mae", "delta_1.05", "delta_1.10", "delta_1.25")
LABELS = {"model": "TDCNet", "raw_depth": "raw depth", "inpainted_raw_depth": "inpainted"}
COLUMNS = (("RMSE", "rmse", "{:8.4f}"), ("REL", "rel", "{:8.4f}"), ("d1.25", "delta_1.25",
                                                                     "{:8.2f}"))


def random_table(n: int, seed: int = 0, batch: int = 7) -> tuple[per_image.PerImageTable, dict]:
    rng = np.random.default_rng(seed)
    values = {m: {k: rng.gamma(2.0, 0.02, n).astype(np.float32) for k in METRICS}
              for m in METHODS}
    values["model"]["rmse"][[3, 9]] = values["model"]["rmse"][5]  # ties
    table = per_image.PerImageTable(METHODS)
    ids = [f"scene{i // 2}/{i % 2}" for i in range(n)]
    counts = rng.integers(0, 4000, n)
    for s in range(0, n, batch):
        table.add(ids[s:s + batch], counts[s:s + batch],
                  {m: {k: v[s:s + batch] for k, v in d.items()} for m, d in values.items()})
    return table, {"values": values, "ids": ids, "counts": counts}


def test_per_image_csv_has_every_frame_and_averages_to_the_summary(tmp_path):
    table, truth = random_table(23)
    path = per_image.write_csv(tmp_path / "per_image.csv", table)
    back = per_image.read_csv(path)
    assert back["id"] == truth["ids"]
    np.testing.assert_array_equal(back["index"], np.arange(23))
    np.testing.assert_array_equal(back["masked_pixels"], truth["counts"])
    summary = table.summary()
    for m in METHODS:
        for k in METRICS:
            column = back[per_image.column_name(m, k)]
            np.testing.assert_array_equal(column, truth["values"][m][k].astype(np.float64))
            want = float(np.mean(truth["values"][m][k], dtype=np.float64))
            assert abs(column.mean() - want) < 1e-12 and abs(summary[m][k] - want) < 1e-12
    with pytest.raises(ValueError, match="ids for"):
        table.add(["a"], [1, 2], {m: {k: [0.0, 0.0] for k in METRICS} for m in METHODS})
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="other.csv: not a per-image metrics file"):
        per_image.read_csv(tmp_path / "other.csv")


def test_worst_frames_are_the_highest_rmse_ones_ties_in_order():
    rng = np.random.default_rng(1)
    rmse = np.round(rng.uniform(0, 1, 40), 1)  # many ties
    rmse[17] = np.nan  # a failed prediction ranks worst
    key = [np.inf if np.isnan(v) else v for v in rmse]
    want = sorted(range(40), key=lambda i: (-key[i], i))
    for k in (0, 1, 5, 40, 50):
        np.testing.assert_array_equal(per_image.worst_indices(rmse, k), want[:k])
        keeper = per_image.WorstFrames(k)
        made = []
        for i, v in enumerate(rmse):
            keeper.offer(v, i, lambda i=i, made=made: made.append(i) or f"picture {i}")
        frames = keeper.frames()
        assert [f[0] for f in frames] == want[:k]
        assert [f[2] for f in frames] == [f"picture {i}" for i in want[:k]]
        assert len(made) <= 40 and (k == 0) == (not made)


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    _missing("headless Chromium is not installed (apt-get install chromium)")


def screenshot(page: pathlib.Path, out: pathlib.Path, size=(1200, 1600)) -> np.ndarray:
    """Headless Chromium's screenshot of ``page`` as (H, W, 3) uint8 R, G, B."""
    proc = subprocess.run(
        [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         f"--screenshot={out}", f"--window-size={size[0]},{size[1]}", page.as_uri()],
        capture_output=True, text=True, timeout=120,
        env=dict(os.environ, HOME=str(out.parent)))
    assert proc.returncode == 0 and out.is_file(), proc.stderr[-2000:]
    return cv2.imread(str(out))[..., ::-1]


def has_colour(image: np.ndarray, rgb, tol: int = 3, min_pixels: int = 50) -> bool:
    close = np.all(np.abs(image.astype(int) - np.asarray(rgb)) <= tol, axis=-1)
    return int(close.sum()) >= min_pixels


def test_report_page_is_valid_links_existing_files_and_renders_in_chromium(tmp_path):
    table, _ = random_table(30, seed=2)
    csv = per_image.write_csv(tmp_path / "per_image_a_b.csv", table)
    rmse = {m: table.column(m, "rmse") for m in METHODS}
    hist = report.rmse_histogram(tmp_path / "rmse_histogram_a_b.png", rmse, LABELS)
    if hist is None:
        _missing("matplotlib is not installed (pip install 'tdcnet_jax[report]')")
    worst_colour = (10, 200, 90)  # a colour only the worst-frame pictures have
    pictures = []
    for rank, i in enumerate(per_image.worst_indices(rmse["model"], 2)):
        path = tmp_path / "pictures" / "a b" / f"worst_{rank + 1:02d}_{table.ids[i]}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        visualize.write_png(path, np.full((40, 300, 3), worst_colour, np.uint8))
        pictures.append(report.Picture(path, int(i), table.ids[i], float(rmse["model"][i])))
    section = report.SetSection("a:b", len(table), table.summary(), rmse, csv, hist, pictures)
    page = report.write_report(tmp_path / report.REPORT_FILE, [section],
                               method_labels=LABELS, columns=COLUMNS,
                               metadata={"checkpoint": "ckpt/7", "step": 7, "missing": None})
    parsed = check_page(page)
    text = " ".join(parsed.text)
    assert len(parsed.links) == 1 + 1 + 2 * 2  # the CSV, the histogram, 2 pictures x (a, img)
    for p in pictures:
        assert f"RMSE {p.rmse:.4f} m" in text and p.sample_id in text
    assert f"{table.summary()['model']['rmse']:.4f}" in text and "missing" not in text

    shot = screenshot(page, tmp_path / "report.png")
    assert shot.shape == (1600, 1200, 3)
    assert has_colour(shot, worst_colour)  # the pictures' links resolved
    assert has_colour(shot, (0xd6, 0x27, 0x28), tol=12, min_pixels=20)  # the model's histogram


def test_report_without_matplotlib_says_how_to_get_the_histogram(tmp_path):
    table, _ = random_table(12)
    section = report.SetSection("a:b", 12, table.summary(), {}, None, None)
    text = report.render_report([section], tmp_path, method_labels=LABELS, columns=COLUMNS)
    assert "pip install" in text and "<img" not in text


def test_preview_colour_bars_are_labelled_with_the_range_used():
    h, w = 48, 64
    yy, xx = np.mgrid[:h, :w]
    raw = (0.5 + 0.004 * yy).astype(np.float32)
    completed = raw + 0.01 * (xx / w)
    raw[10:20, 10:30] = 0.0  # a hole
    rgb = np.full((h, w, 3), 0.5, np.float32)
    figure, info = visualize.preview_figure(rgb, raw, completed, (0.3, 1.2))
    assert info["depth_range"] == (0.3, 1.2)
    assert info["depth_labels"][0] == "0.3 m" and info["depth_labels"][-1] == "1.2 m"
    y0, y1, x0, x1 = info["depth_bar"]
    ends = visualize.colorize_values(np.array([[0.3, 1.2]]), np.ones((1, 2), bool), 0.3, 1.2,
                                     "turbo")[0]
    np.testing.assert_array_equal(figure[y0:y1, x0], np.broadcast_to(ends[0], (y1 - y0, 3)))
    np.testing.assert_array_equal(figure[y0:y1, x1 - 1], np.broadcast_to(ends[1], (y1 - y0, 3)))
    assert (figure[y1:y1 + 12, x0:x0 + 20] < 128).any()  # text under the bar's left end

    panels = [figure[a:b, c:d] for a, b, c, d in info["panels"]]
    for k in (1, 3):  # raw depth and the difference: the hole is the neutral colour
        np.testing.assert_array_equal(panels[k][10:20, 10:30].reshape(-1, 3),
                                      np.broadcast_to(visualize.HOLE_COLOR, (200, 3)))
    np.testing.assert_array_equal(panels[2], visualize.colorize_depth(completed, 0.3, 1.2))
    lo, hi = info["diff_range"]
    assert lo == 0 and hi == 0.01 and info["diff_labels"][-1] == "0.01 m"  # 98th pct, rounded up

    _, auto = visualize.preview_figure(rgb, raw, completed)
    p2, p98 = visualize.depth_range(raw, completed)
    lo, hi = auto["depth_range"]
    assert lo <= p2 < lo + 0.01 and hi - 0.01 < p98 <= hi
    assert [float(s.split()[0]) for s in (auto["depth_labels"][0], auto["depth_labels"][-1])] \
        == [lo, hi]


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_lines_in_a_log_a_bar_on_a_terminal_nothing_when_quiet():
    log = io.StringIO()
    for _ in progress.bar(range(20), desc="scenes", unit="scene", stream=log):
        pass
    lines = log.getvalue().splitlines()
    assert [int(line.split("%")[0].split()[-1]) for line in lines] == list(range(10, 101, 10))
    assert lines[1].startswith("scenes:  20% 4/20 scene") and "ETA" in lines[1]
    assert "ETA" not in lines[-1]

    terminal = _Terminal()
    with progress.bar(total=5, desc="frames", stream=terminal) as bar:
        bar.update(5)
    assert "5/5" in terminal.getvalue()

    quiet = _Terminal()
    with progress.quiet_if(True):
        for _ in progress.bar(range(5), stream=quiet):
            pass
    assert quiet.getvalue() == "" and not progress.is_quiet()


def test_set_outputs_write_every_frame_and_the_k_worst_pictures(tmp_path):
    from tdcnet_jax.evaluation import metrics, set_outputs

    rng = np.random.default_rng(5)
    n, b, h, w, k = 11, 4, 12, 16, 3
    gt = rng.uniform(0.4, 0.9, (n, h, w)).astype(np.float32)
    mask = rng.random((n, h, w)) < 0.4
    mask[4] = False  # an empty mask: RMSE 0, 0 masked pixels
    pred = gt + rng.normal(0, 1, (n, 1, 1)).astype(np.float32) * 0.02 * rng.random((n, h, w))
    raw = np.where(mask, 0.0, gt).astype(np.float32)
    rgb = rng.random((n, h, w, 3)).astype(np.float32)
    ids = [f"scene{i}/D435" for i in range(n)]
    methods = ("model", "raw_depth", "inpainted_raw_depth")
    outputs = set_outputs.SetOutputs("a:test", tmp_path, num_first=2, num_worst=k,
                                     methods=methods)
    per_image_fn = jax.jit(functools.partial(metrics.per_image_metrics, protocol="full"))
    counts_fn = jax.jit(functools.partial(metrics.masked_pixel_counts, protocol="full"))
    for s in range(0, n, b):  # the last batch padded with copies marked invalid
        rows = [min(i, n - 1) for i in range(s, s + b)]
        valid = np.array([i < n for i in range(s, s + b)])
        per = {}
        for m, p in (("model", pred), ("raw_depth", raw), ("inpainted_raw_depth", gt)):
            for name, region in ((m, mask[rows]), (f"{m}_whole_frame", np.ones_like(mask[rows]))):
                per[name] = {key: np.asarray(v) for key, v in per_image_fn(
                    p[rows], gt[rows], region).items()}
        counts = np.asarray(counts_fn(gt[rows], mask[rows]))
        samples = {"rgb": rgb[rows], "depth": raw[rows], "depth_gt": gt[rows],
                   "model": pred[rows], "mask": mask[rows]}
        outputs.add(per, counts, valid, [ids[i] for i in rows], samples)
    section = outputs.finish({"model": "TDCNet"})

    # hand-computed per-image RMSE and masked pixels (numpy), and the whole-set metrics
    m = mask & (gt >= 0.01)
    rmse = np.array([np.sqrt(np.mean((pred[i] - gt[i])[m[i]] ** 2)) if m[i].any() else 0.0
                     for i in range(n)])
    back = per_image.read_csv(section.per_image_file)
    assert back["id"] == ids
    np.testing.assert_array_equal(back["masked_pixels"], m.sum(axis=(1, 2)))
    np.testing.assert_allclose(back["model_rmse"], rmse, rtol=1e-5, atol=1e-7)
    # the whole-frame columns: every pixel of valid ground truth (here all of them)
    np.testing.assert_allclose(back["model_whole_frame_rmse"],
                               np.sqrt(np.mean((pred - gt) ** 2, axis=(1, 2))), rtol=1e-5)
    whole = per_image_fn(pred, gt, mask)  # one call on the whole set, no batches
    for key in metrics.METRIC_NAMES:
        want = np.mean(np.asarray(whole[key], np.float64))  # the summary's float64 mean
        assert abs(back[f"model_{key}"].mean() - want) < 1e-6, key
        assert abs(section.summary["model"][key] - want) < 1e-6, key

    worst = sorted(range(n), key=lambda i: -rmse[i])[:k]
    assert [p.index for p in section.worst] == worst
    for rank, p in enumerate(section.worst, start=1):
        assert p.path.name == f"worst_{rank:02d}_scene{p.index}_D435_rmse{rmse[p.index]:.4f}.png"
        figure = visualize.error_map_figure(rgb[p.index], raw[p.index], pred[p.index],
                                            gt[p.index], mask[p.index], outputs.depth_range)
        np.testing.assert_array_equal(cv2.imread(str(p.path))[..., ::-1], figure)
    assert [p.path.name.split("_rmse")[0] for p in section.first] == \
        ["first_000_scene0_D435", "first_001_scene1_D435"]
    assert sorted(q.name for q in outputs.picture_dir.iterdir()) == \
        sorted(p.path.name for p in section.worst + list(section.first))
