"""A bag as a robot records it: RGB-D from a driver with its own topic names and odometry of the base.

For trying the own-camera workflow (``nr-reloc map BAG ... --pose-topic /odom --camera-extrinsics ...``)
without a robot, and for testing it: the synthetic room (:mod:`nr_reloc.datasets.synthetic`) seen
along its mapping loop, images at ``fps``, ``nav_msgs/Odometry`` of ``base_link`` sampled from the
same smooth loop at about ``odom_hz`` (never on an image stamp but the first) with Gaussian noise,
the camera mounted on the base by fixed extrinsics. Written with rosbags alone (no rclpy).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

#: topic names of the recording (those of a RealSense-style driver and a base controller)
COLOR_TOPIC = "/cam/color/image_raw"
DEPTH_TOPIC = "/cam/aligned_depth_to_color/image_raw"
CAMERA_INFO_TOPIC = "/cam/color/camera_info"
ODOM_TOPIC = "/odom"
#: base_link -> camera optical frame (x y z qx qy qz qw): 10 cm forward, 30 cm up, looking along the base's x.
EXTRINSICS = (0.10, 0.0, 0.30, -0.5, 0.5, -0.5, 0.5)


@dataclass
class RobotBag:
    """What :func:`write_robot_bag` wrote.

    Attributes:
        path: the bag directory.
        T_world_cam: (N, 4, 4) the true camera poses of the N images (before odometry noise), metres.
        stamps_s: (N,) their header stamps, seconds.
        n_odometry: odometry messages written.
    """

    path: str
    T_world_cam: np.ndarray
    stamps_s: np.ndarray
    n_odometry: int

    #: the options of :func:`nr_reloc.datasets.open_sequence` (and the CLI flags) that read it back
    open_options = {"color_topic": COLOR_TOPIC, "depth_topic": DEPTH_TOPIC, "camera_info_topic": CAMERA_INFO_TOPIC,
                    "pose_topic": ODOM_TOPIC, "camera_extrinsics": list(EXTRINSICS)}


def write_robot_bag(path: str | os.PathLike, seed: int = 0, n_frames: int = 24, width: int = 160, height: int = 120,
                    fps: float = 10.0, odom_hz: float = 100.0, noise_m: float = 0.002, noise_deg: float = 0.1,
                    storage: str = "sqlite3", noise_seed: int = 7) -> RobotBag:
    """Write the bag; returns the true camera poses.

    Args:
        path: new bag directory.
        seed: the synthetic room.
        n_frames: images along one loop of the room's mapping trajectory, at ``fps`` Hz.
        odom_hz: odometry rate (rounded so its samples miss the image stamps).
        noise_m / noise_deg: standard deviation of the odometry's position / per-axis rotation noise.
        storage: ``"sqlite3"`` or ``"mcap"``.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    from nr_reloc.bags.convert import _Messages, typestore
    from nr_reloc.bags.reader import _extrinsics
    from nr_reloc.datasets.synthetic import SyntheticRoom, synthetic_intrinsics
    from nr_reloc.geometry import invert, matrix_to_quat_wxyz, se3_exp

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    room = SyntheticRoom(seed)
    intr = synthetic_intrinsics(width, height)
    cams = room.trajectory(n_frames)
    loop_s = n_frames / fps
    n_odom = int(round(odom_hz * loop_s)) | 1  # odd, so that no odometry sample falls on an image but the first
    dense = room.trajectory(n_odom)  # the same smooth loop, sampled densely
    rng = np.random.default_rng(noise_seed)
    ts = typestore()
    m = _Messages(ts)
    Odometry = ts.types["nav_msgs/msg/Odometry"]
    PoseWithCovariance = ts.types["geometry_msgs/msg/PoseWithCovariance"]
    TwistWithCovariance, Twist = ts.types["geometry_msgs/msg/TwistWithCovariance"], ts.types["geometry_msgs/msg/Twist"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    T_cam_body = invert(_extrinsics(EXTRINSICS))
    t0 = 100.0
    msgs = []
    for k, T in enumerate(dense):
        noise = se3_exp(np.concatenate([rng.normal(0, noise_m, 3), np.radians(rng.normal(0, noise_deg, 3))]))
        T_body = noise @ T @ T_cam_body
        q, t = matrix_to_quat_wxyz(T_body[:3, :3]), T_body[:3, 3]
        stamp = int(round((t0 + k * loop_s / n_odom) * 1e9))
        pose = m.Pose(m.Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                      m.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
        zero = Vector3(x=0.0, y=0.0, z=0.0)
        odom = Odometry(m.header(stamp, "odom"), "base_link", PoseWithCovariance(pose, np.zeros(36)),
                        TwistWithCovariance(Twist(zero, zero), np.zeros(36)))
        msgs.append((stamp, ODOM_TOPIC, ts.serialize_cdr(odom, "nav_msgs/msg/Odometry")))
    stamps = t0 + np.arange(n_frames) / fps
    for i, T in enumerate(cams):
        color, depth = room.render(T, intr)
        stamp = int(round(stamps[i] * 1e9))
        depth_stamp = stamp + 1_000_000  # drivers stamp depth a little apart from colour
        msgs += [(stamp, COLOR_TOPIC, m.color(color, stamp)), (depth_stamp, DEPTH_TOPIC, m.depth(depth, depth_stamp)),
                 (stamp, CAMERA_INFO_TOPIC, m.camera_info(intr, stamp))]
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, typ, typestore=ts) for t, typ in (
            (COLOR_TOPIC, "sensor_msgs/msg/Image"), (DEPTH_TOPIC, "sensor_msgs/msg/Image"),
            (CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo"), (ODOM_TOPIC, "nav_msgs/msg/Odometry"))}
        for stamp, topic, raw in sorted(msgs, key=lambda x: x[0]):
            w.write(conns[topic], stamp, raw)
    return RobotBag(os.fspath(path), cams, stamps, n_odom)
