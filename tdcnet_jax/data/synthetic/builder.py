"""The TFDS builder ``synthetic_transparent``: the TransCG reader over the generated scenes."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

from tdcnet_jax.data import files, transcg
from tdcnet_jax.data.synthetic import NAME


class SyntheticTransparent(transcg.TransCG):
    """TransCG-format builder over the scenes written by :func:`prepare` (its manual_dir)."""

    name = NAME
    DATASET = "synthetic_transparent"
    HOMEPAGE = ""
    DOWNLOAD_URL = ""
    CITATION = ""
    MANUAL_DOWNLOAD_INSTRUCTIONS = (
        "Nothing to download: `python -m tdcnet_jax.data.prepare --dataset synthetic "
        "--data_dir DST` generates the scenes into DST/synthetic_transparent/raw and builds "
        "the dataset from them.")
    # Every scene's median depth lies in ~0.4-1.2 m; wider bounds still catch a unit error.
    PLAUSIBLE_MEDIAN_DEPTH_M = (0.2, 3.0)

    @classmethod
    def missing_error(cls, root: pathlib.Path, missing: Sequence[os.PathLike | str],
                      note: str = "") -> files.DatasetNotFoundError:
        names = ", ".join(os.fspath(p) for p in missing)
        return files.DatasetNotFoundError(
            f"{NAME}: the generated scenes under {root} are incomplete; missing {names}"
            + (f" ({note})" if note else "") + "\nGenerate them with "
            "tdcnet_jax.data.synthetic.prepare(data_dir) or `python -m tdcnet_jax.data.prepare "
            "--dataset synthetic --data_dir DST`.")
