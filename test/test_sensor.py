"""The synthetic Kinect-like sensor: its errors are there, of the size it declares, and repeatable."""

import numpy as np
import pytest

from nr_reloc.datasets import open_sequence
from nr_reloc.datasets.sensor import SENSORS, SensorModel, pose_along
from nr_reloc.datasets.synthetic import open_synthetic
from nr_reloc.frame import DatasetError
from nr_reloc.geometry import rotation_error_deg, translation_error_m

SPEC = "synthetic:seed=1,path=query,n=30,size=320x240"


def test_kinect_frames_err_as_declared_and_repeat():
    ideal = open_sequence(SPEC)
    raw = open_synthetic(SPEC + ",sensor=kinect")
    kinect = open_sequence(SPEC + ",sensor=kinect")  # the lens removed, as a bag's camera_info D would be
    sensor = SENSORS["kinect"]
    assert raw.lens_distortion == sensor.distortion and kinect.lens_distortion is None
    assert kinect.name.endswith("_kinect") and "sensor=kinect" in raw.spec
    a, r, k = ideal[4], raw[4], kinect[4]
    assert k.undistorted_from == sensor.distortion and r.undistorted_from is None
    # repeatable: the noise is seeded by the room, the path and the frame
    assert np.array_equal(kinect[4].depth, k.depth) and np.array_equal(kinect[4].color, k.color)
    # the raw images are bent by the lens: far more pixels differ than after undistortion
    both_raw, both = (r.depth > 0) & (a.depth > 0), (k.depth > 0) & (a.depth > 0)
    assert np.mean(np.abs(r.depth - a.depth)[both_raw] < 0.02) < np.mean(np.abs(k.depth - a.depth)[both] < 0.02) - 0.1
    # depth noise grows with z squared: compare near and far pixels of several frames
    err, z = [], []
    for i in range(0, 30, 5):
        fa, fk = ideal[i], kinect[i]
        m = (fa.depth > 0) & (fk.depth > 0) & (fa.changed_mask == fk.changed_mask)
        err.append(fk.depth[m] - fa.depth[m])
        z.append(fa.depth[m])
    err, z = np.concatenate(err), np.concatenate(z)
    near, far = (z > 0.8) & (z < 1.6), (z > 2.6) & (z < 3.6)

    def robust_sigma(e):
        return 1.4826 * np.median(np.abs(e - np.median(e)))

    s_near, s_far = robust_sigma(err[near]), robust_sigma(err[far])
    expected = sensor.depth_sigma(np.array([1.2, 3.1]))
    assert s_far > 2.5 * s_near
    assert 0.5 * expected[1] < s_far < 2.5 * expected[1]
    # quantised: far depths take few distinct values per disparity step
    fb = sensor.depth_focal_px * sensor.depth_baseline_m
    d = fb / k.depth[(k.depth > 2.6) & (a.depth > 0)] / sensor.disparity_step_px
    assert np.mean(np.abs(d - np.round(d)) < 0.05) > 0.5  # undistortion keeps the quantised values
    # reference poses: mm / 0.1 deg noise plus the reference's time offset at walking speed
    t_err = [translation_error_m(kinect[i].T_world_cam, ideal[i].T_world_cam) for i in range(0, 30, 3)]
    r_err = [rotation_error_deg(kinect[i].T_world_cam, ideal[i].T_world_cam) for i in range(0, 30, 3)]
    assert 0.001 < np.median(t_err) < 0.02 and 0.05 < np.median(r_err) < 2.0
    # the changed room's mask goes through the lens with the images
    assert k.changed_mask.shape == k.depth.shape and 0.5 < k.changed_mask.mean() / max(a.changed_mask.mean(), 1e-9) < 1.5


def test_an_ideal_sensor_changes_nothing_and_unknown_ones_are_refused():
    assert SENSORS["ideal"] is None
    a, b = open_synthetic(SPEC)[3], open_synthetic(SPEC + ",sensor=ideal")[3]
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.T_world_cam, b.T_world_cam)
    with pytest.raises(DatasetError, match="sensor"):
        open_sequence(SPEC + ",sensor=lidar")


def test_poses_along_a_path_interpolate_between_neighbours():
    seq = open_synthetic(SPEC)
    P = seq.poses
    assert np.allclose(pose_along(P, 3.0), P[3])
    mid = pose_along(P, 3.5)
    assert np.allclose(mid[:3, 3], (P[3][:3, 3] + P[4][:3, 3]) / 2)
    assert np.allclose(pose_along(P, len(P)), P[0])  # closed loop
    assert SensorModel().depth_sigma(np.array([0.4]))[0] == pytest.approx(0.0012)
