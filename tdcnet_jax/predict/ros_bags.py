"""ROS bags in, ROS bags out: depth completion of recorded colour + depth ``sensor_msgs/Image``.

Reads ROS 1 (``.bag`` file) and ROS 2 (a folder with ``metadata.yaml``) bags with ``rosbags``
(pure Python, no ROS install; the optional extra ``tdcnet_jax[ros]``) and writes a bag of the
same kind with the completed depth as a new ``Image`` topic:

- Topics: the ones given; otherwise the realsense-ros names of either driver generation
  (``CANDIDATES``: ``/camera/color/image_raw``, ``/camera/aligned_depth_to_color/image_raw``,
  ``/camera/color/camera_info`` and the ROS 2 wrapper's ``/camera/camera/...``); otherwise by
  message type (an ``Image`` topic with a colour encoding, one with a depth encoding, preferring
  an ``aligned`` one; a ``CameraInfo`` beside the colour topic). The choice is printed.
- Encodings: colour ``rgb8``, ``bgr8`` (``rgba8``, ``bgra8``: alpha dropped); depth ``16UC1`` and
  ``mono16`` (millimetres, REP 118, unless a depth scale is given) and ``32FC1`` (metres; NaN and
  inf = no measurement). Row padding (``step``) and big-endian data are honoured.
- Pairing: each colour message with the depth message nearest in header stamp, within
  ``tolerance`` seconds, each depth message used once; unpaired messages are counted.
- Output: one completed depth message per pair, with the depth message's header (stamp,
  frame_id) and record time, as ``32FC1`` metres (NaN where no depth) or ``16UC1`` millimetres
  (0 where none), on ``out_topic`` (default: ``<ns>/completed_depth/image_raw`` beside the depth
  topic's namespace) and, when the bag has camera info, that info re-stamped on
  ``<out_topic's folder>/camera_info``. ``copy_input`` copies every input message through
  unchanged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from tdcnet_jax.data import camera as cam
from tdcnet_jax.data import preprocess
from tdcnet_jax.errors import UserError
from tdcnet_jax.predict.pipelined import pipelined

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
CANDIDATES = {  # realsense-ros (ROS 1 and ROS 2 <= 4.0) names, then the ROS 2 >= 4.51 ones
    "color": ("/camera/color/image_raw", "/camera/camera/color/image_raw"),
    "depth": ("/camera/aligned_depth_to_color/image_raw",
              "/camera/camera/aligned_depth_to_color/image_raw"),
    "info": ("/camera/color/camera_info", "/camera/camera/color/camera_info"),
}
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False),
                   "bgra8": (4, True)}  # channels, B-G-R order
DEPTH_ENCODINGS = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}
OUT_ENCODINGS = ("32FC1", "16UC1")
DEFAULT_MM = 0.001  # metres per unit of 16-bit depth images (REP 118)


class BagError(UserError):
    """A bag that cannot be completed as asked; one line naming the bag, topic or message."""


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader  # noqa: PLC0415
        from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415
    except ImportError:
        raise BagError("reading ROS bags needs the rosbags package: pip install "
                       "'tdcnet_jax[ros]' (or pip install rosbags)") from None
    return AnyReader, Stores, get_typestore


def is_ros1(path: pathlib.Path) -> bool:
    return path.suffix == ".bag"


def open_reader(path: str | os.PathLike):
    """An opened ``rosbags`` AnyReader over one ROS 1 .bag file or one ROS 2 bag folder."""
    any_reader, stores, get_typestore = _rosbags()
    path = pathlib.Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    if is_ros1(path) != path.is_file():
        raise BagError(f"{path}: expected a ROS 1 .bag file or a ROS 2 bag folder (with "
                       f"metadata.yaml)")
    store = stores.ROS1_NOETIC if is_ros1(path) else stores.ROS2_HUMBLE
    try:
        reader = any_reader([path], default_typestore=get_typestore(store))
        reader.open()
    except Exception as e:  # noqa: BLE001 (rosbags raises several kinds for unreadable bags)
        raise BagError(f"{path}: not a readable ROS bag ({type(e).__name__}: {e})") from None
    return reader


# ------------------------------------------------------------------------------- messages


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pixels(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dtype.itemsize
    data = np.asarray(msg.data, np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise BagError(f"{where}: {msg.width}x{msg.height} {msg.encoding} image with step "
                       f"{msg.step} and {data.size} bytes; expected step >= {row} and "
                       f"{row * msg.height} bytes")
    rows = data[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    image = rows.copy().view(dtype).reshape(msg.height, msg.width, channels)
    return image.astype(dtype.newbyteorder("="))


def decode_color(msg: Any, where: str) -> np.ndarray:
    """A colour Image -> (H, W, 3) uint8 R, G, B."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise BagError(f"{where}: colour encoding {msg.encoding!r}; expected one of "
                       f"{', '.join(COLOR_ENCODINGS)}")
    channels, bgr = COLOR_ENCODINGS[msg.encoding]
    image = _pixels(msg, np.uint8, channels, where)[..., :3]
    return cam.to_rgb(image, "bgr" if bgr else "rgb")


def decode_depth(msg: Any, where: str, depth_scale: float | None = None
                 ) -> tuple[np.ndarray, int]:
    """A depth Image -> ((H, W) float32 metres, 0 = missing; how many NaN/inf pixels)."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise BagError(f"{where}: depth encoding {msg.encoding!r}; expected one of "
                       f"{', '.join(DEPTH_ENCODINGS)}")
    depth = _pixels(msg, DEPTH_ENCODINGS[msg.encoding], 1, where)[..., 0]
    if msg.encoding == "32FC1":
        depth, bad = cam.missing_to_zero(depth)
        return (depth * np.float32(depth_scale or 1.0)).astype(np.float32), bad
    # As the datasets and DepthCompleter convert, so a bag frame gives the same bits.
    return preprocess.units_to_metres(depth, depth_scale or DEFAULT_MM), 0


def encode_depth(image_type: Callable, header: Any, depth_m: np.ndarray, encoding: str) -> Any:
    """(H, W) metres -> an Image of ``encoding``: 32FC1 metres with NaN where depth <= 0 or not
    finite, or 16UC1 millimetres with 0 there (and where it does not fit 16 bits)."""
    depth_m = np.asarray(depth_m, np.float32)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if encoding == "32FC1":
        pixels = np.where(valid, depth_m, np.float32(np.nan)).astype("<f4")
    elif encoding == "16UC1":
        mm = np.round(np.where(valid, depth_m, 0) * 1000)
        pixels = np.where(mm <= 65535, mm, 0).astype("<u2")
    else:
        raise BagError(f"output encoding {encoding!r}: expected one of {OUT_ENCODINGS}")
    h, w = depth_m.shape
    return image_type(header=header, height=h, width=w, encoding=encoding, is_bigendian=0,
                      step=w * pixels.itemsize, data=pixels.view(np.uint8).reshape(-1))


def intrinsics_of(info: Any) -> np.ndarray:
    """The K of a CameraInfo (ROS 1 ``K`` or ROS 2 ``k``)."""
    k = getattr(info, "k", None)
    return cam.intrinsics_from_mapping({"k": np.asarray(k if k is not None else info.K)},
                                       "camera_info")[0]


# --------------------------------------------------------------------------------- topics


@dataclasses.dataclass(frozen=True)
class Topics:
    color: str
    depth: str
    info: str | None
    how: dict

    def lines(self) -> list[str]:
        return [f"{role} topic: {getattr(self, role) or '(none)'} ({self.how[role]})"
                for role in ("color", "depth", "info")]


def _first_encoding(reader, connections) -> str | None:
    for connection, _, raw in reader.messages(connections=connections):
        return reader.deserialize(raw, connection.msgtype).encoding
    return None


def find_topics(reader, bag: str, color: str | None = None, depth: str | None = None,
                info: str | None = None) -> Topics:
    """The colour, depth and camera-info topics (see the module docstring for the rules)."""
    by_topic: dict[str, list] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    types = {t: cs[0].msgtype for t, cs in by_topic.items()}
    images = sorted(t for t, ty in types.items() if ty == IMAGE)
    infos = sorted(t for t, ty in types.items() if ty == CAMERA_INFO)
    how, chosen = {}, {}
    for role, given, kind, pool in (("color", color, IMAGE, images),
                                    ("depth", depth, IMAGE, images),
                                    ("info", info, CAMERA_INFO, infos)):
        if given:
            if given not in types:
                raise BagError(f"{bag}: no topic {given}; its {kind} topics: "
                               f"{', '.join(pool) or 'none'}")
            if types[given] != kind:
                raise BagError(f"{bag}: topic {given} is {types[given]}, not {kind}")
            chosen[role], how[role] = given, "given"
            continue
        named = [t for t in CANDIDATES[role] if types.get(t) == kind]
        if named:
            chosen[role], how[role] = named[0], "realsense-ros name"
    encodings = {}
    for role, allowed in (("color", COLOR_ENCODINGS), ("depth", DEPTH_ENCODINGS)):
        if role in chosen:
            continue
        if not encodings:
            encodings = {t: _first_encoding(reader, by_topic[t]) for t in images}
        fits = [t for t in images if encodings[t] in allowed and t not in chosen.values()]
        if role == "depth":
            fits.sort(key=lambda t: "aligned" not in t)
        if not fits or (len(fits) > 1 and not (role == "depth" and "aligned" in fits[0]
                                               and "aligned" not in fits[1])):
            flag = f"--{role}_topic"
            raise BagError(f"{bag}: {'no' if not fits else 'several'} {role} Image topics "
                           f"({', '.join(f'{t} [{encodings[t]}]' for t in images) or 'none'}); "
                           f"name the one to use with {flag}")
        chosen[role], how[role] = fits[0], f"the {role} Image topic ({encodings[fits[0]]})"
    if "info" not in chosen:
        beside = chosen["color"].rsplit("/", 1)[0] + "/camera_info"
        if beside in infos:
            chosen["info"], how["info"] = beside, "beside the colour topic"
        elif len(infos) == 1:
            chosen["info"], how["info"] = infos[0], "the CameraInfo topic"
        else:
            chosen["info"], how["info"] = None, ("no CameraInfo topic" if not infos else
                                                 "several CameraInfo topics; none chosen")
    return Topics(chosen["color"], chosen["depth"], chosen["info"], how)


def default_out_topic(depth_topic: str) -> str:
    """``/camera/aligned_depth_to_color/image_raw`` -> ``/camera/completed_depth/image_raw``."""
    parts = depth_topic.strip("/").split("/")
    namespace = "/".join(parts[:-2])
    return ("/" + namespace if namespace else "") + "/completed_depth/image_raw"


# -------------------------------------------------------------------------------- pairing


def pair_by_stamp(color: Sequence[int], depth: Sequence[int], tolerance_ns: int
                  ) -> list[tuple[int, int]]:
    """(colour index, depth index) pairs: nearest stamps first, within the tolerance, each
    message in at most one pair; sorted by colour index."""
    color, depth = np.asarray(color, np.int64), np.asarray(depth, np.int64)
    if color.size == 0 or depth.size == 0:
        return []
    order = np.argsort(depth, kind="stable")
    candidates = []
    for i, t in enumerate(color):
        pos = np.searchsorted(depth[order], t)
        for j in order[max(pos - 2, 0):pos + 2]:
            gap = abs(int(depth[j]) - int(t))
            if gap <= tolerance_ns:
                candidates.append((gap, i, int(j)))
    used_c, used_d, pairs = set(), set(), []
    for _, i, j in sorted(candidates):
        if i not in used_c and j not in used_d:
            used_c.add(i)
            used_d.add(j)
            pairs.append((i, j))
    return sorted(pairs)


# ------------------------------------------------------------------------------ the work


@dataclasses.dataclass
class BagSummary:
    pairs: int
    color_messages: int
    depth_messages: int
    missing_pixels: int
    seconds: float
    out: pathlib.Path
    out_topic: str

    @property
    def frames_per_second(self) -> float:
        return self.pairs / max(self.seconds, 1e-9)


def check_output(src: pathlib.Path, dst: pathlib.Path) -> None:
    """The output must be new, of the input's kind, in an existing folder."""
    if is_ros1(src) and dst.suffix != ".bag":
        raise BagError(f"{dst}: the input is a ROS 1 bag; give the output as a .bag file")
    if not is_ros1(src) and dst.suffix == ".bag":
        raise BagError(f"{dst}: the input is a ROS 2 bag (a folder); give the output as a "
                       f"folder name, not .bag")
    if dst.exists():
        raise BagError(f"{dst}: exists already; bags are never overwritten, choose a new name")
    if not dst.parent.is_dir():
        raise BagError(f"{dst}: folder {dst.parent} does not exist; create it first")
    if not os.access(dst.parent, os.W_OK):
        raise BagError(f"{dst}: folder {dst.parent} is not writable")


def _writer(src: pathlib.Path, dst: pathlib.Path, reader):
    if is_ros1(src):
        from rosbags.rosbag1 import Writer  # noqa: PLC0415

        return Writer(dst)
    from rosbags.rosbag2 import Writer  # noqa: PLC0415

    version = int(getattr(reader.readers[0], "metadata", {}).get("version", 8))
    return Writer(dst, version=9 if version >= 9 else 8)


def _copy_connection(writer, connection, typestore, ros1: bool):
    kwargs = {}
    if connection.msgdef.data and connection.digest:
        kwargs = ({"msgdef": connection.msgdef.data, "md5sum": connection.digest,
                   "callerid": connection.ext.callerid, "latching": connection.ext.latching}
                  if ros1 else {"msgdef": connection.msgdef.data, "rihs01": connection.digest,
                                "serialization_format": connection.ext.serialization_format,
                                "offered_qos_profiles": connection.ext.offered_qos_profiles})
    else:
        kwargs = {"typestore": typestore}
    return writer.add_connection(connection.topic, connection.msgtype, **kwargs)


def complete_bag(complete: Callable[[list, list], list], src: str | os.PathLike,
                 dst: str | os.PathLike, *, color_topic: str | None = None,
                 depth_topic: str | None = None, info_topic: str | None = None,
                 tolerance_s: float = 0.02, out_topic: str | None = None,
                 out_encoding: str = "32FC1", copy_input: bool = False,
                 depth_scale: float | None = None, batch_size: int = 1,
                 log: Callable[[str], None] = print, pipeline_depth: int = 2) -> BagSummary:
    """Completes every colour/depth pair of bag ``src`` into the new bag ``dst``.

    complete: ``(rgb list of (H, W, 3) uint8, depth list of (H, W) float32 metres, 0 =
    missing) -> list of (H, W) metres`` (e.g. a ``DepthCompleter`` with depth_scale 1).
    depth_scale: metres per unit of 16-bit depth (default 0.001, REP 118) or a factor for 32FC1.
    Raises BagError before writing anything when the input or the output is unusable.
    pipeline_depth: batches read and decoded ahead of ``complete`` and encoded and written
    behind it, on two threads (``pipelined``; 0: one after another on this thread). The output
    bag is the same either way; on any error it is removed.
    """
    src, dst = pathlib.Path(src), pathlib.Path(dst)
    if out_encoding not in OUT_ENCODINGS:
        raise BagError(f"output encoding {out_encoding!r}: expected one of {OUT_ENCODINGS}")
    if tolerance_s < 0:
        raise BagError(f"pairing tolerance {tolerance_s} s: expected >= 0")
    check_output(src, dst)
    reader = open_reader(src)
    try:
        topics = find_topics(reader, str(src), color_topic, depth_topic, info_topic)
        for line in topics.lines():
            log(line)
        out_topic = out_topic or default_out_topic(topics.depth)
        info_out = out_topic.rsplit("/", 1)[0] + "/camera_info"
        conns = {role: [c for c in reader.connections if c.topic == getattr(topics, role)]
                 for role in ("color", "depth", "info")}
        stamps: dict[str, list[int]] = {"color": [], "depth": []}
        infos: list[tuple[int, Any]] = []
        wanted = conns["color"] + conns["depth"] + conns["info"]
        role_of = {c.id: r for r in ("color", "depth", "info") for c in conns[r]}
        for connection, _, raw in reader.messages(connections=wanted):
            msg = reader.deserialize(raw, connection.msgtype)
            role = role_of[connection.id]
            if role == "info":
                infos.append((stamp_ns(msg.header), msg))
            else:
                stamps[role].append(stamp_ns(msg.header))
        if not stamps["color"] or not stamps["depth"]:
            raise BagError(f"{src}: {len(stamps['color'])} colour and {len(stamps['depth'])} "
                           f"depth messages; nothing to complete")
        pairs = pair_by_stamp(stamps["color"], stamps["depth"], round(tolerance_s * 1e9))
        if not pairs:
            raise BagError(f"{src}: no colour and depth messages within {tolerance_s} s of "
                           f"each other; raise the tolerance (--tolerance)")
        log(f"{len(pairs)} colour/depth pairs ({len(stamps['color'])} colour, "
            f"{len(stamps['depth'])} depth messages, tolerance {tolerance_s} s)")
        pair_of_color = {i: n for n, (i, _) in enumerate(pairs)}
        pair_of_depth = {j: n for n, (_, j) in enumerate(pairs)}
        info_stamps = np.array([s for s, _ in infos], np.int64)

        typestore = reader.typestore
        image_type = typestore.types[IMAGE]
        ros1 = is_ros1(src)
        serialize = typestore.serialize_ros1 if ros1 else typestore.serialize_cdr
        start = time.perf_counter()
        summary = BagSummary(0, len(stamps["color"]), len(stamps["depth"]), 0, 0.0, dst,
                             out_topic)
        out: dict[str, Any] = {}  # the writer and its connections, made on the writer thread

        @contextlib.contextmanager
        def writing():
            writer = out["writer"] = _writer(src, dst, reader)
            writer.open()
            try:
                out["copied"] = ({c.id: _copy_connection(writer, c, typestore, ros1)
                                  for c in reader.connections} if copy_input else {})
                out["image"] = writer.add_connection(out_topic, IMAGE, typestore=typestore)
                out["info"] = (writer.add_connection(info_out, CAMERA_INFO, typestore=typestore)
                               if infos else None)
                yield
            except BaseException:
                with contextlib.suppress(Exception):
                    writer.close()
                raise
            writer.close()

        def compute(unit: _Unit) -> tuple[_Unit, list]:
            if not unit.items:
                return unit, []
            return unit, complete([it["rgb"] for it in unit.items],
                                  [it["depth"] for it in unit.items])

        def write(done: tuple[_Unit, list]) -> None:
            unit, outputs = done
            writer = out["writer"]
            for connection_id, record_time, raw in unit.copies:
                writer.write(out["copied"][connection_id], record_time, raw)
            for it, depth_m in zip(unit.items, outputs):
                header = it["header"]
                writer.write(out["image"], it["time"], serialize(
                    encode_depth(image_type, header, depth_m, out_encoding), IMAGE))
                if out["info"] is not None:
                    k = int(np.argmin(np.abs(info_stamps - stamp_ns(header))))
                    info = dataclasses.replace(infos[k][1], header=header)
                    writer.write(out["info"], it["time"], serialize(info, CAMERA_INFO))
                summary.pairs += 1

        units = _units(reader, src, role_of, pair_of_color, pair_of_depth, depth_scale,
                       batch_size, copy_input, summary)
        try:
            # reading and decoding run ahead of the model, encoding and writing behind it; the
            # bag writer lives on the writer thread (rosbags writers, sqlite3, keep to one)
            pipelined(units, _same, compute, write,
                      depth=pipeline_depth, write_scope=writing)
        except BaseException:
            _remove(dst)
            raise
        summary.seconds = time.perf_counter() - start
    finally:
        reader.close()
    return summary


@dataclasses.dataclass
class _Unit:
    """What the bag loop hands on at once, in the order the plain loop wrote it: the input
    messages to copy through, then a batch of decoded pairs (dicts: rgb, depth, header, time)."""

    copies: list  # (connection id, record time, raw)
    items: list


COPY_BYTES = 64 << 20  # input messages held at most before they are handed on to be copied


def _units(reader, src: pathlib.Path, role_of: dict, pair_of_color: dict, pair_of_depth: dict,
           depth_scale: float | None, batch_size: int, copy_input: bool,
           summary: BagSummary) -> Iterator[_Unit]:
    """Reads and decodes the bag in record order: a unit per batch of ``batch_size`` complete
    pairs (with the messages to copy up to the one that completed it), one of copies alone
    whenever ``COPY_BYTES`` of them wait, and the rest last."""
    pending: dict[int, dict] = {}
    ready: list[int] = []
    counters = {"color": 0, "depth": 0}
    copies: list = []
    copied_bytes = 0
    for connection, record_time, raw in reader.messages():
        if copy_input:
            copies.append((connection.id, record_time, raw))
            copied_bytes += len(raw)
        role = role_of.get(connection.id)
        n = None
        if role in ("color", "depth"):
            index = counters[role]
            counters[role] += 1
            n = (pair_of_color if role == "color" else pair_of_depth).get(index)
        if n is not None and _decode_into(pending.setdefault(n, {}), role, reader, connection,
                                          raw, record_time, f"{src} {connection.topic} "
                                          f"message {index}", depth_scale, summary):
            ready.append(n)
            if len(ready) >= batch_size:
                yield _Unit(copies, [pending.pop(m) for m in ready])
                copies, copied_bytes, ready = [], 0, []
        if copied_bytes >= COPY_BYTES:
            yield _Unit(copies, [])
            copies, copied_bytes = [], 0
    yield _Unit(copies, [pending.pop(m) for m in ready])


def _decode_into(item: dict, role: str, reader, connection, raw, record_time: int, where: str,
                 depth_scale: float | None, summary: BagSummary) -> bool:
    """Decodes one paired message into its pair's ``item``; True once the pair is complete."""
    msg = reader.deserialize(raw, connection.msgtype)
    if role == "color":
        item["rgb"] = decode_color(msg, where)
    else:
        item["depth"], bad = decode_depth(msg, where, depth_scale)
        summary.missing_pixels += bad
        item["header"], item["time"] = msg.header, record_time
    if "rgb" not in item or "depth" not in item:
        return False
    if item["rgb"].shape[:2] != item["depth"].shape:
        raise BagError(f"{where}: depth {item['depth'].shape[1]}x{item['depth'].shape[0]} "
                       f"differs from colour {item['rgb'].shape[1]}x{item['rgb'].shape[0]}; "
                       f"record depth aligned to colour (realsense-ros "
                       f"align_depth.enable:=true)")
    return True


def _same(unit: _Unit) -> _Unit:
    return unit  # the read stage: _units reads and decodes, on the reader thread


def _remove(path: pathlib.Path) -> None:
    """Deletes a partial output bag (never a partial output)."""
    import shutil  # noqa: PLC0415

    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists():
        path.unlink()
