"""``report.html``: one page per evaluation, opened from disk (no server), images linked relatively.

    sections = [report.SetSection(name="transcg:test", num_images=n, summary=results[spec],
                                  rmse={"model": ..., "raw_depth": ..., ...},
                                  per_image_file=out_dir / "per_image_transcg_test.csv",
                                  worst=[report.Picture(path, index, sample_id, rmse), ...],
                                  first=[...])]
    report.write_report(out_dir / "report.html", sections, method_labels=..., columns=...)

Per test set the page shows the summary tables (the model, predict's output and the two
baselines; over the transparent pixels, the paper's, and over every valid pixel, the whole
frame, where the summary has ``<method>_whole_frame`` entries), a histogram of per-image RMSE
of the methods (``rmse_histogram``), links to the per-image CSV, and
the error-map pictures of the worst frames by RMSE and of the first frames, each captioned with
its sample id and RMSE. Every link is a path relative to the page's folder, so the folder can
be moved or copied as a whole.

The histogram is drawn by matplotlib, an optional extra (``pip install tdcnet_jax[report]``):
axes, ticks and a legend done by a well-kept library. Without it the page says how to get the
histogram and keeps everything else.
"""

from __future__ import annotations

import dataclasses
import html
import os
import pathlib
import urllib.parse
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tdcnet_jax.evaluation.metrics import WHOLE_FRAME

REPORT_FILE = "report.html"
HISTOGRAM_COLOURS = ("#d62728", "#7f7f7f", "#1f77b4")  # model, raw depth, inpainted
MATPLOTLIB_MISSING = ("the RMSE histogram needs matplotlib: pip install 'tdcnet_jax[report]' "
                      "(or pip install matplotlib)")


@dataclasses.dataclass
class Picture:
    """An error-map picture of one test frame: the file, its position in the test set, its
    sample id and the model's RMSE on it (metres)."""

    path: pathlib.Path
    index: int
    sample_id: str
    rmse: float


@dataclasses.dataclass
class SetSection:
    """What the page shows for one test set.

    summary: {method: {metric: value}} (the summary table's numbers); rmse: {method: (N,)}
    per-image RMSE in metres; per_image_file: the per-image CSV; histogram: the histogram PNG
    (None: not drawn); worst / first: the pictures of the highest-RMSE and of the first
    frames.
    """

    name: str
    num_images: int
    summary: Mapping[str, Mapping[str, float]]
    rmse: Mapping[str, Any]
    per_image_file: pathlib.Path | None = None
    histogram: pathlib.Path | None = None
    worst: Sequence[Picture] = ()
    first: Sequence[Picture] = ()


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401, PLC0415
    except ImportError:
        return False
    return True


def rmse_histogram(path: str | os.PathLike, rmse: Mapping[str, Any],
                   labels: Mapping[str, str] | None = None, title: str = "",
                   bins: int = 30) -> pathlib.Path | None:
    """Per-image RMSE histograms of several methods on one pair of axes, as a PNG.

    rmse: {method: (N,) metres}; one step outline per method over shared bins (NaN and inf
    values are left out). Returns the path, or None when matplotlib is not installed.
    """
    if not have_matplotlib():
        return None
    from matplotlib.figure import Figure  # noqa: PLC0415 (optional; no pyplot state)

    path = pathlib.Path(path)
    values = {m: np.asarray(v, np.float64).reshape(-1) for m, v in rmse.items()}
    finite = np.concatenate([v[np.isfinite(v)] for v in values.values()] or [np.zeros(0)])
    hi = float(finite.max()) if finite.size else 1.0
    edges = np.linspace(0.0, hi if hi > 0 else 1.0, bins + 1)
    fig = Figure(figsize=(7.0, 3.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    for i, (method, v) in enumerate(values.items()):
        v = v[np.isfinite(v)]
        label = (labels or {}).get(method, method)
        ax.hist(v, bins=edges, histtype="step", linewidth=1.8,
                color=HISTOGRAM_COLOURS[i % len(HISTOGRAM_COLOURS)],
                label=f"{label} (mean {v.mean():.4f} m)" if v.size else label)
    ax.set_xlabel("per-image RMSE (m)")
    ax.set_ylabel("images")
    if title:
        ax.set_title(title)
    ax.legend(frameon=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def _href(target: pathlib.Path, base: pathlib.Path) -> str:
    """``target`` relative to the folder ``base``, URL-quoted with forward slashes."""
    rel = os.path.relpath(os.path.abspath(target), os.path.abspath(base))
    return urllib.parse.quote(pathlib.Path(rel).as_posix())


def _table(section: SetSection, method_labels: Mapping[str, str],
           columns: Sequence[tuple[str, str, str]], suffix: str = "",
           heading: str = "method") -> list[str]:
    rows = [(f"{m}{suffix}", label) for m, label in method_labels.items()
            if f"{m}{suffix}" in section.summary]
    if not rows:
        return []
    lines = ["<table>", f"<thead><tr><th>{html.escape(heading)}</th>"
             + "".join(f"<th>{html.escape(title)}</th>" for title, _, _ in columns)
             + "</tr></thead>", "<tbody>"]
    for method, label in rows:
        values = section.summary[method]
        cells = "".join(f"<td>{html.escape(fmt.format(float(values[key])).strip())}</td>"
                        for _, key, fmt in columns)
        lines.append(f"<tr><th>{html.escape(label)}</th>{cells}</tr>")
    lines += ["</tbody>", "</table>"]
    return lines


def _pictures(pictures: Sequence[Picture], base: pathlib.Path, heading: str,
              rank: bool) -> list[str]:
    if not pictures:
        return []
    lines = [f"<h3>{html.escape(heading)}</h3>"]
    for i, p in enumerate(pictures):
        caption = (f"{'#' + str(i + 1) + ': ' if rank else ''}frame {p.index}"
                   f"{', id ' + p.sample_id if p.sample_id else ''}, RMSE {p.rmse:.4f} m")
        href = _href(p.path, base)
        lines.append(f'<figure><a href="{href}"><img src="{href}" alt="{html.escape(caption)}">'
                     f"</a><figcaption>{html.escape(caption)}</figcaption></figure>")
    return lines


STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 110em; }
h1 { font-size: 1.5em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: 0.6em 0; }
th, td { padding: 0.25em 0.8em; text-align: right; border-bottom: 1px solid #ddd; }
th:first-child { text-align: left; }
tbody tr:first-child { font-weight: bold; }
figure { margin: 0.4em 0 1em 0; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; }
.meta { color: #555; font-size: 0.9em; }
"""


def render_report(sections: Sequence[SetSection], base: str | os.PathLike, *,
                  method_labels: Mapping[str, str],
                  columns: Sequence[tuple[str, str, str]],
                  metadata: Mapping[str, Any] | None = None,
                  title: str = "TDCNet evaluation", note: str | None = None) -> str:
    """The page's HTML text; links are made relative to the folder ``base``.

    method_labels: {method: label} in table order (the model first); columns: (title, metric,
    format) per table column (``evaluation.TABLE_COLUMNS``); metadata: shown above the tables
    (checkpoint, step, protocol, ...; None values left out); note: a line under each table
    (units, protocol).
    """
    base = pathlib.Path(base)
    lines = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             f"<title>{html.escape(title)}</title>", f"<style>{STYLE}</style>", "</head>",
             "<body>", f"<h1>{html.escape(title)}</h1>"]
    meta = [(k, v) for k, v in (metadata or {}).items() if v is not None]
    if meta:
        lines.append('<p class="meta">' + "<br>".join(
            f"{html.escape(str(k))}: {html.escape(str(v))}" for k, v in meta) + "</p>")
    for section in sections:
        lines.append(f"<h2>{html.escape(section.name)} ({section.num_images} images)</h2>")
        lines += _table(section, method_labels, columns, heading="transparent pixels")
        lines += _table(section, method_labels, columns, suffix=f"_{WHOLE_FRAME}",
                        heading="every valid pixel")
        if note:
            lines.append(f'<p class="meta">{html.escape(note)}</p>')
        if section.per_image_file is not None:
            lines.append(f'<p>Per-image metrics of every frame: <a href="'
                         f'{_href(section.per_image_file, base)}">'
                         f"{html.escape(section.per_image_file.name)}</a></p>")
        if section.histogram is not None:
            alt = f"histogram of per-image RMSE on {section.name}"
            lines.append(f'<figure><img src="{_href(section.histogram, base)}" '
                         f'alt="{html.escape(alt)}"></figure>')
        else:
            lines.append(f'<p class="meta">{html.escape(MATPLOTLIB_MISSING)}</p>')
        lines += _pictures(section.worst, base,
                           f"The {len(section.worst)} frames of highest RMSE", rank=True)
        lines += _pictures(section.first, base, f"The first {len(section.first)} frames",
                           rank=False)
    lines += ["</body>", "</html>", ""]
    return "\n".join(lines)


def write_report(path: str | os.PathLike, sections: Sequence[SetSection], **kwargs: Any
                 ) -> pathlib.Path:
    """Writes ``render_report(sections, path's folder, **kwargs)`` to ``path``; returns it."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(render_report(sections, path.parent, **kwargs), encoding="utf-8")
    tmp.replace(path)
    return path
