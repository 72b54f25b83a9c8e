"""Checkpoint integrity: every step a kill or a full disk can damage is found before use.

A save is complete or invisible: orbax writes each step into a temporary folder and renames it
when every item is written (``AtomicRenameTemporaryPath``, its default on local disks). A step
damaged afterwards (a file cut short by a full disk, an item folder deleted, the folder emptied, a
truncated ``_METADATA``) is found by ``checkpoint_damage``, which parses every metadata file and
reads every stored value. Training sets a damaged newest step aside (renamed ``<step>.damaged``,
never deleted) and resumes from the newest good one; ``model_files.resolve`` (evaluate, predict)
skips it, saying so, and refuses a damaged single checkpoint.
"""

from __future__ import annotations

import json
import pathlib
import sys
import weakref  # noqa: F401

import orbax.checkpoint as ocp  # noqa: F401

MODEL_ITEM = "model"
CONFIG_ITEM = "config"
METRICS_ITEM = "metrics"  # orbax's item of the metrics a step was saved with (JSON)
VAL_METRIC = "val_rmse"  # the validation RMSE an epoch's step is saved with (selection)

DAMAGED_SUFFIX = ".damaged"
STEP_METADATA = "_CHECKPOINT_METADATA"
_ARRAY_ITEMS = ("model", "train")  # StandardSave items (OCDBT arrays); the others are JSON


def step_numbers(directory: pathlib.Path) -> list[int]:
    """The numbered step folders in ``directory``, ascending."""
    return sorted(int(p.name) for p in pathlib.Path(directory).iterdir()
                  if p.name.isdigit() and p.is_dir())


def step_metric(directory: pathlib.Path, name: str = VAL_METRIC) -> float | None:
    """The metric ``name`` a step folder was saved with (``<step>/metrics/metrics``), or None
    when it has none (a mid-epoch step, a converted checkpoint) or it cannot be read."""
    try:
        value = json.loads((pathlib.Path(directory) / METRICS_ITEM / METRICS_ITEM).read_bytes())
        value = float(value[name])
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return value if value == value and abs(value) != float("inf") else None


def _json_damage(path: pathlib.Path, relative: str) -> str | None:
    if not path.is_file():
        return f"{relative} is missing"
    try:
        json.loads(path.read_bytes())
    except (ValueError, OSError) as e:
        return f"{relative} is cut short or garbled (not valid JSON: {e})"
    return None


def _array_damage(item: pathlib.Path, relative: str) -> str | None:
    """Reads every value of an OCDBT item (what a restore reads), outside asyncio."""
    import tensorstore as ts

    problem = _json_damage(item / "_METADATA", f"{relative}/_METADATA")
    if problem:
        return problem
    if not (item / "manifest.ocdbt").is_file():
        return f"{relative}/manifest.ocdbt is missing"
    try:
        store = ts.KvStore.open({"driver": "ocdbt", "base": f"file://{item}/"}).result()
        reads = [store.read(key) for key in store.list().result()]
        for read in reads:
            read.result()
    except Exception as e:  # tensorstore reports every storage problem as ValueError et al.
        message = str(e).splitlines()[0]
        sizes = [p for p in item.rglob("*") if p.is_file() and
                 f"value of size {p.stat().st_size}" in message]
        where = f"{sizes[0].relative_to(item.parent)} is cut short" if sizes else \
            "its stored arrays cannot be read"
        return f"{where} ({message})"
    return None


def checkpoint_damage(directory: str | pathlib.Path,
                      items: tuple[str, ...] = (MODEL_ITEM, CONFIG_ITEM)) -> str | None:
    """Why the checkpoint folder cannot be restored (``items`` of it), or None when intact."""
    directory = pathlib.Path(directory)
    try:
        if not any(directory.iterdir()):
            return "the folder is empty"
    except OSError as e:
        return f"the folder cannot be listed ({e})"
    problem = _json_damage(directory / STEP_METADATA, STEP_METADATA)
    if problem:
        return problem
    for item in items:
        folder = directory / item
        if not folder.is_dir():
            return f"its item folder '{item}/' is missing"
        problem = (_array_damage(folder, item) if item in _ARRAY_ITEMS
                   else _json_damage(folder / "metadata", f"{item}/metadata"))
        if problem:
            return problem
    return None


_DAMAGE_CACHE: dict[tuple, str | None] = {}


def _cached_damage(directory: pathlib.Path) -> str | None:
    """``checkpoint_damage`` of the model items, read once per content (``resolve`` runs several
    times per command)."""
    try:
        key = (directory, tuple(sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns)
                                       for p in directory.rglob("*"))))
    except OSError:
        return checkpoint_damage(directory)
    if key not in _DAMAGE_CACHE:
        _DAMAGE_CACHE[key] = checkpoint_damage(directory)
    return _DAMAGE_CACHE[key]


def set_aside(directory: pathlib.Path) -> pathlib.Path:
    """Renames a damaged step folder to ``<step>.damaged`` (``.damaged-2``, ... if taken)."""
    target = directory.with_name(directory.name + DAMAGED_SUFFIX)
    n = 1
    while target.exists():
        n += 1
        target = directory.with_name(f"{directory.name}{DAMAGED_SUFFIX}-{n}")
    directory.rename(target)
    return target


def set_aside_damaged_steps(directory: pathlib.Path, items: tuple[str, ...]) -> list[dict]:
    """Sets aside damaged step folders, newest first, until an intact one (or none) is left.

    Prints one line per folder; returns [{"step", "reason", "moved_to"}].
    """
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    done, good = [], None
    for step in reversed(step_numbers(directory)):
        reason = checkpoint_damage(directory / str(step), items)
        if reason is None:
            good = step
            break
        done.append({"step": step, "reason": reason, "moved_to": set_aside(directory / str(step))})
    after = (f"resuming from step {good}, the newest good one" if good is not None
             else "no good checkpoint left: training starts from the beginning")
    for d in done:
        print(f"warning: checkpoint step folder {directory / str(d['step'])} is damaged "
              f"({d['reason']}); set aside as {d['moved_to'].name}; {after}",
              file=sys.stderr, flush=True)
    return done
