"""Plain helpers shared by several test files (pytest fixtures are in conftest.py).

Test files import from here, never from each other. Subprocesses started by the tests import
from here too (with ``tests/`` on their path), as does ``tests/fault_corpus.py``: nothing here
depends on pytest or conftest, and the package's modules are imported where they are used.
"""

from __future__ import annotations

import html.parser
import pathlib
import shutil
import urllib.parse
import zipfile

import cv2
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct as flax_struct
from flax import traverse_util

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------ the tiny model

# The tests' tiny model (create_model keywords): one window of 4x4, one block per stage, 16
# decoder features. Files add only what they change: ``dict(TINY_MODEL, stem_features=8)``.
TINY_MODEL = dict(embed_dim=8, depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1), window_size=4,
                  decoder_features=16)

# The built-in synthetic data set the train.py runs read (conftest's ``synthetic_tfds``).
SYNTHETIC_SCENES, SYNTHETIC_SEED = 8, 3


def tiny_train_args(data_dir) -> list[str]:
    """train.py's arguments for the smoke-run variant of the main job (configs/synthetic.py's
    VARIANTS["tiny"]) on the synthetic data set under ``data_dir``."""
    return ["--config", f"{REPO_ROOT / 'configs' / 'synthetic.py'}:tiny",
            f"--config.data.data_dir={data_dir}",
            f"--config.data.synthetic.num_scenes={SYNTHETIC_SCENES}",
            f"--config.data.synthetic.seed={SYNTHETIC_SEED}"]


# ----------------------------------------------------------------------- random weights
# (No compiled init: its random-number code is slow to compile on CPU.)


def initial_variables(abstract, seed: int) -> dict:
    """Values of flax's kind for each leaf of ``jax.eval_shape(model.init, ...)``: kernels
    N(0, 1/fan_in), relative-position tables N(0, 0.02^2), norm scales 1, biases 0, running
    mean 0 and variance 1 (jax arrays)."""
    rng = np.random.default_rng(seed)
    out = {}
    for path, leaf in traverse_util.flatten_dict(abstract).items():
        name, shape = path[-1], leaf.shape
        if name == "kernel":
            value = rng.normal(size=shape) / np.sqrt(np.prod(shape[:-1]))
        elif name == "relative_position_bias_table":
            value = 0.02 * rng.normal(size=shape)
        elif name in ("scale", "var"):
            value = np.ones(shape)
        else:
            value = np.zeros(shape)
        out[path] = jnp.asarray(value, leaf.dtype)
    return traverse_util.unflatten_dict(out)


def perturbed_variables(model, seed: int = 0) -> dict:
    """Random float32 weights of ``model``'s shapes with every leaf away from its initial value:
    kernels N(0, 1/fan_in), running variances U(0.5, 1.5), norm scales 1 + N(0, 0.1^2), every
    other leaf (biases, means, tables) N(0, 0.05^2) (numpy arrays)."""
    from tdcnet_jax.models import abstract_variables

    rng = np.random.default_rng(seed)
    flat = traverse_util.flatten_dict(abstract_variables(model))
    out = {}
    for path, leaf in flat.items():
        shape, name = leaf.shape, path[-1]
        if name == "var":
            value = rng.uniform(0.5, 1.5, shape)
        elif name == "scale":
            value = 1.0 + 0.1 * rng.standard_normal(shape)
        elif name == "kernel":
            value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[:-1]))
        else:
            value = 0.05 * rng.standard_normal(shape)
        out[path] = np.asarray(value, np.float32)
    return traverse_util.unflatten_dict(out)


# ---------------------------------------------------------------------- tiny checkpoint

TINY_CKPT_HW = (48, 64)  # the tiny checkpoint's input size
TINY_CKPT_DEPTH_MAX = 2.0  # metres: its trained range is [0, 2]


def save_tiny_checkpoint(path: pathlib.Path, *, depth_max: float = TINY_CKPT_DEPTH_MAX,
                         seed: int = 0, data: dict | None = None, **config) -> pathlib.Path:
    """A model checkpoint at ``path``: ``dict(TINY_MODEL, stem_features=8, resnet_blocks=(1, 1,
    1, 1))`` with ``perturbed_variables(model, seed)``, input TINY_CKPT_HW, depth range
    [0, depth_max], depth_norm 1. ``data`` adds to the config's data fields, ``config`` to its
    top level. (conftest's ``tiny_checkpoint`` is the one with the defaults.)"""
    from tdcnet_jax import checkpoints
    from tdcnet_jax.models import create_model, model_config_dict

    model = create_model(**TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1))
    full = {"model": model_config_dict(model),
            "data": {"image_size": list(TINY_CKPT_HW), "depth_min": 0.0, "depth_max": depth_max,
                     "depth_norm": 1.0, **(data or {})},
            **config}
    return checkpoints.save_model(path, perturbed_variables(model, seed), full)


# ------------------------------------------------------------------------------- frames

K_NATIVE = np.array([[100.0, 0, 59.5], [0, 101.0, 44.5], [0, 0, 1]])  # for 90 x 120 frames


def synthetic_frame(seed: int, hw=(90, 120)) -> dict:
    """A rendered D435 view: rgb (H, W, 3) uint8, depth (H, W) uint16 mm, mask (H, W) bool."""
    from tdcnet_jax.data.synthetic import scenes as synthetic_scenes
    from tdcnet_jax.data.synthetic import sensor as synthetic_sensor

    rng = np.random.default_rng(seed)
    scene = synthetic_scenes.sample_scene(rng)
    rig = synthetic_scenes.sample_rig_pose(rng, scene)
    view = synthetic_scenes.view_arrays(scene, rig, synthetic_sensor.D435, rng, hw)
    assert synthetic_sensor.D435.depth_scale == 1000.0  # PNG units per metre: millimetres
    return {"rgb": view["rgb"], "depth": view["depth"], "mask": view["mask"] > 0}


def write_rgb(path: pathlib.Path, rgb: np.ndarray) -> pathlib.Path:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))  # files are B, G, R
    return path


def write_gray(path: pathlib.Path, image: np.ndarray) -> pathlib.Path:
    assert cv2.imwrite(str(path), image)
    return path


def cv2_inpainted(depth, mask):
    """The inpainting baseline written directly with OpenCV (the tests' reference for
    ``evaluation.inpaint_batch``): (B, H, W) metres, holes = no depth or transparent mask."""
    out = []
    for d, m in zip(depth, mask):
        hole = (d <= 0) | m
        filled = cv2.inpaint(np.where(hole, 0, d).astype(np.float32), hole.astype(np.uint8), 5,
                             cv2.INPAINT_NS)
        out.append(np.where(hole, filled, d))
    return np.stack(out)


# ------------------------------------------------------------------------------ ROS bags
# Written with rosbags (the test extra installs it; imported where used).

BAG_H, BAG_W = 12, 16
BAG_K = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])


def bag_frames(n=3):
    """The (rgb uint8, depth uint16 mm) frames ``write_bag`` writes."""
    out = []
    for i in range(n):
        rng = np.random.default_rng(i)
        depth_mm = np.full((BAG_H, BAG_W), 600 + 50 * i, np.uint16)
        depth_mm[3:7, 4:9] = 0
        out.append((rng.integers(0, 256, (BAG_H, BAG_W, 3)).astype(np.uint8), depth_mm))
    return out


def ros_image(ts, header, array, encoding):
    """A sensor_msgs/Image of ``array`` in typestore ``ts``."""
    from tdcnet_jax.predict import ros_bags

    flat = np.ascontiguousarray(array)
    row = flat.shape[1] * (flat.shape[2] if flat.ndim == 3 else 1) * flat.dtype.itemsize
    return ts.types[ros_bags.IMAGE](header=header, height=flat.shape[0], width=flat.shape[1],
                                encoding=encoding, is_bigendian=0, step=row,
                                data=flat.view(np.uint8).reshape(-1))


def ros_header(ts, ros1, stamp_ns, frame="camera_color_optical_frame"):
    """A std_msgs/Header (ROS 1's with ``seq``) stamped ``stamp_ns``."""
    t = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                 nanosec=stamp_ns % 10**9)
    cls = ts.types["std_msgs/msg/Header"]
    return cls(seq=0, stamp=t, frame_id=frame) if ros1 else cls(stamp=t, frame_id=frame)


def _ros_info(ts, ros1, header):
    from tdcnet_jax.predict import ros_bags

    cls = ts.types[ros_bags.CAMERA_INFO]
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                        width=0, do_rectify=False)
    fields = dict(header=header, height=BAG_H, width=BAG_W, distortion_model="plumb_bob",
                  binning_x=0, binning_y=0, roi=roi)
    mats = {"D": np.zeros(5), "K": BAG_K.ravel(), "R": np.eye(3).ravel(),
            "P": np.concatenate([BAG_K, np.zeros((3, 1))], 1).ravel()}
    fields.update({(k if ros1 else k.lower()): v for k, v in mats.items()})
    return cls(**fields)


def write_bag(path, ros1, *, color_topic="/camera/color/image_raw",
              depth_topic="/camera/aligned_depth_to_color/image_raw",
              info_topic="/camera/color/camera_info", color_enc="rgb8", depth_enc="16UC1",
              extra_depth_topic=None, n=3):
    """n frames (``bag_frames``) 100 ms apart; depth stamped 3 ms after its colour frame;
    camera info."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    from tdcnet_jax.predict import ros_bags

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    writer = Writer1(path) if ros1 else Writer2(path, version=8)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer:
        c = writer.add_connection(color_topic, ros_bags.IMAGE, typestore=ts)
        d = writer.add_connection(depth_topic, ros_bags.IMAGE, typestore=ts)
        e = (writer.add_connection(extra_depth_topic, ros_bags.IMAGE, typestore=ts)
             if extra_depth_topic else None)
        i = writer.add_connection(info_topic, ros_bags.CAMERA_INFO, typestore=ts)
        for k, (rgb, depth_mm) in enumerate(bag_frames(n)):
            t = 10**9 + k * 10**8
            color = rgb[..., ::-1] if color_enc == "bgr8" else rgb
            writer.write(c, t, ser(ros_image(ts, ros_header(ts, ros1, t), color, color_enc),
                                   ros_bags.IMAGE))
            writer.write(i, t, ser(_ros_info(ts, ros1, ros_header(ts, ros1, t)),
                                   ros_bags.CAMERA_INFO))
            if depth_enc == "32FC1":
                depth = np.where(depth_mm > 0, depth_mm / 1000.0, np.nan).astype(np.float32)
            else:
                depth = depth_mm
            td = t + 3 * 10**6
            msg = ser(ros_image(ts, ros_header(ts, ros1, td), depth, depth_enc), ros_bags.IMAGE)
            writer.write(d, td, msg)
            if e is not None:
                writer.write(e, td, msg)
    return path


def read_topic(path, topic):
    """[(timestamp, message)] of ``topic`` in the bag at ``path``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([pathlib.Path(path)],
                   default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages(connections=conns)]


# ---------------------------------------------------------------- dataset download trees

LAYOUT_H, LAYOUT_W = 12, 16  # the frames of the download trees written here


def layout_mask(top, left):
    m = np.zeros((LAYOUT_H, LAYOUT_W), bool)
    m[top:top + 4, left:left + 5] = True
    return m


def layout_rgb(seed):
    return np.random.default_rng(seed).integers(0, 256, (LAYOUT_H, LAYOUT_W, 3)).astype(np.uint8)


K_D435 = np.array([[9.1, 0, 8.0], [0, 9.2, 6.0], [0, 0, 1]])
K_L515 = np.array([[6.0, 0, 7.5], [0, 6.1, 5.5], [0, 0, 1]])
# scene: (split, D435 views, L515 views)
TRANSCG_SCENES = {1: ("train", [0, 3], [0]), 2: ("train", [1], []), 3: ("test", [], [2])}
GT_M = 0.8  # every GT pixel; raw = GT + 5 mm outside the mask, 0 inside


def write_transcg(root):
    """A TransCG download tree: TRANSCG_SCENES, K_D435 / K_L515, GT_M everywhere."""
    from tdcnet_jax.data import layouts

    layouts.write_transcg_intrinsics(root, 1, K_D435)
    layouts.write_transcg_intrinsics(root, 2, K_L515)
    layouts.write_transcg_metadata(root, {s: {"split": sp, "D435": d, "L515": lv}
                                          for s, (sp, d, lv) in TRANSCG_SCENES.items()})
    for scene, (_, d435, l515) in TRANSCG_SCENES.items():
        for camera, views, unit in ((1, d435, 1000), (2, l515, 4000)):
            for view in views:
                mask = layout_mask(scene, view + camera)
                gt = np.full((LAYOUT_H, LAYOUT_W), GT_M * unit, np.uint16)
                raw = np.where(mask, 0, (GT_M + 0.005) * unit).astype(np.uint16)
                layouts.write_transcg_frame(root, scene, view, camera,
                                            rgb=layout_rgb(100 * scene + 10 * camera + view),
                                            depth=raw, depth_gt=gt, mask=mask)


OMNI_FILES = [f"f1/{i:03d}.h5" for i in range(6)] + [f"f2/{i:03d}.h5" for i in range(4)]


def omniverse_arrays(i):
    """The arrays of the i-th Omniverse Object file (8 x 10)."""
    disparity = np.full((8, 10), 0.01, np.float32)  # 1 m
    disparity[0, :] = 0.0  # -> 1e6 m, clipped to exactly 10 m
    disparity[7, :] = 0.02  # 0.5 m
    inst = np.zeros((3, 8, 10), np.uint8)
    inst[0, 2:4, 1:4] = 1  # transparent
    inst[1, 4:7, 5:9] = 1  # opaque
    sem = np.zeros((2, 8, 10), np.uint8)
    sem[0] = inst[1]  # label 1: opaque
    sem[1] = inst[0]  # label 2: transparent
    rgb = np.random.default_rng(i).integers(0, 256, (8, 10, 3)).astype(np.uint8)
    return dict(rgb=rgb, disparity=disparity, instance_seg=inst, semantic_seg=sem,
                focal_length=2.0, horizontal_aperture=4.0, vertical_aperture=3.0)


def write_omniverse(root):
    """An Omniverse Object download tree: OMNI_FILES of ``omniverse_arrays``."""
    from tdcnet_jax.data import layouts

    for i, name in enumerate(OMNI_FILES):
        layouts.write_omniverse_h5(pathlib.Path(root) / name, **omniverse_arrays(i))


# ------------------------------------------------------------------------ train batches

BATCH, BATCH_H, BATCH_W = 4, 32, 32  # make_batch's defaults
STEPS_PER_EPOCH = 150  # one_drop_optim_config's lr drop is at this step


def make_batch(seed=0, b=BATCH, h=BATCH_H, w=BATCH_W):
    """A smooth synthetic scene: a tilted plane with a bump, holes in the raw depth."""
    rng = np.random.default_rng(seed)
    u = np.arange(w)[None, None, :] / w
    v = np.arange(h)[None, :, None] / h
    tilt = rng.uniform(-0.3, 0.3, (b, 1, 1))
    gt = 0.8 + tilt * u + 0.2 * v + 0.1 * np.exp(-((u - 0.5) ** 2 + (v - 0.5) ** 2) / 0.05)
    gt = gt.astype(np.float32)
    mask = np.zeros((b, h, w), bool)
    mask[:, 8:24, 6:26] = True
    depth = np.where(mask | (rng.uniform(size=gt.shape) < 0.1), 0.0, gt).astype(np.float32)
    dilated = mask.copy()
    dilated[:, 8] = dilated[:, 23] = False
    dilated[:, :, 6] = dilated[:, :, 25] = False
    k = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]], np.float32)
    return dict(rgb=rng.uniform(size=(b, h, w, 3)).astype(np.float32), depth=depth,
                depth_gt=gt, mask=mask, loss_mask=mask, loss_mask_dilated=dilated,
                intrinsics=np.tile(k, (b, 1, 1)), valid=np.ones(b, bool))


def one_drop_optim_config():
    """configs/default.py's optimizer with one lr drop (x0.5), at step STEPS_PER_EPOCH."""
    from configs.default import get_config

    cfg = ml_collections.ConfigDict(dict(get_config().optim))
    cfg.lr_milestones = (1,)  # one lr drop, at step STEPS_PER_EPOCH
    cfg.lr_gamma = 0.5
    return cfg


def make_eval_step(model, loss_config, mesh=None):
    """The eval forward (``inference.make_forward_fn``) with the batch's metric and loss sums."""
    from tdcnet_jax import inference
    from tdcnet_jax.evaluation import metrics
    from tdcnet_jax.objective import losses

    forward = inference.make_forward_fn(model, mesh=mesh)

    def eval_step(state, batch):
        pred = forward({"params": state.params, "batch_stats": state.batch_stats},
                       batch["rgb"], batch["depth"])
        sums = metrics.metric_sums(pred, batch["depth_gt"], batch["mask"], batch.get("valid"),
                                   protocol="full")
        sums.update(losses.loss_sums(pred, batch, loss_config))
        return pred, sums

    return eval_step


# ------------------------------------------------------------------- evaluation toy set
# test_evaluation.py's data set and "model" (also read by its 2-device subprocess).

EVAL_H, EVAL_W = 30, 40
EVAL_N = 7


def make_eval_data(n: int = EVAL_N, seed: int = 0) -> dict[str, np.ndarray]:
    """n frames: a tilted table, raised blobs (the transparent objects) with holes and wrong
    raw depth over them, a few GT holes inside the mask; image 2 has an empty mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:EVAL_H, :EVAL_W]
    data = {k: [] for k in ("rgb", "depth", "depth_gt", "mask")}
    for i in range(n):
        table = 0.6 + 0.004 * yy + rng.uniform(-0.002, 0.002) * xx
        mask = np.zeros((EVAL_H, EVAL_W), bool)
        if i != 2:
            for _ in range(2):
                r, c = rng.integers(3, EVAL_H - 10), rng.integers(3, EVAL_W - 12)
                mask[r:r + rng.integers(4, 9), c:c + rng.integers(4, 11)] = True
        gt = np.where(mask, table - rng.uniform(0.05, 0.15), table).astype(np.float32)
        gt[mask & (rng.random((EVAL_H, EVAL_W)) < 0.05)] = 0.0  # missing GT inside the mask
        raw = gt + rng.normal(0, 0.003, (EVAL_H, EVAL_W))
        raw = np.where(mask, table, raw)  # the sensor sees the table through the glass
        raw[mask & (rng.random((EVAL_H, EVAL_W)) < 0.5)] = 0.0  # and holes
        raw[rng.random((EVAL_H, EVAL_W)) < 0.02] = 0.0
        data["rgb"].append(rng.random((EVAL_H, EVAL_W, 3)))
        data["depth"].append(raw)
        data["depth_gt"].append(gt)
        data["mask"].append(mask)
    out = {k: np.stack(v).astype(np.float32) for k, v in data.items()}
    out["mask"] = out["mask"].astype(bool)
    return out


def eval_batches(data: dict, batch_size: int, with_ids: bool = False):
    """The eval pipeline's batching: stored order, the last batch padded to full size. The
    padding here is garbage with masks on (the pipeline's is copies with masks off), so any
    leak of a padded row into the metrics shows."""
    n = len(data["depth"])
    rng = np.random.default_rng(99)
    for start in range(0, n, batch_size):
        rows = {k: v[start:start + batch_size] for k, v in data.items()}
        pad = batch_size - len(rows["depth"])
        valid = np.r_[np.ones(len(rows["depth"]), bool), np.zeros(pad, bool)]
        if pad:
            rows = {k: np.concatenate([v, (rng.random((pad,) + v.shape[1:]) * 3).astype(v.dtype)
                                       if v.dtype != bool else np.ones((pad,) + v.shape[1:],
                                                                       bool)])
                    for k, v in rows.items()}
        batch = {**rows, "valid": valid}
        if with_ids:
            ids = [f"toy:test/{start + i}" if valid[i] else "" for i in range(batch_size)]
            yield batch, ids
        else:
            yield batch


def eval_predict_fn(batch):
    """A known 'model': a function of the batch alone."""
    return jnp.asarray(batch["depth_gt"]) * 1.03 + 0.02 * jnp.asarray(batch["rgb"][..., 0])


# ---------------------------------------------------------------------------- report.html


class PageCheck(html.parser.HTMLParser):
    """Collects links and checks that every non-void element is closed in order."""

    VOID = {"meta", "img", "br", "link", "hr", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.links, self.errors, self.text = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        for key in ("href", "src"):
            if key in attrs:
                self.links.append(attrs[key])
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()

    def handle_data(self, data):
        self.text.append(data)


def check_page(path: pathlib.Path) -> PageCheck:
    """report.html parses, closes every element and links only files that exist."""
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    page = PageCheck()
    page.feed(text)
    page.close()
    assert not page.errors and not page.stack, (page.errors, page.stack)
    for link in page.links:
        assert not urllib.parse.urlparse(link).scheme and not link.startswith("/"), link
        assert (path.parent / urllib.parse.unquote(link)).is_file(), link
    return page


# --------------------------------------------------------------------- damaged and bad files


def damage(step_dir: pathlib.Path, kind: str) -> None:
    """What a full disk or a kill leaves in a finished step folder."""
    from tdcnet_jax import checkpoints

    if kind == "weights_cut_short":
        data_file = max((step_dir / "model").rglob("d/*"), key=lambda p: p.stat().st_size)
        data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
    elif kind == "item_folder_deleted":
        shutil.rmtree(step_dir / checkpoints.TRAIN_ITEM)
    elif kind == "step_folder_emptied":
        for p in step_dir.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    elif kind == "metadata_cut_short":
        meta = step_dir / "model" / "_METADATA"
        meta.write_bytes(meta.read_bytes()[: meta.stat().st_size // 2])
    else:
        raise ValueError(kind)


def write_bad_downloads(folder: pathlib.Path, torch) -> dict[str, str]:
    """Bad files for the convert command in ``folder``: file name -> what its one-line error
    must say."""
    good = folder / "good.npz"
    np.savez(good, **{"a.weight": np.ones((64, 64), np.float32)})
    data = good.read_bytes()
    (folder / "cut.npz").write_bytes(data[: len(data) // 2])
    page = b"<!DOCTYPE html><html><body>Sign in to download</body></html>"
    (folder / "page.7z").write_bytes(page)
    (folder / "page.npz").write_bytes(page)
    (folder / "empty.npz").write_bytes(b"")
    np.savez(folder / "objects.npz", a=np.array([{"x": 1}], dtype=object))
    np.savez(folder / "wrong.npz", **{"fc.weight": np.zeros((2, 2), np.float32)})
    torch.save({"model_state_dict": {"a": torch.ones(4096)}}, folder / "good.tar")
    data = (folder / "good.tar").read_bytes()
    (folder / "cut.tar").write_bytes(data[: len(data) // 2])
    torch.save({"model_state_dict": {"a": torch.zeros(1)}, "extra": zipfile.ZipInfo("x")},
               folder / "pickled.tar")
    import py7zr

    with py7zr.SevenZipFile(folder / "good.7z", "w") as z:
        z.write(folder / "good.tar", "ckpt/checkpoint.tar")
    data = (folder / "good.7z").read_bytes()
    (folder / "cut.7z").write_bytes(data[: len(data) // 2])
    return {"cut.npz": "not a readable .npz archive", "page.7z": "HTML",
            "page.npz": "HTML", "empty.npz": "the file is empty",
            "objects.npz": "holds pickled Python objects", "wrong.npz": "missing keys",
            "cut.tar": "could not read", "pickled.tar": "pickled Python objects",
            "cut.7z": "not a readable .7z archive"}


class BagCompleter:
    """The API's contract with a known answer: depth 0 -> 1.0 m, measured depth + 1 cm."""

    calls = 0

    def __call__(self, rgbs, depths):
        BagCompleter.calls += 1
        return [np.where(d > 0, d + 0.01, 1.0).astype(np.float32) for d in depths]


# ----------------------------------------------------------- train-state checkpoints

@flax_struct.dataclass
class FakeState:  # the fields TrainCheckpointManager saves of a steps.TrainState
    params: dict
    batch_stats: dict
    opt_state: dict
    step: jax.Array
    rng: jax.Array
    skipped_steps: jax.Array


def fake_state(seed: int) -> FakeState:
    rng = np.random.default_rng(seed)
    return FakeState(params={"conv": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 4, 8)),
                                                         jnp.float32),
                                   "bias": jnp.asarray(rng.normal(size=(8,)), jnp.float32)}},
                  batch_stats={"bn": {"mean": jnp.asarray(rng.normal(size=(8,)), jnp.float32)}},
                  opt_state={"mu": jnp.asarray(rng.normal(size=(8,)), jnp.float32)},
                  step=jnp.asarray(seed, jnp.int32), rng=jnp.asarray([seed, 1], jnp.uint32),
                  skipped_steps=jnp.asarray(0, jnp.int32))


def assert_same_tree(a: FakeState, b: FakeState) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
