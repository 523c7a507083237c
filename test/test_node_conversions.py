"""The node's fast Image / PointCloud2 conversions give exactly what the straightforward code gave.

The reference functions below are the conversions as first written (copy the rows, fancy-index
the channels, astype then divide, pack the cloud field by field, ``tobytes``); the node's versions
work on views of the message buffers and copy at most once. On fixed inputs both must agree bit
for bit: the same dtype, shape and bytes for every encoding, row padding and byte order, the same
rejection reason for every bad frame, and the same cloud message bytes.
"""

from __future__ import annotations

import array

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image, PointCloud2

from nr_reloc.camera import Intrinsics
from nr_reloc.node.timing import FrameTiming, TimingWindow
from nr_reloc import rosmsg as cv
from nr_reloc.rosmsg import clouds, images

H, W = 37, 53  # odd sizes, so that rows of 16-bit images can be padded by an odd number of bytes
INTR = Intrinsics(40.0, 41.0, 26.0, 18.0, W, H)
STAMP = cv.seconds_to_stamp(12.5)


# -- the reference (the conversions as first written) -------------------------------------------

def ref_image_to_array(msg):
    channels, dtype = images._LAYOUT[msg.encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    rows = buf.reshape(h, step)[:, :row_bytes]
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    arr = np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels)
    arr = arr.astype(arr.dtype.newbyteorder("="), copy=False) if dtype.itemsize > 1 else arr
    if channels == 1 and msg.encoding in cv.DEPTH_ENCODINGS:
        arr = arr[:, :, 0]
    return np.ascontiguousarray(arr)


def ref_color(msg):
    return np.ascontiguousarray(ref_image_to_array(msg)[:, :, images._TO_RGB[msg.encoding]])


def ref_depth(msg):
    raw = ref_image_to_array(msg)
    if msg.encoding == "16UC1":
        return raw.astype(np.float32) / np.float32(1000.0)
    finite = np.isfinite(raw)
    return np.where(finite & (raw > 0), raw, np.float32(0)).astype(np.float32, copy=False)


def ref_cloud_bytes(points, colors):
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    rec = np.empty(len(pts), clouds._CLOUD_DTYPE)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    c = col.astype(np.uint32)
    rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    return rec.tobytes()


# -- fixed inputs --------------------------------------------------------------------------------

def _rgb():
    return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _depth_m():
    rng = np.random.default_rng(1)
    d = rng.uniform(0.3, 9.0, (H, W)).astype(np.float32)
    d[0, :5] = 0.0
    return d


def _depth_32_raw():
    d = _depth_m()
    d[1, 0], d[1, 1], d[1, 2], d[1, 3], d[1, 4] = np.nan, np.inf, -np.inf, -1.0, -0.0
    d[2, 0] = np.float32(1e-40)  # subnormal, > 0: valid
    return d


def _as_received(msg):
    """The message as a subscription hands it over (CDR round trip: data is an array.array)."""
    out = deserialize_message(serialize_message(msg), type(msg))
    assert isinstance(out.data, array.array)
    return out


def _identical(a, b):
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.flags.c_contiguous and b.flags.c_contiguous
    assert np.ascontiguousarray(a).view(np.uint8).tobytes() == np.ascontiguousarray(b).view(np.uint8).tobytes()


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
@pytest.mark.parametrize("padding", [0, 3, 8])
def test_colour_is_bit_identical_to_the_reference(encoding, padding):
    msg = _as_received(cv.color_to_image(_rgb(), encoding, row_padding=padding))
    _identical(cv.color_from_image(msg), ref_color(msg))
    _identical(cv.image_to_array(msg), ref_image_to_array(msg))


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
@pytest.mark.parametrize("padding", [0, 1, 4])
@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_is_bit_identical_to_the_reference(encoding, padding, bigendian):
    d = _depth_m() if encoding == "16UC1" else _depth_32_raw()
    vals = np.clip(np.round(d * 1000), 0, 65535).astype(np.uint16) if encoding == "16UC1" else d
    msg = _as_received(cv.array_to_image(vals, encoding, row_padding=padding, bigendian=bigendian))
    _identical(cv.depth_from_image(msg), ref_depth(msg))
    _identical(cv.image_to_array(msg), ref_image_to_array(msg))


def test_a_list_buffer_and_a_bytes_buffer_decode_like_an_array_buffer():
    msg = cv.color_to_image(_rgb(), "bgr8", row_padding=2)
    as_bytes = Image(height=msg.height, width=msg.width, encoding=msg.encoding, step=msg.step, data=bytes(msg.data))
    _identical(cv.color_from_image(as_bytes), ref_color(msg))
    as_list = Image(height=msg.height, width=msg.width, encoding=msg.encoding, step=msg.step)
    as_list._data = list(msg.data)  # bypass the setter's conversion: a hand-built message
    _identical(cv.color_from_image(as_list), ref_color(msg))


@pytest.mark.parametrize("color_enc", ["rgb8", "bgr8", "mono8"])
@pytest.mark.parametrize("depth_enc", ["16UC1", "32FC1"])
def test_checked_frame_equals_the_reference_frame(color_enc, depth_enc):
    c = _as_received(cv.color_to_image(_rgb(), color_enc, stamp=STAMP, frame_id="cam"))
    d = _as_received(cv.depth_to_image(_depth_m(), depth_enc, stamp=STAMP, frame_id="cam"))
    info = cv.camera_info_from_intrinsics(INTR, STAMP)
    intr, lens = cv.check_messages(c, d, info)
    assert lens is None
    f = cv.frame_from_checked(c, d, intr, lens)
    _identical(f.color, ref_color(c))
    _identical(f.depth, ref_depth(d))
    g = cv.frame_from_messages(c, d, info)
    _identical(g.color, f.color)
    _identical(g.depth, f.depth)
    assert (f.frame_id, f.timestamp, f.intrinsics) == (g.frame_id, g.timestamp, g.intrinsics) == \
        ("cam@12.500000000", 12.5, INTR)


def _bad_sets():
    rgb, d = _rgb(), _depth_m()
    info = cv.camera_info_from_intrinsics(INTR, STAMP)
    good_c, good_d = cv.color_to_image(rgb, "rgb8"), cv.depth_to_image(d, "16UC1")
    short = cv.color_to_image(rgb, "rgb8")
    short.data = bytes(short.data)[:-1]
    small_step = cv.depth_to_image(d, "16UC1")
    small_step.step = W
    yuv = cv.color_to_image(rgb, "rgb8")
    yuv.encoding = "yuv422"
    nan = cv.depth_to_image(np.zeros((H, W), np.float32), "32FC1")  # all NaN
    zero = cv.depth_to_image(np.zeros((H, W), np.float32), "16UC1")
    other = cv.color_to_image(rgb[:-1], "rgb8")
    bad_info = cv.camera_info_from_intrinsics(INTR)
    bad_info.k = [0.0, 0.0, 26.0, 0.0, 41.0, 18.0, 0.0, 0.0, 1.0]
    return {
        cv.SIZE_MISMATCH: [(short, good_d, info), (good_c, small_step, info), (other, good_d, info)],
        cv.UNSUPPORTED_ENCODING: [(yuv, good_d, info), (good_c, good_c, info), (good_d, good_d, info)],
        cv.DEPTH_NAN: [(good_c, nan, info)],
        cv.DEPTH_ALL_INVALID: [(good_c, zero, info)],
        cv.MISSING_CAMERA_INFO: [(good_c, good_d, None)],
        cv.BAD_CAMERA_INFO: [(good_c, good_d, bad_info)],
    }


@pytest.mark.parametrize("reason", [cv.SIZE_MISMATCH, cv.UNSUPPORTED_ENCODING, cv.DEPTH_NAN, cv.DEPTH_ALL_INVALID,
                                    cv.MISSING_CAMERA_INFO, cv.BAD_CAMERA_INFO])
def test_bad_frames_are_rejected_with_the_same_reason_by_the_checks_alone(reason):
    for c, d, info in _bad_sets()[reason]:
        with pytest.raises(cv.FrameRejected) as e:
            cv.check_messages(c, d, info)
        assert e.value.reason == reason
        with pytest.raises(cv.FrameRejected) as e:
            cv.frame_from_messages(c, d, info)
        assert e.value.reason == reason


def test_min_valid_fraction_counts_like_the_reference():
    d = np.zeros((H, W), np.float32)
    d.flat[: int(0.1 * d.size)] = 1.0
    for enc in ("16UC1", "32FC1"):
        msg = cv.depth_to_image(d, enc)
        n_ref = int(np.count_nonzero(ref_depth(msg) > 0))
        assert images._depth_valid_count(cv.image_view(msg), enc) == n_ref
        cv.depth_from_image(msg, min_valid_fraction=n_ref / d.size)
        with pytest.raises(cv.FrameRejected, match="depth_all_invalid"):
            cv.depth_from_image(msg, min_valid_fraction=(n_ref + 1) / d.size)


@pytest.mark.parametrize("n", [0, 1, 7, 5000])
def test_cloud_is_bit_identical_to_the_reference(n):
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    if n > 3:
        pts[3, 1] = np.nan
    col = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    col[:1] = 255
    msg = cv.points_to_cloud(pts, col, STAMP, "cam")
    assert isinstance(msg.data, array.array)
    assert msg.data.tobytes() == ref_cloud_bytes(pts, col)
    assert (msg.width, msg.height, msg.point_step, msg.row_step) == (n, 1, 16, 16 * n)
    assert msg.is_dense == bool(np.isfinite(pts).all())
    got = deserialize_message(serialize_message(msg), PointCloud2)
    p2, c2 = cv.cloud_to_points(got)
    assert p2.tobytes() == pts.tobytes() and c2.tobytes() == col.tobytes()


def test_cloud_accepts_float64_points_and_int_colours_like_the_reference():
    pts = np.arange(30, dtype=np.float64).reshape(10, 3) / 7.0
    col = np.arange(30).reshape(10, 3) * 8
    assert cv.points_to_cloud(pts, col, STAMP, "cam").data.tobytes() == ref_cloud_bytes(pts, col)


def test_timing_window_keeps_only_its_last_frames():
    w = TimingWindow(size=5)
    assert w.medians() == {}
    for i in range(20):
        w.add(FrameTiming(i, input_ms=1.0, wait_ms=2.0, convert_ms=3.0, solver_ms=100.0 + i, output_ms=4.0))
    assert len(w) == 5 and [t.stamp_ns for t in w.snapshot()] == list(range(15, 20))
    m = w.medians()
    assert m["solver_ms"] == 117.0 and m["total_ms"] == 127.0 and m["overhead_ms"] == pytest.approx(10.0)
