import numpy as np
import pytest

from nr_reloc.camera import Intrinsics
from nr_reloc.geometry import invert, se3_exp
from nr_reloc.metrics import (
    FrameErrors, dcre, dcre_displacements, frame_errors, summarize, summarize_errors,
)

INTR = Intrinsics(fx=100.0, fy=100.0, cx=79.5, cy=59.5, width=160, height=120)  # diagonal 200 px


def plane_depth(z=2.0):
    return np.full((INTR.height, INTR.width), z, np.float32)


def some_pose():
    return se3_exp(np.array([0.4, -0.2, 1.1, 0.3, -0.5, 0.2]))


def test_dcre_of_true_pose_is_zero():
    T = some_pose()
    depth = plane_depth()
    depth[:10] = 0  # holes are skipped, not counted
    assert dcre(T, T, depth, INTR) == pytest.approx(0.0, abs=1e-12)


def test_dcre_known_translation_on_plane():
    # Fronto-parallel plane 2 m ahead; the predicted camera is 10 cm off along its own x axis:
    # every pixel moves by fx * 0.1 / 2 = 5 px, i.e. 5 / 200 of the diagonal.
    T_gt = some_pose()
    T_est = T_gt @ se3_exp(np.array([0.1, 0, 0, 0, 0, 0]))
    d = dcre_displacements(T_est, T_gt, plane_depth(2.0), INTR)
    assert len(d) == INTR.width * INTR.height
    np.testing.assert_allclose(d, 0.025, atol=1e-9)
    assert dcre(T_est, T_gt, plane_depth(2.0), INTR) == pytest.approx(0.025, abs=1e-9)
    # Along the optical axis by 1 m (plane now at 1 m): displacement = radial distance from the centre.
    T_est = T_gt @ se3_exp(np.array([0, 0, 1.0, 0, 0, 0]))
    d = dcre_displacements(T_est, T_gt, plane_depth(2.0), INTR)
    u, v = np.meshgrid(np.arange(160.0), np.arange(120.0))
    expected = np.minimum(np.hypot(u - INTR.cx, v - INTR.cy) / 200.0, 1.0).ravel()
    np.testing.assert_allclose(d, expected, atol=1e-9)


def test_dcre_clips_at_one_and_points_behind_camera():
    T_gt = some_pose()
    # Far off to the side: every displacement exceeds the diagonal -> clipped to 1.
    T_far = T_gt @ se3_exp(np.array([10.0, 0, 0, 0, 0, 0]))
    assert dcre(T_far, T_gt, plane_depth(), INTR) == pytest.approx(1.0)
    # Turned around: all points behind the predicted camera count as 1.
    T_back = T_gt @ se3_exp(np.array([0, 0, 0, 0, np.pi, 0]))
    d = dcre_displacements(T_back, T_gt, plane_depth(), INTR)
    np.testing.assert_array_equal(d, 1.0)


def test_dcre_empty_depth_is_nan_and_shape_checked():
    T = some_pose()
    assert np.isnan(dcre(T, T, np.zeros((120, 160), np.float32), INTR))
    with pytest.raises(ValueError, match="intrinsics"):
        dcre(T, T, np.ones((100, 100), np.float32), INTR)


def test_frame_errors_rotation_translation_and_render_callable():
    T_gt = some_pose()
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    T_est = T_gt @ se3_exp(np.concatenate([[0.03, 0.0, 0.04], axis * np.radians(7.0)]))
    calls = []

    def render(T, intr):
        calls.append(T.copy())
        return plane_depth()

    e = frame_errors(T_est, T_gt, INTR, render_depth=render, sensor_depth=np.zeros((120, 160), np.float32))
    assert e.predicted
    assert e.rotation_deg == pytest.approx(7.0, abs=1e-6)
    # camera-centre distance: the offset is in the camera frame, its length is rotation invariant
    assert e.translation_m == pytest.approx(0.05, abs=1e-9)
    assert len(calls) == 1 and np.allclose(calls[0], T_gt)  # rendered at the ground-truth pose
    assert 0 < e.dcre < 1
    # sensor depth only as a fallback
    e2 = frame_errors(T_est, T_gt, INTR, sensor_depth=plane_depth())
    assert e2.dcre == pytest.approx(e.dcre)
    assert np.isnan(frame_errors(T_est, T_gt, INTR).dcre)
    assert not frame_errors(None, T_gt, INTR).predicted


def test_summary_hand_computed():
    nan = float("nan")
    errors = [
        FrameErrors(True, 0.01, 1.0, 0.01),   # pose ok, DCRE < 0.05
        FrameErrors(True, 0.06, 1.0, 0.10),   # too far; DCRE < 0.15
        FrameErrors(True, 0.01, 6.0, 0.60),   # rotation off; outlier
        FrameErrors(False),                    # missing: N/A and failure
        FrameErrors(True, 0.04, 4.9, 0.50),   # pose ok; DCRE exactly 0.5 is an outlier
    ]
    s = summarize_errors(errors)
    assert s.n_frames == 5 and s.n_predicted == 4
    assert s.pose_5cm5deg == pytest.approx(2 / 5)
    assert s.dcre_005 == pytest.approx(1 / 5)
    assert s.dcre_015 == pytest.approx(2 / 5)
    assert s.outlier_05 == pytest.approx(2 / 5)
    assert s.na == pytest.approx(1 / 5)
    assert s.score == pytest.approx(1 + 0.2 - 0.4)
    assert s.median_translation_m == pytest.approx(0.025)
    assert s.median_rotation_deg == pytest.approx(2.95)
    # all missing: every accuracy is 0, N/A is 1, Score 1
    s = summarize([False] * 3, [nan] * 3, [nan] * 3, [nan] * 3)
    assert (s.pose_5cm5deg, s.dcre_005, s.outlier_05, s.na, s.score) == (0.0, 0.0, 0.0, 1.0, 1.0)
    assert s.median_translation_m is None


def test_summary_without_depth_source_has_no_dcre_figures():
    s = summarize([True, True], [0.01, 0.2], [1.0, 1.0], [float("nan")] * 2)
    assert s.pose_5cm5deg == 0.5
    assert s.dcre_005 is None and s.score is None
    with pytest.raises(ValueError):
        summarize([], [], [], [])


def test_summary_counts_correct_wrong_gross_and_failures():
    # frames: correct; 8 cm off (wrong); 30 cm off (gross); 12 deg off (gross); 20 cm with DCRE 0.6 (gross); failed x2
    pred = [True, True, True, True, True, False, False]
    t = [0.01, 0.08, 0.30, 0.01, 0.20, np.nan, np.nan]
    r = [1.0, 1.0, 1.0, 12.0, 4.0, np.nan, np.nan]
    d = [0.01, 0.1, 0.3, 0.2, 0.6, np.nan, np.nan]
    s = summarize(pred, t, r, d)
    assert (s.n_correct, s.n_accepted_wrong, s.n_gross_wrong, s.n_failed) == (1, 4, 3, 2)
    assert s.accepted_wrong == pytest.approx(4 / 7) and s.gross_wrong == pytest.approx(3 / 7)
    assert s.median_translation_m == pytest.approx(0.08)  # accepted frames only
    assert s.median_translation_m_all == pytest.approx(0.20)  # failures count as infinitely wrong
    s2 = summarize([True, False, False], [0.01, np.nan, np.nan], [1.0, np.nan, np.nan], [0.0, np.nan, np.nan])
    assert s2.median_translation_m_all == float("inf") and s2.median_translation_m == pytest.approx(0.01)


def test_pose_correct_is_the_summary_threshold():
    from nr_reloc.metrics import POSE_THRESHOLD_DEG, POSE_THRESHOLD_M, pose_correct

    assert pose_correct(0.049, 4.9) and not pose_correct(POSE_THRESHOLD_M, 1.0) and not pose_correct(0.01, POSE_THRESHOLD_DEG)
    assert not pose_correct(float("nan"), 1.0)
