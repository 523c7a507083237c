"""Inputs of the routing functions: per-pixel normals, context sampling, point-pair features.

A routing function sees a query pixel's colour and ``N`` context points around it (Dong et al.,
CVPR 2021, sec. 3.3.2). Context points are drawn, as in the authors' code, from a fixed random 2-D
pattern of pixel offsets per level, divided by the query's depth (so the pattern covers about the same
metric extent at any distance). Context points with invalid depth, outside the image, or farther than
the level's 3-D radius from the query are masked out. Each context point is described by its colour and
the rotation-invariant point-pair feature (PPF) with the query: distance and three angles.

Everything runs on a strided sub-image (every ``stride``-th pixel, no interpolation, so a sub-image pixel
is exactly one full-resolution pixel and invalid depth never mixes with valid depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
from numba import njit
import numpy as np

from nr_reloc.camera import Intrinsics, backproject
from nr_reloc.frame import Frame

COLOR_FEATURES = 3
PPF_FEATURES = 4
CONTEXT_FEATURES = COLOR_FEATURES + PPF_FEATURES


@dataclass
class PreparedImage:
    """A frame reduced to what routing needs, on the strided sub-image of ``h x w`` pixels.

    Attributes:
        color: (h, w, 3) uint8 RGB.
        points_cam: (h, w, 3) float32 camera-frame points, metres; 0 where invalid.
        normals: (h, w, 3) float32 unit normals in the camera frame, facing the camera; 0 where invalid.
        valid: (h, w) bool, depth valid and a normal could be fitted.
        intrinsics: intrinsics of the sub-image.
        stride, offset: sub-image pixel (r, c) is full-resolution pixel (offset + stride*r, offset + stride*c).
    """

    color: np.ndarray
    points_cam: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    intrinsics: Intrinsics
    stride: int
    offset: int

    def full_res_uv(self, rc: np.ndarray) -> np.ndarray:
        """(Q, 2) int (u, v) full-resolution pixels of sub-image pixels ``rc`` (Q, 2) (row, col)."""
        rc = np.asarray(rc, dtype=np.int64)
        return np.stack([self.offset + self.stride * rc[:, 1], self.offset + self.stride * rc[:, 0]], axis=1)


def normals_from_points(points_cam: np.ndarray, valid: np.ndarray, window: int = 5, min_neighbours: int = 6):
    """Per-pixel normals by a least-squares plane fit over a ``window x window`` neighbourhood.

    Box filters of the point moments, then per pixel the closed-form smallest eigenvector of the
    window's 3x3 covariance (trigonometric eigenvalues, then the largest cross product of two rows of
    C - lambda I; compiled), several times faster than a batched ``eigh``.

    Args:
        points_cam: (H, W, 3) float camera-frame points (metres).
        valid: (H, W) bool.
    Returns:
        normals (H, W, 3) float32 unit, oriented towards the camera (n . p < 0), 0 where not fitted;
        ok (H, W) bool: valid and at least ``min_neighbours`` valid neighbours.
    """
    w = valid.astype(np.float64)
    p = points_cam.astype(np.float64) * w[..., None]
    k = (window, window)
    box = lambda a: cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s0 = box(w)
    s1 = np.stack([box(p[..., i]) for i in range(3)], axis=-1)
    idx = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    s2 = np.stack([box(p[..., i] * points_cam[..., j]) for i, j in idx], axis=-1)
    return _normals_from_moments(s0, s1, s2, np.ascontiguousarray(points_cam, np.float64), valid.astype(np.bool_),
                                 float(min_neighbours))


@njit(cache=True, error_model="numpy")
def _normals_from_moments(s0, s1, s2, points, valid, min_neighbours):
    """Per-pixel plane normals from window sums of weights s0 (H,W), points s1 (H,W,3) and their
    products s2 (H,W,6: xx, xy, xz, yy, yz, zz): the smallest eigenvector of the window's covariance,
    turned towards the camera."""
    h, w = s0.shape
    out = np.zeros((h, w, 3), np.float32)
    ok = np.zeros((h, w), np.bool_)
    c = np.empty((3, 3))
    for r in range(h):
        for col in range(w):
            if not valid[r, col] or s0[r, col] < min_neighbours:
                continue
            ok[r, col] = True
            n = max(s0[r, col], 1.0)
            m0, m1, m2 = s1[r, col, 0] / n, s1[r, col, 1] / n, s1[r, col, 2] / n
            c[0, 0] = s2[r, col, 0] / n - m0 * m0
            c[0, 1] = c[1, 0] = s2[r, col, 1] / n - m0 * m1
            c[0, 2] = c[2, 0] = s2[r, col, 2] / n - m0 * m2
            c[1, 1] = s2[r, col, 3] / n - m1 * m1
            c[1, 2] = c[2, 1] = s2[r, col, 4] / n - m1 * m2
            c[2, 2] = s2[r, col, 5] / n - m2 * m2
            vx, vy, vz = _smallest_eigenvector(c)
            if vx * points[r, col, 0] + vy * points[r, col, 1] + vz * points[r, col, 2] > 0:
                vx, vy, vz = -vx, -vy, -vz
            out[r, col, 0], out[r, col, 1], out[r, col, 2] = vx, vy, vz
    return out, ok


@njit(cache=True, error_model="numpy")
def _smallest_eigenvector(C):
    """Unit eigenvector (x, y, z) of the smallest eigenvalue of a symmetric 3x3 matrix C."""
    a00, a11, a22, a01, a02, a12 = C[0, 0], C[1, 1], C[2, 2], C[0, 1], C[0, 2], C[1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 ** 2 + a02 ** 2 + a12 ** 2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = p if p > 0 else 1.0
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(min(max(det / 2.0, -1.0), 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    # Rows of C - lambda I and the largest cross product of two of them.
    r0 = (m00, a01, a02)
    r1 = (a01, m11, a12)
    r2 = (a02, a12, m22)
    best_n, bx, by, bz = -1.0, 0.0, 0.0, 1.0
    for u, v in ((r0, r1), (r0, r2), (r1, r2)):
        cx = u[1] * v[2] - u[2] * v[1]
        cy = u[2] * v[0] - u[0] * v[2]
        cz = u[0] * v[1] - u[1] * v[0]
        nn = np.sqrt(cx * cx + cy * cy + cz * cz)
        if nn > best_n:
            best_n, bx, by, bz = nn, cx, cy, cz
    if best_n > 1e-30:
        return bx / best_n, by / best_n, bz / best_n
    # Isotropic neighbourhoods have no preferred normal; fall back to the optical axis.
    return 0.0, 0.0, 1.0


def prepare_image(frame: Frame, stride: int = 4, normal_window: int = 5) -> PreparedImage:
    """Strided sub-image of ``frame`` with camera points and normals (see :class:`PreparedImage`)."""
    off = stride // 2
    depth = np.ascontiguousarray(frame.depth[off::stride, off::stride], dtype=np.float32)
    color = np.ascontiguousarray(frame.color[off::stride, off::stride])
    K = frame.intrinsics
    intr = Intrinsics(K.fx / stride, K.fy / stride, (K.cx - off) / stride, (K.cy - off) / stride,
                      depth.shape[1], depth.shape[0])
    valid = np.isfinite(depth) & (depth > 0)
    depth = np.where(valid, depth, 0.0).astype(np.float32)
    pts = backproject(depth, intr)
    normals, ok = normals_from_points(pts, valid, normal_window)
    return PreparedImage(color, pts.astype(np.float32), normals, ok, intr, stride, off)


def context_pattern(n_points: int, seed: int) -> np.ndarray:
    """A fixed random pattern of ``n_points`` 2-D offsets, uniform in the unit disc, (N, 2) float32 (dx, dy)."""
    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.uniform(0.0, 1.0, n_points))
    a = rng.uniform(0.0, 2 * np.pi, n_points)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1).astype(np.float32)


def point_pair_features(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Rotation-invariant point-pair feature of (query p1, n1) with (context p2, n2).

    Args: broadcastable (..., 3) float arrays, unit normals.
    Returns: (..., 4) float32: distance (metres), angle(n1, d), angle(n2, d), angle(n1, n2) in radians,
        with d = p2 - p1 (angles with d are pi/2 when d = 0).
    """
    d = p2 - p1
    dist = np.linalg.norm(d, axis=-1)
    dn = d / np.maximum(dist, 1e-9)[..., None]
    ang = lambda a, b: np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))
    return np.stack([dist, ang(n1, dn), ang(n2, dn), ang(n1, n2)], axis=-1).astype(np.float32)


@njit(cache=True, error_model="numpy")
def _context_kernel(C, P, Nn, V, h, w, fi, rc, pattern, fx_extent, radius):
    """sample_context on flattened (M, ...) sub-image stacks, one pass over queries x pattern points.

    float32 throughout, in the order of the array expressions it replaces: pixel offsets
    ``rint(c + o * fx * extent / z)``, point-pair features (distance / radius, angles / pi), colours / 255.
    """
    n_q, n_p = rc.shape[0], pattern.shape[0]
    q_color = np.empty((n_q, 3), np.float32)
    ctx_color = np.zeros((n_q, n_p, 3), np.float32)
    ppf = np.zeros((n_q, n_p, 4), np.float32)
    mask = np.zeros((n_q, n_p), np.bool_)
    pi = np.float32(np.pi)
    one, eps = np.float32(1.0), np.float32(1e-9)
    for i in range(n_q):
        r0, c0 = rc[i, 0], rc[i, 1]
        qf = (fi[i] * h + r0) * w + c0
        px, py, pz = P[qf, 0], P[qf, 1], P[qf, 2]
        nx, ny, nz = Nn[qf, 0], Nn[qf, 1], Nn[qf, 2]
        for c in range(3):
            q_color[i, c] = np.float32(C[qf, c]) / np.float32(255.0)
        scale = fx_extent / max(pz, np.float32(1e-3))
        for j in range(n_p):
            cc = int(np.rint(np.float64(c0) + np.float64(pattern[j, 0] * scale)))
            rr = int(np.rint(np.float64(r0) + np.float64(pattern[j, 1] * scale)))
            if rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            f = (fi[i] * h + rr) * w + cc
            if not V[f]:
                continue
            dx, dy, dz = P[f, 0] - px, P[f, 1] - py, P[f, 2] - pz
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            if not dist <= radius:
                continue
            inv = max(dist, eps)
            ux, uy, uz = dx / inv, dy / inv, dz / inv
            mx, my, mz = Nn[f, 0], Nn[f, 1], Nn[f, 2]
            mask[i, j] = True
            ppf[i, j, 0] = dist / radius
            ppf[i, j, 1] = np.arccos(min(max(nx * ux + ny * uy + nz * uz, -one), one)) / pi
            ppf[i, j, 2] = np.arccos(min(max(mx * ux + my * uy + mz * uz, -one), one)) / pi
            ppf[i, j, 3] = np.arccos(min(max(nx * mx + ny * my + nz * mz, -one), one)) / pi
            for c in range(3):
                ctx_color[i, j, c] = np.float32(C[f, c]) / np.float32(255.0)
    return q_color, ctx_color, ppf, mask


def color_to_input(color: np.ndarray) -> np.ndarray:
    """uint8 or [0, 1] float RGB -> network input in [-0.5, 0.5] (the authors' scaling)."""
    c = np.asarray(color)
    c = c.astype(np.float32) / 255.0 if c.dtype == np.uint8 else c.astype(np.float32)
    return c - 0.5


@dataclass
class ContextSample:
    """Context of Q query pixels.

    Attributes:
        query_color: (Q, 3) float32 RGB in [0, 1].
        context_color: (Q, N, 3) float32 RGB in [0, 1] (0 where masked).
        ppf: (Q, N, 4) float32, distance divided by the level radius, angles divided by pi (0 where masked).
        mask: (Q, N) bool, True for a usable context point.
        enough: (Q,) bool, at least ``min_points`` usable context points.
    """

    query_color: np.ndarray
    context_color: np.ndarray
    ppf: np.ndarray
    mask: np.ndarray
    enough: np.ndarray

    def network_inputs(self, color_gain: np.ndarray | None = None, color_bias: np.ndarray | None = None):
        """(query (Q, 3), context (Q, N, 7), mask (Q, N)) float32 arrays, with an optional per-query colour
        jitter ``c * gain + bias`` (gain, bias: (Q, 3)) applied identically to a query and its context."""
        qc, cc = self.query_color, self.context_color
        if color_gain is not None:
            qc = np.clip(qc * color_gain + color_bias, 0.0, 1.0)
            cc = np.clip(cc * color_gain[:, None] + color_bias[:, None], 0.0, 1.0)
        ctx = np.concatenate([color_to_input(cc), self.ppf], axis=-1)
        ctx *= self.mask[..., None]
        return color_to_input(qc), ctx.astype(np.float32), self.mask


def sample_context(color: np.ndarray, points: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                   fx: float, image_index: np.ndarray, rc: np.ndarray, pattern: np.ndarray,
                   radius: float, extent: float, min_points: int = 8) -> ContextSample:
    """Gather the context of query pixels from a stack of sub-images (vectorized over queries and points).

    Args:
        color, points, normals, valid: (F, h, w, ...) stacked sub-images (see :class:`PreparedImage`).
        fx: focal length of the sub-images, pixels.
        image_index: (Q,) int image of each query; rc: (Q, 2) int (row, col) of each query.
        pattern: (N, 2) unit-disc offsets (dx, dy) of the level.
        radius: metres; context points farther than this in 3-D from the query are masked.
        extent: metres at 1 m depth covered by the pattern's unit radius; the pixel offset of pattern
            point o for a query at depth z is ``o * fx * extent / z``.
        min_points: fewer usable context points than this marks a query as not ``enough``.
    """
    F, h, w = valid.shape
    q_color, ctx_color, ppf, mask = _context_kernel(
        np.ascontiguousarray(color.reshape(-1, 3), np.uint8), np.ascontiguousarray(points.reshape(-1, 3), np.float32),
        np.ascontiguousarray(normals.reshape(-1, 3), np.float32), np.ascontiguousarray(valid.reshape(-1), np.bool_), h, w,
        np.asarray(image_index, np.int64), np.ascontiguousarray(rc, np.int64), np.ascontiguousarray(pattern, np.float32),
        np.float32(fx * extent), np.float32(radius))
    return ContextSample(q_color, ctx_color, ppf, mask, mask.sum(axis=1) >= min_points)
