"""Rigid transforms, rotations and pose errors.

Poses are 4x4 float64 homogeneous matrices named ``T_target_source``: ``T_world_cam`` maps
camera-frame points to the world (map) frame. Quaternions are (w, x, y, z) unless a name says
otherwise (ROS messages use x, y, z, w).
"""

from __future__ import annotations

import numpy as np


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (..., 3) points; returns the same shape and dtype as ``points``."""
    pts = np.asarray(points)
    out = pts @ T[:3, :3].T.astype(pts.dtype, copy=False) + T[:3, 3].astype(pts.dtype, copy=False)
    return out


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 key of the cube of edge ``voxel`` metres holding each of (N, 3) ``points``.

    Keys are equal exactly for points in the same cube and sort like the cubes' integer
    coordinates (x first, then y, then z), so a 1-D ``np.unique`` of them groups the points as a
    row-wise unique of the coordinates would, much faster.
    """
    cell = np.floor(np.asarray(points, np.float64).reshape(-1, 3) / voxel).astype(np.int64)
    if len(cell) == 0:
        return np.zeros(0, np.int64)
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    return (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R = T[:3, :3]
    t = T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rigidity_error(T: np.ndarray) -> str | None:
    """Why ``T`` is not a rigid 4x4 transform, or None if it is (tolerance 1e-3)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "matrix holds non-finite values"
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        return f"last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        return "rotation block is not orthonormal"
    if np.linalg.det(R) < 0:
        return "rotation block is a reflection (det < 0)"
    return None


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix to a (3, 3) matrix (SVD)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) (..., 4) as (w, x, y, z), normalized here, to rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def slerp_wxyz(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (N, 4) at fractions alpha (N,) in [0, 1]."""
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    alpha = np.asarray(alpha, np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # the shorter arc
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(stamps: np.ndarray, t_xyz: np.ndarray, q_wxyz: np.ndarray, query: np.ndarray,
                      max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a stamped trajectory at other stamps: linear in position, slerp in rotation.

    A query stamp gets a pose when it lies between two trajectory entries at most ``max_gap``
    seconds apart (or on an entry), so gaps in the trajectory (dropouts, frames without ground
    truth) are never bridged and nothing is extrapolated.

    Args:
        stamps: (M,) seconds of the trajectory entries (any order).
        t_xyz: (M, 3) positions, metres.
        q_wxyz: (M, 4) orientations (w, x, y, z).
        query: (N,) seconds.
        max_gap: largest time between the two entries interpolated between, seconds.
    Returns:
        (N, 4, 4) float64 poses (NaN where none) and (N,) bool: which query stamps got one.
    """
    stamps = np.asarray(stamps, np.float64)
    query = np.asarray(query, np.float64)
    out = np.full((len(query), 4, 4), np.nan)
    valid = np.zeros(len(query), bool)
    if len(stamps) == 0 or len(query) == 0:
        return out, valid
    order = np.argsort(stamps, kind="stable")
    ts, tx, qs = stamps[order], np.asarray(t_xyz, np.float64)[order], np.asarray(q_wxyz, np.float64)[order]
    qs = qs / np.linalg.norm(qs, axis=-1, keepdims=True)
    hi = np.clip(np.searchsorted(ts, query, side="left"), 0, len(ts) - 1)
    exact = ts[hi] == query
    lo = np.clip(np.where(exact, hi, hi - 1), 0, len(ts) - 1)
    valid = exact | ((ts[lo] <= query) & (query <= ts[hi]) & (ts[hi] - ts[lo] <= max_gap))
    span = ts[hi] - ts[lo]
    alpha = np.where(span > 0, (query - ts[lo]) / np.where(span > 0, span, 1.0), 0.0)
    alpha = np.clip(alpha, 0.0, 1.0)
    q = slerp_wxyz(qs[lo], qs[hi], alpha)
    out[:, :3, :3] = quat_wxyz_to_matrix(q)
    out[:, :3, 3] = tx[lo] + alpha[:, None] * (tx[hi] - tx[lo])
    out[:, 3] = (0.0, 0.0, 0.0, 1.0)
    out[~valid] = np.nan
    return out, valid


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def pose_from_quat_trans(q_wxyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(q_wxyz)
    T[:3, 3] = t
    return T


def translation_error_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Distance between the camera centres of two camera-to-world poses, metres."""
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """RIO-10 rotation error 2 acos |q1 . q2| in degrees."""
    q1 = matrix_to_quat_wxyz(T_est[:3, :3])
    q2 = matrix_to_quat_wxyz(T_gt[:3, :3])
    d = min(1.0, abs(float(np.dot(q1, q2))))
    return float(np.degrees(2.0 * np.arccos(d)))


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map of a twist (6,) = (tx, ty, tz, rx, ry, rz) to a (4, 4) transform.

    The rotation part is the axis-angle vector; translation is applied directly (left-multiplied
    increment convention: T_new = se3_exp(xi) @ T).
    """
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[3:])
    T[:3, 3] = xi[:3]
    return T


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle vector (3,) to (3, 3) rotation."""
    w = np.asarray(w, dtype=np.float64)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world pose of an optical-frame camera (x right, y down, z forward) at ``eye``
    looking at ``target``; ``up`` is the world direction that appears upwards in the image."""
    eye = np.asarray(eye, np.float64)
    f = np.asarray(target, np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, np.float64))
    r /= np.linalg.norm(r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, np.cross(f, r), f, eye
    return T


def perturb_pose(T: np.ndarray, trans_m: float, rot_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) pose ``T`` with its camera centre moved by ``trans_m`` metres and its rotation turned by
    ``rot_deg`` degrees, both in random directions (for convergence tests and benchmarks)."""
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    b = rng.normal(size=3)
    b /= np.linalg.norm(b)
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = so3_exp(a * np.radians(rot_deg)) @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + b * trans_m
    return out
