"""Fixed-radius nearest-neighbour search on a cell grid, and point-to-plane ICP on it.

The scene model does not change between frames, so its ICP targets are bucketed once, in cubic
cells as large as the correspondence distance of the stage that uses them: the nearest target
point within that distance of a query lies in one of the 27 cells around the query's cell. The
cells are kept as one sorted array of integer keys (x-major, z-minor), so a column (x, y) of cells
is one contiguous range (looked up in a table of column starts) and its three cells around the
query a sub-range found by one short binary search.

:func:`PointGrid.icp` is the point-to-plane ICP of Open3D's ``registration_icp`` (legacy pipeline:
nearest target point within the correspondence distance, Gauss-Newton step with the update
``Rz(c) Ry(b) Rx(a)``, stop when neither fitness nor inlier RMSE changes by 1e-6), without its
k-d tree build on every call.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_NO_BOX = np.array([[-np.inf] * 3, [np.inf] * 3])


class PointGrid:
    """Target points (and normals) bucketed in cells of edge ``cell`` metres (built once)."""

    def __init__(self, points: np.ndarray, cell: float, normals: np.ndarray | None = None):
        """
        Args:
            points: (P,3) world points, metres.
            cell: cell edge, metres: the largest search radius the grid answers (exactly). The
                table of column starts holds one entry per (x, y) cell of the points' box.
            normals: (P,3) beside them, or None (no ICP).
        """
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if len(pts) == 0 or not cell > 0:
            raise ValueError(f"a point grid needs points and a positive cell size, got {len(pts)} points, cell {cell}")
        self.cell = float(cell)
        c = np.floor(pts / self.cell).astype(np.int64)
        # One empty cell on each side, so the neighbours of any cell inside are inside too.
        self.origin = c.min(axis=0) - 1
        c -= self.origin
        self.dims = c.max(axis=0) + 2
        keys = (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]
        self.order = np.argsort(keys, kind="stable")
        self.keys = np.ascontiguousarray(keys[self.order])
        self.points = np.ascontiguousarray(pts[self.order])
        # Start of each column (x, y) in the sorted points (a column is contiguous), and its end.
        cols = np.bincount(self.keys // self.dims[2], minlength=int(self.dims[0] * self.dims[1]))
        self.columns = np.concatenate([[0], np.cumsum(cols)]).astype(np.int64)
        self.normals = None if normals is None else np.ascontiguousarray(np.asarray(normals, np.float64).reshape(-1, 3)[self.order])

    def __len__(self) -> int:
        return len(self.points)

    def _check(self, radius: float) -> float:
        if not 0 < radius <= self.cell:
            raise ValueError(f"search radius {radius} must be positive and at most the cell size {self.cell}")
        return float(radius)

    def nearest(self, query: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Nearest grid point within ``radius`` of each query (N,3): (N,) distances (inf where
        none) and (N,) indices into the points as given (-1 where none)."""
        q = np.ascontiguousarray(np.asarray(query, np.float64).reshape(-1, 3))
        d2, j = _nearest(q, self.keys, self.columns, self.points, self.origin, self.dims, self.cell, self._check(radius) ** 2, _NO_BOX)
        ok = j >= 0
        idx = np.where(ok, self.order[np.maximum(j, 0)], -1)
        return np.where(ok, np.sqrt(d2), np.inf), idx

    def within(self, query: np.ndarray, radius: float) -> np.ndarray:
        """(N,) bool: whether some grid point lies within ``radius`` of each query (N,3) (the search
        stops at the first one found, so this is faster than :meth:`nearest`)."""
        q = np.ascontiguousarray(np.asarray(query, np.float64).reshape(-1, 3))
        return _any_within(q, self.keys, self.columns, self.points, self.origin, self.dims, self.cell, self._check(radius) ** 2, _NO_BOX)

    def count_in_box(self, lo: np.ndarray, hi: np.ndarray) -> int:
        """Number of grid points inside the axis-aligned box [lo, hi]."""
        return int(_count_in_box(self.points, np.asarray(lo, np.float64), np.asarray(hi, np.float64)))

    def icp(self, source: np.ndarray, T0: np.ndarray, max_distance: float, max_iterations: int,
            box: np.ndarray | None = None) -> np.ndarray:
        """Point-to-plane ICP of source points (N,3) onto the grid's points and normals from the
        initial (4,4) transform ``T0``; only target points inside ``box`` ((2,3) lo, hi; None = all)
        are correspondences. Returns the (4,4) transform (Open3D ``registration_icp`` semantics)."""
        if self.normals is None:
            raise ValueError("point-to-plane ICP needs the target normals")
        src = np.ascontiguousarray(np.asarray(source, np.float64).reshape(-1, 3))
        b = _NO_BOX if box is None else np.ascontiguousarray(np.asarray(box, np.float64).reshape(2, 3))
        return _icp(src, np.ascontiguousarray(np.asarray(T0, np.float64)), self.keys, self.columns, self.points, self.normals, self.origin,
                    self.dims, self.cell, self._check(max_distance), int(max_iterations), b)


# The 9 columns around a query's: its own first, so that a close match prunes the others.
_COLUMNS = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)], np.int64)


@njit(cache=True, nogil=True)
def _gap2(x, lo, cell):
    """Squared distance from coordinate x to the interval [lo, lo + cell]."""
    if x < lo:
        return (lo - x) ** 2
    if x > lo + cell:
        return (x - lo - cell) ** 2
    return 0.0


@njit(cache=True, nogil=True)
def _nearest_one(x, y, z, keys, columns, pts, origin, dims, cell, r2, box, guess, first_hit=False):
    """(squared distance, sorted index) of the nearest grid point in ``box`` within sqrt(r2); (inf, -1) if none.
    ``guess`` (a sorted index in ``box``, or -1) is a likely answer, to prune the search with. With
    ``first_hit`` the first point found within sqrt(r2) is returned instead of the nearest."""
    cx = np.int64(np.floor(x / cell)) - origin[0]
    cy = np.int64(np.floor(y / cell)) - origin[1]
    cz = np.int64(np.floor(z / cell)) - origin[2]
    best = np.inf
    bj = -1
    if guess >= 0:
        d2 = (pts[guess, 0] - x) ** 2 + (pts[guess, 1] - y) ** 2 + (pts[guess, 2] - z) ** 2
        if d2 <= r2:
            best = d2
            bj = guess
    # Points occupy cells 1 .. dims-2: a query cell outside 0 .. dims-1 has none around it.
    if cx < 0 or cy < 0 or cz < 0 or cx > dims[0] - 1 or cy > dims[1] - 1 or cz > dims[2] - 1:
        return best, bj
    for k in range(9):
        ix = cx + _COLUMNS[k, 0]
        iy = cy + _COLUMNS[k, 1]
        if ix < 0 or iy < 0 or ix > dims[0] - 1 or iy > dims[1] - 1:
            continue
        lim = best if best < r2 else r2
        dxy = _gap2(x, (ix + origin[0]) * cell, cell) + _gap2(y, (iy + origin[1]) * cell, cell)
        if dxy > lim:
            continue
        c = ix * dims[1] + iy
        s0 = columns[c]
        s1 = columns[c + 1]
        if s0 == s1:
            continue
        z0 = cz
        if cz > 0 and dxy + _gap2(z, (cz - 1 + origin[2]) * cell, cell) <= lim:
            z0 = cz - 1
        z1 = cz
        if cz < dims[2] - 1 and dxy + _gap2(z, (cz + 1 + origin[2]) * cell, cell) <= lim:
            z1 = cz + 1
        k0 = c * dims[2] + z0
        k1 = c * dims[2] + z1
        # First point of the column at or above cell z0 (binary search), then up to cell z1.
        a = s0
        e = s1
        while a < e:
            m = (a + e) >> 1
            if keys[m] < k0:
                a = m + 1
            else:
                e = m
        j = a
        while j < s1 and keys[j] <= k1:
            px = pts[j, 0]
            py = pts[j, 1]
            pz = pts[j, 2]
            d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
            if d2 < best and d2 <= r2 and box[0, 0] <= px <= box[1, 0] and box[0, 1] <= py <= box[1, 1] and box[0, 2] <= pz <= box[1, 2]:
                best = d2
                bj = j
                if first_hit:
                    return best, bj
            j += 1
    return best, bj


@njit(cache=True, nogil=True)
def _nearest(q, keys, columns, pts, origin, dims, cell, r2, box):
    n = q.shape[0]
    d2 = np.empty(n)
    idx = np.empty(n, np.int64)
    for i in range(n):
        d2[i], idx[i] = _nearest_one(q[i, 0], q[i, 1], q[i, 2], keys, columns, pts, origin, dims, cell, r2, box, -1)
    return d2, idx


@njit(cache=True, nogil=True)
def _any_within(q, keys, columns, pts, origin, dims, cell, r2, box):
    n = q.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        out[i] = _nearest_one(q[i, 0], q[i, 1], q[i, 2], keys, columns, pts, origin, dims, cell, r2, box, -1, True)[1] >= 0
    return out


@njit(cache=True, nogil=True)
def _count_in_box(pts, lo, hi):
    n = 0
    for j in range(pts.shape[0]):
        if (pts[j, 0] >= lo[0] and pts[j, 1] >= lo[1] and pts[j, 2] >= lo[2] and pts[j, 0] <= hi[0] and pts[j, 1] <= hi[1]
                and pts[j, 2] <= hi[2]):
            n += 1
    return n


@njit(cache=True, nogil=True)
def _correspond(cur, keys, columns, pts, origin, dims, cell, r2, box, corr):
    """Nearest target of each current source point (``corr``: on input the previous ones or -1, on
    output the new ones, -1 = none); returns (fitness, inlier RMSE)."""
    n = cur.shape[0]
    m = 0
    err2 = 0.0
    for i in range(n):
        d2, j = _nearest_one(cur[i, 0], cur[i, 1], cur[i, 2], keys, columns, pts, origin, dims, cell, r2, box, corr[i])
        corr[i] = j
        if j >= 0:
            m += 1
            err2 += d2
    if m == 0:
        return 0.0, 0.0
    return m / n, np.sqrt(err2 / m)


@njit(cache=True, nogil=True)
def _icp(src, T0, keys, columns, pts, nrm, origin, dims, cell, max_distance, max_iterations, box):
    n = src.shape[0]
    r2 = max_distance * max_distance
    T = T0.copy()
    cur = np.empty((n, 3))
    for i in range(n):
        for k in range(3):
            cur[i, k] = T[k, 0] * src[i, 0] + T[k, 1] * src[i, 1] + T[k, 2] * src[i, 2] + T[k, 3]
    corr = np.full(n, -1, np.int64)
    fit, rmse = _correspond(cur, keys, columns, pts, origin, dims, cell, r2, box, corr)
    JTJ = np.empty((6, 6))
    JTr = np.empty(6)
    J = np.empty(6)
    for _ in range(max_iterations):
        JTJ[:] = 0.0
        JTr[:] = 0.0
        m = 0
        for i in range(n):
            j = corr[i]
            if j < 0:
                continue
            m += 1
            sx, sy, sz = cur[i, 0], cur[i, 1], cur[i, 2]
            nx, ny, nz = nrm[j, 0], nrm[j, 1], nrm[j, 2]
            r = (sx - pts[j, 0]) * nx + (sy - pts[j, 1]) * ny + (sz - pts[j, 2]) * nz
            J[0] = sy * nz - sz * ny
            J[1] = sz * nx - sx * nz
            J[2] = sx * ny - sy * nx
            J[3] = nx
            J[4] = ny
            J[5] = nz
            for a in range(6):
                JTr[a] += J[a] * r
                for b in range(a, 6):
                    JTJ[a, b] += J[a] * J[b]
        U = np.eye(4)
        if m > 0:
            for a in range(6):
                for b in range(a):
                    JTJ[a, b] = JTJ[b, a]
            det = np.linalg.det(JTJ)
            if np.isfinite(det) and abs(det) >= 1e-6:
                x = np.linalg.solve(JTJ, -JTr)
                ca, sa = np.cos(x[0]), np.sin(x[0])
                cb, sb = np.cos(x[1]), np.sin(x[1])
                cc, sc = np.cos(x[2]), np.sin(x[2])
                # Rz(x2) Ry(x1) Rx(x0)
                U[0, 0] = cc * cb
                U[0, 1] = cc * sb * sa - sc * ca
                U[0, 2] = cc * sb * ca + sc * sa
                U[1, 0] = sc * cb
                U[1, 1] = sc * sb * sa + cc * ca
                U[1, 2] = sc * sb * ca - cc * sa
                U[2, 0] = -sb
                U[2, 1] = cb * sa
                U[2, 2] = cb * ca
                U[0, 3] = x[3]
                U[1, 3] = x[4]
                U[2, 3] = x[5]
        T = U @ T
        for i in range(n):
            x0, x1, x2 = cur[i, 0], cur[i, 1], cur[i, 2]
            for k in range(3):
                cur[i, k] = U[k, 0] * x0 + U[k, 1] * x1 + U[k, 2] * x2 + U[k, 3]
        fit0, rmse0 = fit, rmse
        fit, rmse = _correspond(cur, keys, columns, pts, origin, dims, cell, r2, box, corr)
        if abs(fit0 - fit) < 1e-6 and abs(rmse0 - rmse) < 1e-6:
            break
    return T
