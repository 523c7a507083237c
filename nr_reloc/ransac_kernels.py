"""Compiled kernels of preemptive RANSAC (nr_reloc.ransac): hypothesis scoring and LM refinement.

Both run over hypotheses x sampled queries x each query's valid modes in one pass, without the
(H,S,K) temporaries the array form needs; scoring keeps the hypotheses in the innermost loop so the
compiler vectorizes over them. Everything is float64. numba compiles them on first use and caches
the machine code beside this file (or in the user's cache directory when that is not writable).

Shared argument conventions:
    T: (H,4,4) float64 ``T_world_cam`` poses.
    points: (Q,3) float64 camera-frame query points, metres.
    idx: (S,) int64 indices of the sampled queries.
    mu: (Q,K,3) float64 mode means (world frame); only the first ``count[q]`` slots of query q are read.
    info6: (Q,K,6) float64 mode information matrices as (a00, a01, a02, a11, a12, a22).
    count: (Q,) int64 valid modes per query (valid slots come first).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def truncated_energies(T, points, idx, mu, info6, count, cap):
    """Mean over the sampled queries of min(cap, min over modes of the squared Mahalanobis distance).

    Returns:
        (H,) float64 energies (a query without valid modes costs ``cap``).
    """
    n_h = T.shape[0]
    acc = np.zeros(n_h)
    best = np.empty(n_h)
    x0 = np.empty(n_h)
    x1 = np.empty(n_h)
    x2 = np.empty(n_h)
    r = np.empty((12, n_h))
    for h in range(n_h):
        for i in range(3):
            for j in range(3):
                r[3 * i + j, h] = T[h, i, j]
            r[9 + i, h] = T[h, i, 3]
    for s in range(idx.shape[0]):
        q = idx[s]
        p0, p1, p2 = points[q, 0], points[q, 1], points[q, 2]
        for h in range(n_h):
            x0[h] = r[0, h] * p0 + r[1, h] * p1 + r[2, h] * p2 + r[9, h]
            x1[h] = r[3, h] * p0 + r[4, h] * p1 + r[5, h] * p2 + r[10, h]
            x2[h] = r[6, h] * p0 + r[7, h] * p1 + r[8, h] * p2 + r[11, h]
            best[h] = cap
        for k in range(count[q]):
            m0, m1, m2 = mu[q, k, 0], mu[q, k, 1], mu[q, k, 2]
            a00, a01, a02 = info6[q, k, 0], info6[q, k, 1], info6[q, k, 2]
            a11, a12, a22 = info6[q, k, 3], info6[q, k, 4], info6[q, k, 5]
            for h in range(n_h):
                d0 = x0[h] - m0
                d1 = x1[h] - m1
                d2 = x2[h] - m2
                e = a00 * d0 * d0 + a11 * d1 * d1 + a22 * d2 * d2 + 2.0 * (a01 * d0 * d1 + a02 * d0 * d2 + a12 * d1 * d2)
                best[h] = min(best[h], e)
        for h in range(n_h):
            acc[h] += max(best[h], 0.0)
    return acc / max(idx.shape[0], 1)


@njit(cache=True, error_model="numpy")
def assign_nearest(T, points, idx, mu, count, threshold2):
    """Each pose's nearest mode (Euclidean) for each sampled query, and whether it is an inlier.

    Returns:
        mode (H,S) int64 nearest mode slot (-1 when the query has no valid mode or is farther
        than ``sqrt(threshold2)`` from all of them), n_inliers (H,) int64.
    """
    n_h, n_s = T.shape[0], idx.shape[0]
    mode = np.full((n_h, n_s), -1, np.int64)
    n_inl = np.zeros(n_h, np.int64)
    for h in range(n_h):
        for s in range(n_s):
            q = idx[s]
            p0, p1, p2 = points[q, 0], points[q, 1], points[q, 2]
            x0 = T[h, 0, 0] * p0 + T[h, 0, 1] * p1 + T[h, 0, 2] * p2 + T[h, 0, 3]
            x1 = T[h, 1, 0] * p0 + T[h, 1, 1] * p1 + T[h, 1, 2] * p2 + T[h, 1, 3]
            x2 = T[h, 2, 0] * p0 + T[h, 2, 1] * p1 + T[h, 2, 2] * p2 + T[h, 2, 3]
            best_d, best_k = np.inf, -1
            for k in range(count[q]):
                d0, d1, d2 = x0 - mu[q, k, 0], x1 - mu[q, k, 1], x2 - mu[q, k, 2]
                d = d0 * d0 + d1 * d1 + d2 * d2
                if d < best_d:
                    best_d, best_k = d, k
            if best_k >= 0 and best_d <= threshold2:
                mode[h, s] = best_k
                n_inl[h] += 1
    return mode, n_inl


@njit(cache=True, error_model="numpy")
def _cost_terms(T, points, idx, mu, info6, mode, h, hess, grad, need_terms):
    """0.5 * sum of squared Mahalanobis distances of pose T (4,4) over the inliers of hypothesis h;
    with ``need_terms`` also J^T J into hess (6,6) and J^T r into grad (6,).

    The residual of an inlier is W d (d = T p - mu, W^T W = info), with Jacobian J = W [I, -[x]x]
    for the update exp(delta) T. Both products are formed from info directly: J^T r = [g, x X g]
    with g = info d, and J^T J = [[info, M^T], [M, -M [x]x]] with M = [x]x info, which takes about
    half the arithmetic of accumulating the three rows of J.
    """
    cost = 0.0
    if need_terms:
        hess[:, :] = 0.0
        grad[:] = 0.0
    for s in range(idx.shape[0]):
        k = mode[h, s]
        if k < 0:
            continue
        q = idx[s]
        p0, p1, p2 = points[q, 0], points[q, 1], points[q, 2]
        x0 = T[0, 0] * p0 + T[0, 1] * p1 + T[0, 2] * p2 + T[0, 3]
        x1 = T[1, 0] * p0 + T[1, 1] * p1 + T[1, 2] * p2 + T[1, 3]
        x2 = T[2, 0] * p0 + T[2, 1] * p1 + T[2, 2] * p2 + T[2, 3]
        d0, d1, d2 = x0 - mu[q, k, 0], x1 - mu[q, k, 1], x2 - mu[q, k, 2]
        a00, a01, a02 = info6[q, k, 0], info6[q, k, 1], info6[q, k, 2]
        a11, a12, a22 = info6[q, k, 3], info6[q, k, 4], info6[q, k, 5]
        g0 = a00 * d0 + a01 * d1 + a02 * d2
        g1 = a01 * d0 + a11 * d1 + a12 * d2
        g2 = a02 * d0 + a12 * d1 + a22 * d2
        cost += 0.5 * (d0 * g0 + d1 * g1 + d2 * g2)
        if not need_terms:
            continue
        grad[0] += g0
        grad[1] += g1
        grad[2] += g2
        grad[3] += x1 * g2 - x2 * g1
        grad[4] += x2 * g0 - x0 * g2
        grad[5] += x0 * g1 - x1 * g0
        # Upper triangle only; the lower one is mirrored at the end.
        hess[0, 0] += a00
        hess[0, 1] += a01
        hess[0, 2] += a02
        hess[1, 1] += a11
        hess[1, 2] += a12
        hess[2, 2] += a22
        # M = [x]x info, [x]x = [[0, -x2, x1], [x2, 0, -x0], [-x1, x0, 0]].
        m00, m01, m02 = x1 * a02 - x2 * a01, x1 * a12 - x2 * a11, x1 * a22 - x2 * a12
        m10, m11, m12 = x2 * a00 - x0 * a02, x2 * a01 - x0 * a12, x2 * a02 - x0 * a22
        m20, m21, m22 = x0 * a01 - x1 * a00, x0 * a11 - x1 * a01, x0 * a12 - x1 * a02
        hess[0, 3] += m00
        hess[0, 4] += m10
        hess[0, 5] += m20
        hess[1, 3] += m01
        hess[1, 4] += m11
        hess[1, 5] += m21
        hess[2, 3] += m02
        hess[2, 4] += m12
        hess[2, 5] += m22
        hess[3, 3] += m02 * x1 - m01 * x2
        hess[3, 4] += m00 * x2 - m02 * x0
        hess[3, 5] += m01 * x0 - m00 * x1
        hess[4, 4] += m10 * x2 - m12 * x0
        hess[4, 5] += m11 * x0 - m10 * x1
        hess[5, 5] += m21 * x0 - m20 * x1
    if need_terms:
        for a in range(6):
            for b in range(a):
                hess[a, b] = hess[b, a]
    return cost


@njit(cache=True, error_model="numpy")
def _se3_exp(xi, out):
    """Twist (t, axis-angle) (6,) -> (4,4) into ``out``, as nr_reloc.geometry.se3_exp."""
    wx, wy, wz = xi[3], xi[4], xi[5]
    th = np.sqrt(wx * wx + wy * wy + wz * wz)
    inv = 1.0 / max(th, 1e-12)
    kx, ky, kz = wx * inv, wy * inv, wz * inv
    s, c = np.sin(th), 1.0 - np.cos(th)
    # R = I + s K + c K^2 with K the cross-product matrix of the unit axis.
    out[0, 0] = 1.0 + c * (-ky * ky - kz * kz)
    out[0, 1] = -s * kz + c * kx * ky
    out[0, 2] = s * ky + c * kx * kz
    out[1, 0] = s * kz + c * kx * ky
    out[1, 1] = 1.0 + c * (-kx * kx - kz * kz)
    out[1, 2] = -s * kx + c * ky * kz
    out[2, 0] = -s * ky + c * kx * kz
    out[2, 1] = s * kx + c * ky * kz
    out[2, 2] = 1.0 + c * (-kx * kx - ky * ky)
    out[0, 3], out[1, 3], out[2, 3] = xi[0], xi[1], xi[2]
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit(cache=True, error_model="numpy")
def levenberg_marquardt(T, points, idx, mu, info6, mode, n_inl, iterations, lam0, min_inliers):
    """LM on the Mahalanobis residuals of each pose's inliers (``mode`` from :func:`assign_nearest`).

    Per iteration every active pose (at least ``min_inliers`` inliers) tries the damped step
    ``(H + lam diag(H) + 1e-9 I) delta = -g``, ``T <- exp(delta) T``; a step that lowers the cost is
    kept and divides lam by 10, otherwise lam grows 10x. The loop ends early when no pose improved.

    Returns:
        T (H,4,4) refined poses, hess (H,6,6) J^T J at them, cost (H,) final costs.
    """
    n_h = T.shape[0]
    T = T.copy()
    hess = np.zeros((n_h, 6, 6))
    grad = np.zeros((n_h, 6))
    cost = np.zeros(n_h)
    lam = np.full(n_h, lam0)
    active = n_inl >= min_inliers
    for h in range(n_h):
        cost[h] = _cost_terms(T[h], points, idx, mu, info6, mode, h, hess[h], grad[h], True)
    T_try = np.empty((4, 4))
    step = np.empty((4, 4))
    damp = np.empty((6, 6))
    for _ in range(iterations):
        any_better = False
        for h in range(n_h):
            if not active[h]:
                lam[h] *= 10.0
                continue
            for a in range(6):
                for b in range(6):
                    damp[a, b] = hess[h, a, b]
                damp[a, a] += lam[h] * hess[h, a, a] + 1e-9
            delta = -np.linalg.solve(damp, grad[h])
            _se3_exp(delta, step)
            T_try[:, :] = step @ T[h]
            c_try = _cost_terms(T_try, points, idx, mu, info6, mode, h, hess[h], grad[h], False)
            if c_try < cost[h]:
                T[h] = T_try
                lam[h] *= 0.1
                any_better = True
                cost[h] = _cost_terms(T[h], points, idx, mu, info6, mode, h, hess[h], grad[h], True)
            else:
                lam[h] *= 10.0
        if not any_better:
            break
    return T, hess, cost


@njit(cache=True, error_model="numpy")
def _pick_mode(cdf, count, q, u):
    """Mode slot of query q for the uniform draw u: the first slot whose cumulative weight reaches u."""
    k = 0
    n = count[q]
    while k < n - 1 and cdf[q, k] < u:
        k += 1
    return k


@njit(cache=True, error_model="numpy")
def _rigid(pa, pb, ma, mb, min_camera, min_world, tolerance):
    dc = np.sqrt((pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2)
    dw = np.sqrt((ma[0] - mb[0]) ** 2 + (ma[1] - mb[1]) ** 2 + (ma[2] - mb[2]) ** 2)
    return dc >= min_camera and dw >= min_world and abs(dc - dw) <= tolerance


@njit(cache=True, error_model="numpy")
def rigid_pairs(points, mu, cdf, count, qi, u, min_camera, min_world, tolerance):
    """Modes for random query pairs and whether each pair is rigid.

    Args:
        cdf: (Q,K) cumulative mode sampling weights per query (normalized to end at 1).
        qi: (n,2) int64 query indices; u: (n,2) uniform draws that pick each one's mode.
    Returns:
        ki (n,2) int64 mode slots, ok (n,) bool: distinct queries, both pairwise distances above
        their minimum and agreeing within ``tolerance``.
    """
    n = qi.shape[0]
    ki = np.empty((n, 2), np.int64)
    ok = np.zeros(n, np.bool_)
    for i in range(n):
        a, b = qi[i, 0], qi[i, 1]
        ka = _pick_mode(cdf, count, a, u[i, 0])
        kb = _pick_mode(cdf, count, b, u[i, 1])
        ki[i, 0], ki[i, 1] = ka, kb
        ok[i] = a != b and _rigid(points[a], points[b], mu[a, ka], mu[b, kb], min_camera, min_world, tolerance)
    return ki, ok


@njit(cache=True, error_model="numpy")
def first_rigid_third(points, mu, cdf, count, qi, ki, q3, u3, min_camera, min_world, tolerance):
    """For each rigid pair, the first of its candidate third points that keeps the triple rigid.

    Args:
        qi, ki: (M,2) int64 queries and mode slots of rigid pairs.
        q3: (M,T) int64 candidate third queries; u3: (M,T) draws picking their modes.
    Returns:
        first (M,) int64 index into T of the first rigid third (-1: none), k3 (M,) int64 its mode slot.
    """
    m, n_t = q3.shape
    first = np.full(m, -1, np.int64)
    k3 = np.zeros(m, np.int64)
    for i in range(m):
        a, b = qi[i, 0], qi[i, 1]
        ma, mb = mu[a, ki[i, 0]], mu[b, ki[i, 1]]
        for j in range(n_t):
            c = q3[i, j]
            kc = _pick_mode(cdf, count, c, u3[i, j])
            if c == a or c == b:
                continue
            mc = mu[c, kc]
            if (_rigid(points[c], points[a], mc, ma, min_camera, min_world, tolerance)
                    and _rigid(points[c], points[b], mc, mb, min_camera, min_world, tolerance)):
                first[i], k3[i] = j, kc
                break
    return first, k3


@njit(cache=True, error_model="numpy")
def information(covs, count):
    """Information matrices of the valid modes (closed-form 3x3 inverse).

    Args:
        covs: (Q,K,3,3) float64 mode covariances (positive definite in the first count[q] slots).
    Returns:
        info6 (Q,K,6) (a00, a01, a02, a11, a12, a22) of inv(cov), symmetrized. Slots past
        count[q] hold the identity.
    """
    n_q, n_k = covs.shape[0], covs.shape[1]
    info6 = np.zeros((n_q, n_k, 6))
    for q in range(n_q):
        for k in range(n_k):
            if k >= count[q]:
                info6[q, k, 0] = info6[q, k, 3] = info6[q, k, 5] = 1.0
                continue
            c = covs[q, k]
            s00, s11, s22 = c[0, 0], c[1, 1], c[2, 2]
            s01, s02, s12 = 0.5 * (c[0, 1] + c[1, 0]), 0.5 * (c[0, 2] + c[2, 0]), 0.5 * (c[1, 2] + c[2, 1])
            # Adjugate / determinant.
            b00 = s11 * s22 - s12 * s12
            b01 = s02 * s12 - s01 * s22
            b02 = s01 * s12 - s02 * s11
            b11 = s00 * s22 - s02 * s02
            b12 = s01 * s02 - s00 * s12
            b22 = s00 * s11 - s01 * s01
            inv_det = 1.0 / (s00 * b00 + s01 * b01 + s02 * b02)
            info6[q, k, 0], info6[q, k, 1], info6[q, k, 2] = b00 * inv_det, b01 * inv_det, b02 * inv_det
            info6[q, k, 3], info6[q, k, 4], info6[q, k, 5] = b11 * inv_det, b12 * inv_det, b22 * inv_det
    return info6
