import numpy as np

from nr_reloc.camera import Intrinsics, backproject, project
from nr_reloc.geometry import (
    invert, matrix_to_quat_wxyz, quat_wxyz_to_matrix, rigidity_error, rotation_error_deg, se3_exp,
    transform_points, translation_error_m,
)


def random_pose(rng):
    T = se3_exp(np.concatenate([rng.normal(size=3), rng.normal(size=3)]))
    return T


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = random_pose(rng)
        q = matrix_to_quat_wxyz(T[:3, :3])
        assert q[0] >= 0
        np.testing.assert_allclose(quat_wxyz_to_matrix(q), T[:3, :3], atol=1e-9)


def test_invert_and_errors():
    rng = np.random.default_rng(1)
    T = random_pose(rng)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    D = se3_exp(np.array([0.03, 0.0, 0.04, 0.0, 0.0, np.radians(10)]))
    assert abs(rotation_error_deg(T @ D, T) - 10.0) < 1e-6
    assert abs(translation_error_m(D, np.eye(4)) - 0.05) < 1e-12


def test_rigidity_error_messages():
    assert rigidity_error(np.eye(4)) is None
    bad = np.eye(4); bad[0, 0] = 2
    assert "orthonormal" in rigidity_error(bad)
    bad = np.eye(4); bad[0, 0] = -1
    assert "reflection" in rigidity_error(bad)
    bad = np.eye(4); bad[1, 1] = np.inf
    assert "non-finite" in rigidity_error(bad)


def test_backproject_project_round_trip():
    intr = Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)
    depth = np.full((480, 640), 2.0, np.float32)
    pts = backproject(depth, intr).reshape(-1, 3)
    uv, z = project(pts, intr)
    vv, uu = np.mgrid[0:480, 0:640]
    np.testing.assert_allclose(uv[:, 0], uu.ravel(), atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], vv.ravel(), atol=1e-3)
    np.testing.assert_allclose(transform_points(np.eye(4), pts), pts)


def test_intrinsics_validation():
    import pytest
    with pytest.raises(ValueError):
        Intrinsics(0.0, 500.0, 1, 1, 10, 10)
