"""Dataset preparation: reads the user's download (or generates the synthetic scenes) and writes
TFDS ArrayRecords. ``ensure_prepared`` / ``ensure_datasets`` prepare what a config needs on first
use; the command (``tdcnet_jax.commands.prepare``) prepares one dataset:

    python -m tdcnet_jax.data.prepare --dataset transcg --manual_dir ~/data/transcg \\
        --data_dir ~/tensorflow_datasets [--config resized|native|all] [--splits train,test]
    python -m tdcnet_jax.data.prepare --dataset synthetic --data_dir DST [--num_scenes N --seed S]

Datasets: the real ones of ``data.DATASETS`` (transcg, cleargrasp, omniverse_object), and
synthetic (the built-in procedural scenes, ``tdcnet_jax.data.synthetic.prepare``). TFDS shows a
progress bar per split; a dataset already prepared under data_dir is left as it is (nothing is
read or written). A download that lacks some splits' folders is refused naming all of them;
``splits`` prepares only the named splits (the others are skipped, and the line says which).
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence
from typing import Any

from tdcnet_jax.data import (
    DATASETS,
    SYNTHETIC_DEFAULTS,
    builder_class,
    sources,
)
from tdcnet_jax.data.builder import CONFIG_NATIVE, CONFIG_RESIZED
from tdcnet_jax.errors import UserError

CONFIG_CHOICES = (CONFIG_RESIZED, CONFIG_NATIVE, "all")


class PreparationError(UserError):
    """A dataset the config needs is neither prepared nor given a download folder (the one-line
    message says where to download it and which flag to set)."""


def _configs(config: str) -> list[str]:
    if config not in CONFIG_CHOICES:
        raise UserError(f"config {config!r}: expected one of {CONFIG_CHOICES}")
    return [CONFIG_RESIZED, CONFIG_NATIVE] if config == "all" else [config]


def check_split_names(cls: Any, dataset: str, splits: Sequence[str] | None
                      ) -> tuple[str, ...] | None:
    """``splits`` as a tuple of the builder's split names (None: all), or PreparationError."""
    if splits is None:
        return None
    names = tuple(dict.fromkeys(s.strip() for s in splits if s.strip()))
    unknown = [s for s in names if s not in cls.SPLITS]
    if unknown or not names:
        what = (f"splits {','.join(unknown)}: {dataset} has no such split" if unknown else
                "splits: none given")
        raise PreparationError(f"{what}; its splits are {', '.join(cls.SPLITS)}")
    return names


def _written(dataset: str, name: str, builder: Any, splits: tuple[str, ...] | None) -> str:
    """The line that says which splits were written and which were skipped (and why)."""
    counts = {k: v.num_examples for k, v in builder.info.splits.items()}
    line = f"{dataset}/{name}: wrote {counts} to {builder.data_dir}"
    rest = [s for s in type(builder).SPLITS if s not in counts]
    not_asked = [s for s in rest if splits is not None and s not in splits]
    empty = [s for s in rest if s not in not_asked]
    skipped = [f"{', '.join(group)} ({why})" for group, why in
               ((not_asked, "not asked"), (empty, "no samples in the download")) if group]
    return line + (f"; skipped {'; '.join(skipped)}" if skipped else "")


def prepare(dataset: str, *, manual_dir: str | os.PathLike, data_dir: str | os.PathLike,
            config: str = CONFIG_RESIZED, num_threads: int | None = None,
            splits: Sequence[str] | None = None) -> list[pathlib.Path]:
    """Prepares ``dataset`` (each of ``config``'s builder configs); returns the dataset folders.

    splits: the builder's split names to prepare (None: every split with samples); the others
    are skipped, also when their folders are missing. Raises files.DatasetNotFoundError (naming
    everything missing and where to download it) when manual_dir lacks what the splits need,
    PreparationError for an unknown split; nothing is read when the data is already prepared.
    """
    import tensorflow_datasets as tfds  # noqa: PLC0415

    cls = builder_class(dataset)
    splits = check_split_names(cls, dataset, splits)
    data_dir = pathlib.Path(data_dir).expanduser()
    manual_dir = pathlib.Path(manual_dir).expanduser()
    prepared = []
    for name in _configs(config):
        builder = cls(config=name, data_dir=os.fspath(data_dir), num_threads=num_threads,
                      splits=splits)
        if builder.is_prepared():
            have = list(builder.info.splits)
            lacking = [s for s in splits or () if s not in have]
            if lacking:
                raise PreparationError(
                    f"{dataset}/{name}: prepared in {builder.data_dir} with splits "
                    f"{', '.join(have)}, without {', '.join(lacking)}; delete that folder to "
                    f"prepare it again with the splits you need")
            print(f"{dataset}/{name}: already prepared in {builder.data_dir} (splits "
                  f"{', '.join(have)}); nothing to do")
        else:
            cls.check_splits(manual_dir, splits)
            builder.download_and_prepare(
                download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(manual_dir)))
            print(_written(dataset, name, builder, splits))
        prepared.append(pathlib.Path(builder.data_dir))
    return prepared


def _get(config: Any, key: str, default: Any = None) -> Any:
    try:
        return config.get(key, default)
    except AttributeError:
        return getattr(config, key, default)


def synthetic_settings(*layers: Any) -> dict[str, Any]:
    """``ensure_prepared``'s synthetic_* keyword arguments: ``SYNTHETIC_DEFAULTS`` overlaid by
    each of ``layers`` in turn (``data.synthetic`` mappings; None and None values are skipped)."""
    merged = dict(SYNTHETIC_DEFAULTS)
    for layer in layers:
        merged.update({k: v for k, v in dict(layer or {}).items() if v is not None})
    return {"synthetic_scenes": int(merged["num_scenes"]), "synthetic_seed": int(merged["seed"]),
            "synthetic_sensors": str(merged["sensors"]),
            "synthetic_glass": str(merged.get("glass", SYNTHETIC_DEFAULTS["glass"]))}


def ensure_prepared(data_config: Any, specs: Sequence[str], *,
                    synthetic_scenes: int = SYNTHETIC_DEFAULTS["num_scenes"],
                    synthetic_seed: int = SYNTHETIC_DEFAULTS["seed"],
                    synthetic_sensors: str = SYNTHETIC_DEFAULTS["sensors"],
                    synthetic_glass: str = SYNTHETIC_DEFAULTS["glass"]) -> None:
    """Prepares what ``specs`` need and is not prepared under ``data_config.data_dir``.

    A generated dataset (the built-in ``synthetic_transparent``) is generated
    (``synthetic.prepare`` with synthetic_scenes, synthetic_seed, synthetic_sensors,
    synthetic_glass); one
    prepared already with other settings raises PreparationError naming the folder. A real
    dataset is prepared from ``data_config.manual_dir.<name>`` when that is set (the data layer's
    DatasetNotFoundError names what is missing and where to download it); when it is not set,
    PreparationError says where to download it and which flag to set.
    """
    data_dir = pathlib.Path(os.path.expanduser(str(data_config.data_dir)))
    store = sources.STORE_CONFIGS[bool(data_config.store_resized)]
    names = []
    for text in specs:
        names += [s.name for s in sources.parse_specs(text) if s.name not in names]
    for name in names:
        cls = builder_class(name)
        if DATASETS[name].generated:
            from tdcnet_jax.data import synthetic  # noqa: PLC0415 (TFDS is slow to import)

            # Also when it is prepared: prepare() then compares the folder's generator record
            # with these settings, so that scenes made with others are never used unnoticed.
            try:
                synthetic.prepare(data_dir, num_scenes=synthetic_scenes, seed=synthetic_seed,
                                  sensors=synthetic_sensors, glass=synthetic_glass,
                                  config=store)
            except ValueError as e:
                raise PreparationError(str(e)) from e
            continue
        if cls(config=store, data_dir=os.fspath(data_dir)).is_prepared():
            continue
        manual = str(_get(_get(data_config, "manual_dir", {}) or {}, name, "") or "")
        if not manual:
            raise PreparationError(
                f"dataset {name}/{store} is not prepared under {data_dir}: download "
                f"{cls.DATASET or name} from {cls.DOWNLOAD_URL}, extract it and pass "
                f"--config.data.manual_dir.{name}=DIR (it is then prepared on first use), or "
                f"run python -m tdcnet_jax.data.prepare --dataset {name} --manual_dir DIR "
                f"--data_dir {data_dir} --config {store}")
        prepare(name, manual_dir=manual, data_dir=data_dir, config=store)


def ensure_datasets(data_config: Any) -> None:
    """Prepares every dataset ``data_config`` (``config.data``) names, training and test sets,
    that is not prepared yet (``ensure_prepared``; process 0, the others wait)."""
    import jax  # noqa: PLC0415 (only multi-process runs need it)

    multi = jax.distributed.is_initialized()
    if not multi or jax.process_index() == 0:
        evals = sources.parse_eval_specs(data_config.eval)
        ensure_prepared(data_config, [data_config.train, *evals],
                        **synthetic_settings(_get(data_config, "synthetic", None)))
    if multi:
        from jax.experimental import multihost_utils  # noqa: PLC0415

        multihost_utils.sync_global_devices("datasets prepared")
