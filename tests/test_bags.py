"""ROS 1 and ROS 2 bags written with rosbags (helpers.write_bag): completed depth round-trips,
topics, pairing."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import BAG_K as K
from helpers import BagCompleter, bag_frames, read_topic, ros_header, ros_image, write_bag
from rosbags.highlevel import AnyReader  # the test extra installs rosbags
from rosbags.typesys import Stores, get_typestore

from tdcnet_jax.predict import ros_bags


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
@pytest.mark.parametrize("encoding", ["32FC1", "16UC1"])
def test_roundtrip_one_completed_message_per_pair(tmp_path, ros1, encoding):
    src = write_bag(tmp_path / ("in.bag" if ros1 else "in"), ros1,
                    color_enc="bgr8" if ros1 else "rgb8",
                    depth_enc="32FC1" if encoding == "16UC1" else "16UC1")
    dst = tmp_path / ("out.bag" if ros1 else "out")
    lines = []
    summary = ros_bags.complete_bag(BagCompleter(), src, dst, out_encoding=encoding, batch_size=2,
                                log=lines.append)
    assert summary.pairs == 3 and summary.out_topic == "/camera/completed_depth/image_raw"
    assert lines[:3] == ["color topic: /camera/color/image_raw (realsense-ros name)",
                         "depth topic: /camera/aligned_depth_to_color/image_raw "
                         "(realsense-ros name)",
                         "info topic: /camera/color/camera_info (realsense-ros name)"]
    out = read_topic(dst, "/camera/completed_depth/image_raw")
    inputs = read_topic(src, "/camera/aligned_depth_to_color/image_raw")
    assert [t for t, _ in out] == [t for t, _ in inputs]
    assert [ros_bags.stamp_ns(m.header) for _, m in out] == [ros_bags.stamp_ns(m.header)
                                                         for _, m in inputs]
    assert all(m.header.frame_id == "camera_color_optical_frame" for _, m in out)
    for (_, msg), (_, depth_mm) in zip(out, bag_frames()):
        assert msg.encoding == encoding
        got, _ = ros_bags.decode_depth(msg, "out")
        want = np.where(depth_mm > 0, depth_mm / 1000.0 + 0.01, 1.0)
        np.testing.assert_allclose(got, want, atol=6e-4 if encoding == "16UC1" else 1e-6)
    infos = read_topic(dst, "/camera/completed_depth/camera_info")
    assert [ros_bags.stamp_ns(m.header) for _, m in infos] == [ros_bags.stamp_ns(m.header)
                                                           for _, m in out]
    np.testing.assert_array_equal(ros_bags.intrinsics_of(infos[0][1]), K)
    # without copy-through only the two new topics are in the output
    with AnyReader([dst], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        assert {c.topic for c in reader.connections} == {
            "/camera/completed_depth/image_raw", "/camera/completed_depth/camera_info"}


def test_copy_through_and_ros2_wrapper_names(tmp_path):
    src = write_bag(tmp_path / "in", False, color_topic="/camera/camera/color/image_raw",
                    depth_topic="/camera/camera/aligned_depth_to_color/image_raw",
                    info_topic="/camera/camera/color/camera_info")
    dst = tmp_path / "out"
    summary = ros_bags.complete_bag(BagCompleter(), src, dst, copy_input=True, log=lambda s: None)
    assert summary.out_topic == "/camera/camera/completed_depth/image_raw"
    raw_in = read_topic(src, "/camera/camera/color/image_raw")
    raw_out = read_topic(dst, "/camera/camera/color/image_raw")
    assert len(raw_out) == 3
    np.testing.assert_array_equal(raw_out[1][1].data, raw_in[1][1].data)


def test_topics_by_type_and_ambiguity(tmp_path):
    src = write_bag(tmp_path / "in", False, color_topic="/cam/rgb", depth_topic="/cam/depth",
                    info_topic="/cam/info")
    reader = ros_bags.open_reader(src)
    try:
        topics = ros_bags.find_topics(reader, str(src))
    finally:
        reader.close()
    assert (topics.color, topics.depth, topics.info) == ("/cam/rgb", "/cam/depth", "/cam/info")
    assert topics.how["color"] == "the color Image topic (rgb8)"
    two = write_bag(tmp_path / "two", False, color_topic="/cam/rgb", depth_topic="/cam/depth",
                    info_topic="/cam/info", extra_depth_topic="/cam/depth_raw")
    with pytest.raises(ros_bags.BagError, match="several depth Image topics.*--depth_topic"):
        ros_bags.complete_bag(BagCompleter(), two, tmp_path / "o2", log=lambda s: None)
    assert not (tmp_path / "o2").exists()
    summary = ros_bags.complete_bag(BagCompleter(), two, tmp_path / "o3",
                                    depth_topic="/cam/depth_raw", log=lambda s: None)
    assert summary.pairs == 3


def test_pairing_tolerance_and_bad_outputs(tmp_path):
    assert ros_bags.pair_by_stamp([0, 100, 200], [98, 5, 400], 10) == [(0, 1), (1, 0)]
    assert ros_bags.pair_by_stamp([0, 4], [2], 10) == [(0, 0)]  # each depth used once
    src = write_bag(tmp_path / "in", False)
    with pytest.raises(ros_bags.BagError, match="no colour and depth messages within 0.001 s"):
        ros_bags.complete_bag(BagCompleter(), src, tmp_path / "o", tolerance_s=0.001,
                          log=lambda s: None)
    with pytest.raises(ros_bags.BagError, match="give the output as a folder name"):
        ros_bags.complete_bag(BagCompleter(), src, tmp_path / "o.bag", log=lambda s: None)
    with pytest.raises(ros_bags.BagError, match="exists already"):
        ros_bags.complete_bag(BagCompleter(), src, src, log=lambda s: None)
    assert not (tmp_path / "o").exists()


def test_decoding_honours_step_and_endianness():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    header = ros_header(ts, False, 0)
    depth = np.arange(6, dtype=">u2").reshape(2, 3)
    padded = np.zeros((2, 8), np.uint8)  # step 8 > 3 * 2 bytes
    padded[:, :6] = depth.view(np.uint8).reshape(2, 6)
    msg = ts.types[ros_bags.IMAGE](header=header, height=2, width=3, encoding="mono16",
                               is_bigendian=1, step=8, data=padded.reshape(-1))
    metres, _ = ros_bags.decode_depth(msg, "m")
    # units / 1000 in float32, bit for bit as the datasets and DepthCompleter convert
    np.testing.assert_array_equal(metres, np.arange(6, dtype=np.float32).reshape(2, 3) / 1000)
    bgra = np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4)
    msg = ros_image(ts, header, bgra, "bgra8")
    np.testing.assert_array_equal(ros_bags.decode_color(msg, "c"), bgra[..., [2, 1, 0]])
    with pytest.raises(ros_bags.BagError, match="colour encoding 'yuv422'"):
        ros_bags.decode_color(ros_image(ts, header, bgra, "yuv422"), "c")
