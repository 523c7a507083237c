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
import numpy as np

from nr_reloc.camera import Intrinsics, backproject
from nr_reloc.datasets.frame import Frame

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

    Vectorized with box filters of the point moments, then one batched 3x3 eigen-decomposition.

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
    ok = valid & (s0 >= min_neighbours)
    n = np.maximum(s0[ok], 1.0)[:, None]
    mean = s1[ok] / n
    m2 = s2[ok] / n
    cov = np.empty((len(n), 3, 3))
    for c, (i, j) in enumerate(idx):
        cov[:, i, j] = cov[:, j, i] = m2[:, c] - mean[:, i] * mean[:, j]
    nrm = smallest_eigenvector_sym3(cov)
    flip = np.einsum("ij,ij->i", nrm, points_cam[ok]) > 0
    nrm[flip] *= -1
    out = np.zeros(points_cam.shape, np.float32)
    out[ok] = nrm
    return out, ok


def smallest_eigenvector_sym3(C: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each symmetric 3x3 matrix in ``C`` (M, 3, 3).

    Closed form (trigonometric eigenvalues, then the largest cross product of two rows of C - lambda I),
    several times faster than a batched ``eigh`` for the ~20k normals of a sub-image.
    """
    C = np.asarray(C, dtype=np.float64)
    a00, a11, a22 = C[:, 0, 0], C[:, 1, 1], C[:, 2, 2]
    a01, a02, a12 = C[:, 0, 1], C[:, 0, 2], C[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 ** 2 + a02 ** 2 + a12 ** 2
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    M = C - lam[:, None, None] * np.eye(3)
    crosses = np.stack([np.cross(M[:, 0], M[:, 1]), np.cross(M[:, 0], M[:, 2]), np.cross(M[:, 1], M[:, 2])], axis=1)
    norms = np.linalg.norm(crosses, axis=2)
    best = np.argmax(norms, axis=1)
    v = crosses[np.arange(len(C)), best]
    n = norms[np.arange(len(C)), best]
    # Isotropic neighbourhoods have no preferred normal; fall back to the optical axis.
    v = np.where(n[:, None] > 1e-30, v / np.maximum(n, 1e-300)[:, None], np.array([0.0, 0.0, 1.0]))
    return v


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
    fi = np.asarray(image_index, dtype=np.int64)
    r0, c0 = rc[:, 0].astype(np.int64), rc[:, 1].astype(np.int64)
    q_flat = (fi * h + r0) * w + c0
    P = points.reshape(-1, 3)
    Nn = normals.reshape(-1, 3)
    C = color.reshape(-1, 3)
    V = valid.reshape(-1)
    pq, nq = P[q_flat], Nn[q_flat]
    z = np.maximum(pq[:, 2], 1e-3)
    scale = (fx * extent / z)[:, None]
    cc = np.rint(c0[:, None] + pattern[None, :, 0] * scale).astype(np.int64)
    rr = np.rint(r0[:, None] + pattern[None, :, 1] * scale).astype(np.int64)
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    flat = (fi[:, None] * h + np.clip(rr, 0, h - 1)) * w + np.clip(cc, 0, w - 1)
    mask = inside & V[flat]
    pc, nc = P[flat], Nn[flat]
    ppf = point_pair_features(pq[:, None], nq[:, None], pc, nc)
    mask &= ppf[..., 0] <= radius
    ppf[..., 0] /= radius
    ppf[..., 1:] /= np.pi
    ppf *= mask[..., None]
    ctx_color = C[flat].astype(np.float32) / 255.0 * mask[..., None]
    q_color = C[q_flat].astype(np.float32) / 255.0
    return ContextSample(q_color, ctx_color, ppf, mask, mask.sum(axis=1) >= min_points)
