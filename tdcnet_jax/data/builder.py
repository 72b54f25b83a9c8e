"""What the three TFDS builders share: the example features, the configs, encoding, threading.

Each builder reads the user's download (TFDS ``manual_dir``) in its official layout and writes
ArrayRecord, so ``tfds.data_source(name, split=..., data_dir=...)`` gives random access without
TensorFlow: images reach TFDS as encoded PNG (or the source's JPEG) bytes, never as arrays.

Configs (``name/config``): ``resized`` (default) stores the deterministic model-size resize
(240 x 320: bilinear RGB rounded to uint8, nearest depth and masks), ``native`` the native
resolution. Stored example (H, W = stored size; H0, W0 = native size):

| key | feature | content |
|---|---|---|
| rgb | Image (H, W, 3) uint8 | R, G, B |
| depth, depth_gt | Image (H, W, 1) uint16 | units of depth_scale metres; 0 = missing |
| depth_scale | float32 | metres per unit, always 1/k for an integer k |
| mask | Image (H, W, 1) uint8 | 1 = transparent object |
| intrinsics | (3, 3) float32 | K at the stored size (K_native x (W/W0, H/H0)) |
| intrinsics_native | (3, 3) float32 | K at the native size |
| native_size | (2,) int32 | (H0, W0) that intrinsics_native refers to |
| scene, view, camera, source | text | ids; source = first file, relative to manual_dir |

Builders add their own keys (Omniverse: ``instance_map``, ``instance_transparent``).
"""

from __future__ import annotations

import abc
import collections
import concurrent.futures
import dataclasses
import inspect
import os
import pathlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import tensorflow_datasets as tfds  # noqa: E402
from etils import epath  # noqa: E402

from tdcnet_jax.data import files, preprocess  # noqa: E402

RESIZED_HW = (240, 320)
CONFIG_RESIZED = "resized"
CONFIG_NATIVE = "native"


@dataclasses.dataclass(eq=False)
class DepthConfig(tfds.core.BuilderConfig):
    """resize: (H, W) to store, or None for the native resolution."""

    resize: tuple[int, int] | None = None


def default_configs() -> list[DepthConfig]:
    return [
        DepthConfig(name=CONFIG_RESIZED, resize=RESIZED_HW,
                    description="deterministic model-size resize to 240 x 320"),
        DepthConfig(name=CONFIG_NATIVE, resize=None, description="native resolution"),
    ]


def encode_png(array: np.ndarray, *, rgb: bool = False) -> bytes:
    """(H, W) / (H, W, 1) uint8 or uint16, or (H, W, 3) R, G, B uint8 -> PNG bytes."""
    if rgb:
        array = cv2.cvtColor(np.ascontiguousarray(array), cv2.COLOR_RGB2BGR)
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(array),
                              [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"PNG encoding failed for an array {array.shape} {array.dtype}")
    return buffer.tobytes()


def common_features() -> dict[str, tfds.features.FeatureConnector]:
    image = tfds.features.Image
    return {
        "rgb": image(shape=(None, None, 3), dtype=np.uint8),
        "depth": image(shape=(None, None, 1), dtype=np.uint16, encoding_format="png"),
        "depth_gt": image(shape=(None, None, 1), dtype=np.uint16, encoding_format="png"),
        "depth_scale": tfds.features.Scalar(dtype=np.float32),
        "mask": image(shape=(None, None, 1), dtype=np.uint8, encoding_format="png"),
        "intrinsics": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
        "intrinsics_native": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
        "native_size": tfds.features.Tensor(shape=(2,), dtype=np.int32),
        "scene": tfds.features.Text(),
        "view": tfds.features.Text(),
        "camera": tfds.features.Text(),
        "source": tfds.features.Text(),
    }


def ordered_map(fn: Callable, items: Iterable, num_threads: int) -> Iterator:
    """``map(fn, items)`` on a thread pool, in order, with at most 4 x num_threads in flight.

    OpenCV and h5py release the GIL while decoding, so threads speed up preparation.
    """
    if num_threads <= 1:
        yield from map(fn, items)
        return
    with concurrent.futures.ThreadPoolExecutor(num_threads) as pool:
        pending = collections.deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 4 * num_threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


class DepthDatasetBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """Base of the dataset builders; subclasses set ``name`` and implement ``list_samples`` and
    ``load_example``.

    Class attributes a subclass may change: DATASET (readable name), HOMEPAGE, DOWNLOAD_URL,
    LAYOUT (the expected folder tree, for error messages), SPLITS, OPTIONAL_SPLITS,
    PLAUSIBLE_MEDIAN_DEPTH_M.

    Splits: ``splits=`` (a subset of SPLITS) makes the builder read and write only those; by
    default every split with samples is written. A download that lacks what a split needs
    (``missing_by_split``) is refused naming all of it, unless the split is left out or optional.
    """

    VERSION = tfds.core.Version("1.0.0")
    RELEASE_NOTES = {"1.0.0": "First release."}
    BUILDER_CONFIGS = default_configs()
    DEFAULT_CONFIG_NAME = CONFIG_RESIZED
    DATASET = ""
    HOMEPAGE = ""
    DOWNLOAD_URL = ""
    LAYOUT = ""
    CITATION = ""
    SPLITS: tuple[str, ...] = ()
    # Splits whose folders a complete download may lack (they are then not written).
    OPTIONAL_SPLITS: tuple[str, ...] = ()
    # The median valid GT depth of any real frame of the dataset lies in this range (metres).
    PLAUSIBLE_MEDIAN_DEPTH_M = (0.1, 5.0)

    @tfds.core.utils.classproperty
    @classmethod
    def code_path(cls) -> epath.Path:
        # TFDS 4.9.10 reaches for the importlib_resources backport here (Python < 3.9 only).
        return epath.Path(inspect.getfile(cls))

    def __init__(self, *, num_threads: int | None = None, file_format: str = "array_record",
                 splits: Sequence[str] | None = None, **kwargs: Any):
        super().__init__(file_format=file_format, **kwargs)
        self._num_threads = int(num_threads or min(8, os.cpu_count() or 1))
        self.splits = None if splits is None else tuple(splits)

    @classmethod
    def manual_instructions(cls) -> str:
        return (f"Download {cls.DATASET} from {cls.DOWNLOAD_URL} and extract it so that:\n"
                f"{cls.LAYOUT}")

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.DOWNLOAD_URL and "MANUAL_DOWNLOAD_INSTRUCTIONS" not in cls.__dict__:
            cls.MANUAL_DOWNLOAD_INSTRUCTIONS = cls.manual_instructions()

    def _extra_features(self) -> dict[str, tfds.features.FeatureConnector]:
        return {}

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description=f"{self.DATASET} for transparent-object depth completion (TDCNet).",
            features=tfds.features.FeaturesDict({**common_features(), **self._extra_features()}),
            homepage=self.HOMEPAGE,
            citation=self.CITATION,
            disable_shuffling=True,  # keep the official sample order (eval order, val slices)
        )

    # -- the parts a dataset implements

    @classmethod
    @abc.abstractmethod
    def check_layout(cls, root: pathlib.Path) -> None:
        """Raises files.DatasetNotFoundError naming what every split needs and ``root`` lacks."""

    @classmethod
    def missing_by_split(cls, root: pathlib.Path) -> dict[str, list[pathlib.Path]]:
        """{split: the folders and files it needs that ``root`` lacks}, for the splits that lack
        something; {} where the splits share what check_layout checks."""
        return {}

    @classmethod
    @abc.abstractmethod
    def list_samples(cls, root: pathlib.Path,
                     splits: Sequence[str] | None = None) -> dict[str, list]:
        """{split: [item]} in the official order; items are whatever ``load_example`` takes.
        ``splits``: list at least these (None: all); the others need not be read."""

    # -- which splits to prepare

    @classmethod
    def check_splits(cls, root: pathlib.Path, splits: Sequence[str] | None = None) -> None:
        """check_layout, then files.DatasetNotFoundError naming everything that ``splits``
        (None: every split but the optional ones) need and ``root`` lacks, in one message."""
        root = pathlib.Path(root)
        cls.check_layout(root)
        lacking = cls.missing_by_split(root)
        wanted = (list(splits) if splits is not None else
                  [s for s in cls.SPLITS if s not in cls.OPTIONAL_SPLITS])
        bad = [s for s in wanted if lacking.get(s)]
        if not bad:
            return
        complete = [s for s in cls.SPLITS if not lacking.get(s)]
        note = f"split{'s' if len(bad) > 1 else ''} {', '.join(bad)}"
        if complete:
            note += (f"; prepare the complete split{'s' if len(complete) > 1 else ''} alone "
                     f"with --splits {','.join(complete)}")
        raise cls.missing_error(root, [p for s in bad for p in lacking[s]], note)

    @classmethod
    def missing_error(cls, root: pathlib.Path, missing: Sequence[os.PathLike | str],
                      note: str = "") -> files.DatasetNotFoundError:
        """The error naming ``missing`` (and ``note``) in its first line, then the download."""
        return files.DatasetNotFoundError(files.missing_message(
            cls.DATASET, missing, root, cls.DOWNLOAD_URL, cls.LAYOUT, note))

    @abc.abstractmethod
    def load_example(self, root: pathlib.Path, item: Any) -> tuple[str, dict]:
        """(unique key, example dict of encoded features)."""

    # -- TFDS hooks

    def _split_generators(self, dl_manager: tfds.download.DownloadManager):
        root = pathlib.Path(os.fspath(dl_manager.manual_dir))
        self.check_splits(root, self.splits)
        samples = self.list_samples(root, self.splits)
        # TFDS writes the splits returned here. It cannot write an empty split; a small dataset
        # may simply not have one.
        return {split: self._generate_examples(root, items) for split, items in samples.items()
                if items and (self.splits is None or split in self.splits)}

    def _generate_examples(self, root: pathlib.Path, items: list):
        yield from ordered_map(lambda item: self.load_example(root, item), items,
                               self._num_threads)

    # -- helpers for load_example

    @property
    def stored_hw(self) -> tuple[int, int] | None:
        return self.builder_config.resize

    def check_depth(self, depth_m: np.ndarray, path: os.PathLike | str, unit: str) -> None:
        files.check_depth_unit(depth_m, path, unit=unit,
                               plausible_median_m=self.PLAUSIBLE_MEDIAN_DEPTH_M)

    def finish_example(self, *, rgb: np.ndarray, depth: np.ndarray, depth_gt: np.ndarray,
                       depth_scale: float, mask: np.ndarray, k_native: np.ndarray,
                       native_hw: tuple[int, int], ids: dict[str, str],
                       rgb_bytes: bytes | None = None, extra: dict | None = None) -> dict:
        """Resizes (resized config) and encodes one example.

        rgb: (H0, W0, 3) uint8 R, G, B. depth, depth_gt: (H0', W0') uint16 units. mask: bool.
        rgb_bytes: the source file's PNG/JPEG bytes, stored as is at native resolution.
        """
        hw = self.stored_hw
        if hw is not None:
            rgb = preprocess.resize_rgb_uint8(rgb, hw)
            depth = preprocess.resize_nearest(depth, hw)
            depth_gt = preprocess.resize_nearest(depth_gt, hw)
            mask = preprocess.resize_nearest(mask, hw)
            rgb_bytes = None
        k_stored = preprocess.scale_intrinsics(k_native, native_hw, rgb.shape[:2], "geometric")
        example = {
            "rgb": rgb_bytes if rgb_bytes is not None else encode_png(rgb, rgb=True),
            "depth": encode_png(depth),
            "depth_gt": encode_png(depth_gt),
            "depth_scale": np.float32(depth_scale),
            "mask": encode_png(mask.astype(np.uint8)),
            "intrinsics": k_stored,
            "intrinsics_native": np.asarray(k_native, np.float32),
            "native_size": np.asarray(native_hw, np.int32),
            **ids,
        }
        example.update(extra or {})
        return example
