"""Image / CameraInfo / pose / PointCloud2 conversions of the ROS node (no cv_bridge)."""

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="ROS 2 Python packages (rclpy, sensor_msgs) are not importable")

from builtin_interfaces.msg import Time  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from nr_reloc.camera import Intrinsics  # noqa: E402
from nr_reloc.geometry import pose_from_quat_trans, rotation_error_deg, se3_exp  # noqa: E402
from nr_reloc.result import RelocalizationResult  # noqa: E402
from nr_reloc import rosmsg as cv  # noqa: E402

H, W = 6, 8
INTR = Intrinsics(5.0, 6.0, 3.5, 2.5, W, H)
STAMP = Time(sec=12, nanosec=345_000_000)


@pytest.fixture
def rgb():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


@pytest.fixture
def depth_m():
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
    d[0, :3] = 0.0
    return np.round(d * 1000) / 1000  # exactly representable in mm


def raw_bytes(msg):
    return np.frombuffer(msg.data, np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("padding", [0, 5])
def test_colour_round_trip_every_encoding_with_row_padding(rgb, encoding, padding):
    msg = cv.color_to_image(rgb, encoding, row_padding=padding)
    assert msg.step == W * (4 if "a8" in encoding else 3) + padding
    np.testing.assert_array_equal(cv.color_from_image(msg), rgb)


def test_bgr8_bytes_are_really_swapped(rgb):
    msg = cv.color_to_image(rgb, "bgr8")
    first = raw_bytes(msg)[:3]
    np.testing.assert_array_equal(first, rgb[0, 0, ::-1])


def test_padding_bytes_are_ignored_not_read_as_pixels(rgb):
    msg = cv.color_to_image(rgb, "rgb8", row_padding=4)
    data = bytearray(msg.data)
    for r in range(H):  # fill each row's padding with garbage
        start = r * msg.step + W * 3
        data[start:start + 4] = b"\xff\x01\xff\x01"
    msg.data = bytes(data)
    np.testing.assert_array_equal(cv.color_from_image(msg), rgb)


def test_mono8_becomes_grey_rgb(rgb):
    grey = rgb[:, :, 0]
    msg = cv.array_to_image(grey, "mono8")
    out = cv.color_from_image(msg)
    assert out.shape == (H, W, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], grey)


@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_16uc1_millimetres_to_metres(depth_m, bigendian):
    msg = cv.depth_to_image(depth_m, "16UC1", row_padding=2, bigendian=bigendian)
    assert msg.is_bigendian == bigendian
    out = cv.depth_from_image(msg)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, depth_m, atol=1e-6)
    assert (out[0, :3] == 0).all()


def test_depth_16uc1_big_endian_bytes_are_decoded_big_endian():
    msg = cv.array_to_image(np.array([[0x0102]], np.uint16), "16UC1", bigendian=True)
    assert bytes(raw_bytes(msg)) == b"\x01\x02"
    assert cv.depth_from_image(msg)[0, 0] == pytest.approx(0x0102 / 1000.0)


@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_32fc1_metres_and_rep118_invalid_markers(depth_m, bigendian):
    d = depth_m.copy()
    raw = d.copy()
    raw[0, :3] = np.nan
    raw[1, 0] = np.inf
    raw[1, 1] = -np.inf
    raw[1, 2] = -1.0
    msg = cv.array_to_image(raw, "32FC1", bigendian=bigendian)
    out = cv.depth_from_image(msg)
    expected = d.copy()
    expected[1, :3] = 0
    np.testing.assert_array_equal(out, expected)


def test_depth_to_image_32fc1_writes_nan_for_invalid(depth_m):
    msg = cv.depth_to_image(depth_m, "32FC1")
    raw = cv.image_to_array(msg)
    assert np.isnan(raw[0, :3]).all()
    np.testing.assert_array_equal(cv.depth_from_image(msg), depth_m)


@pytest.mark.parametrize("encoding", ["8UC3", "yuv422", "16UC3", "bayer_rggb8", ""])
def test_unsupported_colour_encoding_is_rejected(rgb, encoding):
    msg = cv.color_to_image(rgb, "rgb8")
    msg.encoding = encoding
    with pytest.raises(cv.FrameRejected) as e:
        cv.color_from_image(msg)
    assert e.value.reason == cv.UNSUPPORTED_ENCODING
    assert repr(encoding) in str(e.value)


def test_colour_encoding_on_depth_topic_is_rejected(rgb):
    with pytest.raises(cv.FrameRejected) as e:
        cv.depth_from_image(cv.color_to_image(rgb, "rgb8"))
    assert e.value.reason == cv.UNSUPPORTED_ENCODING


@pytest.mark.parametrize(
    "tamper",
    [
        lambda m: setattr(m, "data", bytes(m.data)[:-1]),  # truncated buffer
        lambda m: setattr(m, "data", bytes(m.data) + b"\0"),  # trailing bytes
        lambda m: setattr(m, "step", W * 3 - 1),  # step shorter than a row
        lambda m: setattr(m, "height", H + 1),  # header disagrees with buffer
        lambda m: setattr(m, "width", 0),
    ],
)
def test_inconsistent_size_step_or_buffer_is_rejected(rgb, tamper):
    msg = cv.color_to_image(rgb, "rgb8")
    tamper(msg)
    with pytest.raises(cv.FrameRejected) as e:
        cv.color_from_image(msg)
    assert e.value.reason == cv.SIZE_MISMATCH


def test_all_nan_depth_is_rejected_as_nan():
    msg = cv.array_to_image(np.full((H, W), np.nan, np.float32), "32FC1")
    with pytest.raises(cv.FrameRejected) as e:
        cv.depth_from_image(msg)
    assert e.value.reason == cv.DEPTH_NAN


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_all_zero_depth_is_rejected_as_all_invalid(encoding):
    msg = cv.array_to_image(np.zeros((H, W), np.uint16 if encoding == "16UC1" else np.float32), encoding)
    with pytest.raises(cv.FrameRejected) as e:
        cv.depth_from_image(msg)
    assert e.value.reason == cv.DEPTH_ALL_INVALID


def test_min_valid_fraction_threshold(depth_m):
    d = np.zeros_like(depth_m)
    d[0, 0] = 1.0  # 1 valid pixel of 48
    msg = cv.depth_to_image(d, "16UC1")
    assert cv.depth_from_image(msg, min_valid_fraction=0.02)[0, 0] == 1.0
    with pytest.raises(cv.FrameRejected) as e:
        cv.depth_from_image(msg, min_valid_fraction=0.05)
    assert e.value.reason == cv.DEPTH_ALL_INVALID


def test_camera_info_round_trip_and_bad_values():
    info = cv.camera_info_from_intrinsics(INTR, STAMP, "cam")
    assert cv.intrinsics_from_camera_info(info) == INTR
    with pytest.raises(cv.FrameRejected) as e:
        cv.intrinsics_from_camera_info(None)
    assert e.value.reason == cv.MISSING_CAMERA_INFO
    for k_index, value in [(0, 0.0), (4, 0.0), (0, float("nan")), (4, -3.0)]:
        bad = cv.camera_info_from_intrinsics(INTR)
        k = list(bad.k)
        k[k_index] = value
        bad.k = k
        with pytest.raises(cv.FrameRejected) as e:
            cv.intrinsics_from_camera_info(bad)
        assert e.value.reason == cv.BAD_CAMERA_INFO
    zero = cv.camera_info_from_intrinsics(INTR)
    zero.width = 0
    with pytest.raises(cv.FrameRejected) as e:
        cv.intrinsics_from_camera_info(zero)
    assert e.value.reason == cv.BAD_CAMERA_INFO


def test_frame_from_messages_builds_a_frame(rgb, depth_m):
    c = cv.color_to_image(rgb, "bgr8", stamp=STAMP, frame_id="cam_optical")
    d = cv.depth_to_image(depth_m, "16UC1", stamp=STAMP, frame_id="cam_optical")
    f = cv.frame_from_messages(c, d, cv.camera_info_from_intrinsics(INTR, STAMP))
    np.testing.assert_array_equal(f.color, rgb)
    np.testing.assert_allclose(f.depth, depth_m, atol=1e-6)
    assert f.intrinsics == INTR
    assert f.T_world_cam is None
    assert f.timestamp == pytest.approx(12.345)
    assert f.frame_id == "cam_optical@12.345000000"


def test_frame_from_messages_rejects_size_disagreements(rgb, depth_m):
    c = cv.color_to_image(rgb, "rgb8")
    d_small = cv.depth_to_image(depth_m[:, :-1], "16UC1")
    with pytest.raises(cv.FrameRejected) as e:
        cv.frame_from_messages(c, d_small, cv.camera_info_from_intrinsics(INTR))
    assert e.value.reason == cv.SIZE_MISMATCH
    other = Intrinsics(5.0, 6.0, 3.5, 2.5, W * 2, H * 2)
    with pytest.raises(cv.FrameRejected) as e:
        cv.frame_from_messages(c, cv.depth_to_image(depth_m), cv.camera_info_from_intrinsics(other))
    assert e.value.reason == cv.SIZE_MISMATCH
    assert "camera_info" in str(e.value)


def test_pose_round_trip_and_ros_quaternion_order():
    T = se3_exp(np.array([0.3, -1.2, 2.0, 0.4, -0.2, 1.1]))
    msg = cv.matrix_to_pose(T)
    np.testing.assert_allclose(cv.pose_to_matrix(msg), T, atol=1e-12)
    # 90 degrees about z: ROS (x, y, z, w) = (0, 0, sin 45, cos 45).
    Rz = pose_from_quat_trans(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]), np.zeros(3))
    o = cv.matrix_to_pose(Rz).orientation
    np.testing.assert_allclose([o.x, o.y, o.z, o.w], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], atol=1e-12)
    with pytest.raises(ValueError):
        cv.matrix_to_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_result_to_pose_msg_covariance_is_row_major_ros_order():
    T = se3_exp(np.array([1.0, 2.0, 3.0, 0.0, 0.1, 0.0]))
    cov = np.arange(36, dtype=np.float64).reshape(6, 6)
    res = RelocalizationResult(success=True, reason="ok", T_world_cam=T, covariance=cov)
    msg = cv.result_to_pose_msg(res, STAMP, "map")
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 12
    assert list(msg.pose.covariance)[:7] == [0, 1, 2, 3, 4, 5, 6]  # row 0, then row 1 starts at 6
    T2, cov2 = cv.pose_msg_to_matrix_and_covariance(msg)
    np.testing.assert_allclose(T2, T, atol=1e-12)
    np.testing.assert_array_equal(cov2, cov)
    assert rotation_error_deg(T2, T) < 1e-6
    with pytest.raises(ValueError):
        cv.result_to_pose_msg(RelocalizationResult(success=False, reason="no inliers"), STAMP, "map")


def test_pointcloud_round_trip_and_packed_rgb_layout():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    col = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    msg = cv.points_to_cloud(pts, col, STAMP, "cam")
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 50, 16, 800)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32), ("rgb", 12, PointField.FLOAT32)]
    packed = np.frombuffer(msg.data, np.uint8).reshape(50, 16)[:, 12:16].copy().view("<u4")[:, 0]
    expected = (col[:, 0].astype(np.uint32) << 16) | (col[:, 1].astype(np.uint32) << 8) | col[:, 2]
    np.testing.assert_array_equal(packed, expected)
    p2, c2 = cv.cloud_to_points(msg)
    np.testing.assert_array_equal(p2, pts)
    np.testing.assert_array_equal(c2, col)
    empty = cv.points_to_cloud(np.zeros((0, 3)), np.zeros((0, 3)), STAMP, "cam")
    assert empty.width == 0 and cv.cloud_to_points(empty)[0].shape == (0, 3)


def test_cloud_to_points_reads_other_layouts():
    # A big-endian cloud with padding between fields and no colour.
    n = 4
    dt = np.dtype({"names": ["x", "y", "z"], "formats": [">f4"] * 3, "offsets": [0, 8, 16], "itemsize": 24})
    rec = np.zeros(n, dt)
    rec["x"], rec["y"], rec["z"] = np.arange(n), np.arange(n) * 2, np.arange(n) * 3
    msg = PointCloud2()
    msg.height, msg.width, msg.is_bigendian, msg.point_step, msg.row_step = 1, n, True, 24, 24 * n
    msg.fields = [PointField(name=k, offset=o, datatype=PointField.FLOAT32, count=1) for k, o in zip("xyz", (0, 8, 16))]
    msg.data = rec.tobytes()
    pts, col = cv.cloud_to_points(msg)
    np.testing.assert_array_equal(pts[:, 2], np.arange(n) * 3)
    assert (col == 0).all()
