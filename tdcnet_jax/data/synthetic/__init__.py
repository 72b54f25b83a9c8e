"""The built-in dataset ``synthetic_transparent``: procedural transparent-object RGB-D scenes.

Nothing to download: :func:`prepare` renders seeded table-top scenes (``scenes``: layouts and
the generator; ``render``: exact ray casting and shading; ``sensor``: what a D435 / L515
records) into ``DST/synthetic_transparent/raw`` in the TransCG layout (docs/datasets.md, written
by ``tdcnet_jax.data.layouts``), then reads them with the TransCG builder's code (``builder``) as
the TFDS dataset ``synthetic_transparent`` (same features, units, sample order and intrinsics as
``transcg``), so the real TransCG path is what gets exercised::

    python -m tdcnet_jax.data.prepare --dataset synthetic --data_dir DST [--num_scenes N --seed S]

What is in a sample (details in the three modules):
- a textured table under a camera with D435- or L515-like intrinsics (1280 x 720 reference,
  rays cast on the 240 x 320 grid the model uses, see ``scenes``), 0.45-0.8 m away,
  tilted 0-40 degrees; 3-7 boxes, cylinders and spheres, 1-3 of them transparent;
- ``depth_gt``: exact ray-cast z-depth of the first surface, glass included; ``mask``: exactly
  the pixels whose first surface is a transparent object;
- ``rgb``: Lambert + Phong shading with shadows and varied textures on opaque surfaces; through
  glass, the background refracted (Snell, in and out of the solid), Fresnel reflections, specular
  highlights and bright edges;
- ``depth``: sensor noise growing with distance, edge dropouts; over glass, holes on at least
  half of each object's pixels and the background's (wrong) depth elsewhere (``glass="holes"``,
  what the real datasets' stereo cameras do). Other failure kinds for every sensor of a run
  (``prepare(glass=...)``, ``python -m tdcnet_jax.data.prepare --dataset synthetic --glass K``,
  ``config.data.synthetic.glass``; ``sensor.GLASS_KINDS``): ``see_through`` (the background's
  depth over the whole object, as time-of-flight cameras read clear glass), ``refracted`` (that
  depth lengthened by a few per cent, and a band around the object by half as much) and
  ``partial`` (in blobs: the glass's own surface, the background, or nothing).
The transparent objects' true depth is thus absent from the input depth but inferable from the
RGB (edges, highlights, distortion) and from context (objects rest on the table, whose depth the
sensor reads around them).

Splits: ``train`` and ``test`` (20 % of the scenes), drawn from disjoint seed sequences. The
defaults (``tdcnet_jax.data.SYNTHETIC_DEFAULTS``: 300 scenes, seed 0) x 1 perspective x 2
cameras give 480 train and 120 test samples, less the views with too little glass in sight.
Importing this package (or its generator modules) does not import TFDS; :func:`prepare` and
``builder`` do.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
from collections.abc import Sequence

from tdcnet_jax.data import SYNTHETIC_DEFAULTS
from tdcnet_jax.errors import UserError

NAME = "synthetic_transparent"
RAW_FOLDER = "raw"  # DST/synthetic_transparent/raw: the generated TransCG-layout scenes
GENERATOR_FILE = "generator.json"  # DST/synthetic_transparent/generator.json: what was made


def dataset_folder(data_dir: str | os.PathLike) -> pathlib.Path:
    """DST/synthetic_transparent: holds the TFDS configs, ``raw/`` and ``generator.json``."""
    return pathlib.Path(data_dir).expanduser() / NAME


def prepare(data_dir: str | os.PathLike, num_scenes: int = SYNTHETIC_DEFAULTS["num_scenes"],
            seed: int = SYNTHETIC_DEFAULTS["seed"], *, perspectives: int = 1,
            sensors: Sequence[str] | str | None = None, glass: str | None = None,
            config: str = "resized", keep_raw: bool = False, workers: int | None = None,
            num_threads: int | None = None) -> pathlib.Path:
    """Generates the scenes and prepares the TFDS dataset ``synthetic_transparent``.

    Args:
      data_dir: the TFDS folder (DST); the dataset lands in DST/synthetic_transparent/.
      num_scenes, seed, perspectives: what to generate (see ``GeneratorConfig``); the same
        values give the same bytes.
      sensors: the sensor models that record each view ("D435", "L515"; a list or a
        comma-separated text; default both).
      glass: what the sensors read over the glass (``sensor.GLASS_KINDS``; default "holes").
      config: the builder config, "resized" (240 x 320, default) or "native" (1280 x 720).
      keep_raw: keep DST/synthetic_transparent/raw (about 0.8 MB per scene) after the build;
        by default it is deleted, and regenerated if another config is prepared later.
      workers: generator processes (default: the available cores, at most 8).
      num_threads: the builder's decoding threads.
    Returns:
      The prepared builder's data folder. If the dataset is already prepared with the same
      generator arguments nothing is done; with other arguments a ValueError says so.
    """
    import tensorflow_datasets as tfds  # noqa: PLC0415

    from tdcnet_jax.data.synthetic.builder import SyntheticTransparent  # noqa: PLC0415 (TFDS)
    from tdcnet_jax.data.synthetic.scenes import GeneratorConfig, generate_raw  # noqa: PLC0415

    if isinstance(sensors, str):
        sensors = [v.strip() for v in sensors.split(",") if v.strip()]
    extra = {"sensors": tuple(sensors)} if sensors else {}
    if glass:
        extra["glass"] = str(glass)
    gen = GeneratorConfig(num_scenes=num_scenes, seed=seed, perspectives=perspectives, **extra)
    folder = dataset_folder(data_dir)
    record = folder / GENERATOR_FILE
    builder = SyntheticTransparent(config=config, data_dir=os.fspath(folder.parent),
                                   num_threads=num_threads)
    previous = json.loads(record.read_text()) if record.is_file() else None
    if previous is not None and previous != gen.to_json():
        raise UserError(f"{folder} holds {NAME} generated with {previous}, not "
                         f"{gen.to_json()}; use another data_dir or delete {folder}")
    if builder.is_prepared():
        print(f"{NAME}/{config}: already prepared in {builder.data_dir}; nothing to do")
        return pathlib.Path(builder.data_dir)
    raw = folder / RAW_FOLDER
    generate_raw(raw, gen, workers=workers)
    builder.download_and_prepare(
        download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(raw)))
    record.write_text(json.dumps(gen.to_json(), indent=2))
    if not keep_raw:
        shutil.rmtree(raw)
    splits = {k: v.num_examples for k, v in builder.info.splits.items()}
    print(f"{NAME}/{config}: wrote {splits} to {builder.data_dir}")
    return pathlib.Path(builder.data_dir)
