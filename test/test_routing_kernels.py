"""The compiled context sampling and the packed context MLP against their plain array forms.

References (kept here, not in the library): sample_context as broadcast NumPy over queries x pattern
points, and the context branch run on every (query, point) row with masked rows zeroed before the
max-pool. The library must give the same masks and colours, the same point-pair features to float32
rounding, and the same embeddings and gradients.
"""

import numpy as np
import torch

from _analytic_room import AnalyticRoom, look_at, small_intrinsics
from nr_reloc.features import context_pattern, normals_from_points, point_pair_features, prepare_image, sample_context
from nr_reloc.routing import RoutingNetwork, RoutingNetworkConfig


def reference_sample_context(color, points, normals, valid, fx, image_index, rc, pattern, radius, extent, min_points=8):
    F, h, w = valid.shape
    fi = np.asarray(image_index, dtype=np.int64)
    r0, c0 = rc[:, 0].astype(np.int64), rc[:, 1].astype(np.int64)
    q_flat = (fi * h + r0) * w + c0
    P, Nn, C, V = points.reshape(-1, 3), normals.reshape(-1, 3), color.reshape(-1, 3), valid.reshape(-1)
    pq, nq = P[q_flat], Nn[q_flat]
    z = np.maximum(pq[:, 2], 1e-3)
    scale = (fx * extent / z)[:, None]
    cc = np.rint(c0[:, None] + pattern[None, :, 0] * scale).astype(np.int64)
    rr = np.rint(r0[:, None] + pattern[None, :, 1] * scale).astype(np.int64)
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    flat = (fi[:, None] * h + np.clip(rr, 0, h - 1)) * w + np.clip(cc, 0, w - 1)
    mask = inside & V[flat]
    ppf = point_pair_features(pq[:, None], nq[:, None], P[flat], Nn[flat])
    mask &= ppf[..., 0] <= radius
    ppf[..., 0] /= radius
    ppf[..., 1:] /= np.pi
    ppf *= mask[..., None]
    ctx_color = C[flat].astype(np.float32) / 255.0 * mask[..., None]
    return C[q_flat].astype(np.float32) / 255.0, ctx_color, ppf, mask


def reference_smallest_eigenvector(C: np.ndarray) -> np.ndarray:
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


def reference_normals(points_cam, valid, window=5, min_neighbours=6):
    import cv2

    w = valid.astype(np.float64)
    p = points_cam.astype(np.float64) * w[..., None]
    box = lambda a: cv2.boxFilter(a, -1, (window, window), normalize=False, borderType=cv2.BORDER_CONSTANT)
    s0 = box(w)
    s1 = np.stack([box(p[..., i]) for i in range(3)], axis=-1)
    idx = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    s2 = np.stack([box(p[..., i] * points_cam[..., j]) for i, j in idx], axis=-1)
    ok = valid & (s0 >= min_neighbours)
    n = np.maximum(s0[ok], 1.0)[:, None]
    mean, m2 = s1[ok] / n, s2[ok] / n
    cov = np.empty((len(n), 3, 3))
    for c, (i, j) in enumerate(idx):
        cov[:, i, j] = cov[:, j, i] = m2[:, c] - mean[:, i] * mean[:, j]
    nrm = reference_smallest_eigenvector(cov)
    nrm[np.einsum("ij,ij->i", nrm, points_cam[ok]) > 0] *= -1
    out = np.zeros(points_cam.shape, np.float32)
    out[ok] = nrm
    return out, ok


def _stack(n=3):
    room = AnalyticRoom()
    views = [([3.0, 2.8, 1.5], [1.2, 0.8, 0.6]), ([0.6, 0.5, 1.6], [3.0, 2.5, 0.8]), ([2.0, 0.5, 1.2], [1.0, 3.0, 0.5])]
    ims = [prepare_image(room.frame(look_at(*v), small_intrinsics(), noise_std=0.003), stride=2) for v in views[:n]]
    return ims


def test_context_sampling_equals_the_array_form():
    ims = _stack()
    color = np.stack([im.color for im in ims])
    points = np.stack([im.points_cam for im in ims])
    normals = np.stack([im.normals for im in ims])
    valid = np.stack([im.valid for im in ims])
    rng = np.random.default_rng(0)
    fi = rng.integers(0, len(ims), 700)
    rc = np.stack([rng.integers(0, valid.shape[1], 700), rng.integers(0, valid.shape[2], 700)], 1)
    rc[::7] = [0, 0]  # image corners: pattern points fall outside
    for radius, extent in ((0.3, 0.2), (1.0, 0.5)):
        pattern = context_pattern(40, 3)
        got = sample_context(color, points, normals, valid, ims[0].intrinsics.fx, fi, rc, pattern, radius, extent, 6)
        qc, cc, ppf, mask = reference_sample_context(color, points, normals, valid, ims[0].intrinsics.fx, fi, rc, pattern,
                                                     radius, extent)
        np.testing.assert_array_equal(got.mask, mask)
        assert 0.2 < mask.mean() < 0.95  # masked and usable points both occur
        np.testing.assert_array_equal(got.query_color, qc)
        np.testing.assert_array_equal(got.context_color, cc)
        np.testing.assert_allclose(got.ppf, ppf, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(got.enough, mask.sum(axis=1) >= 6)


def test_packed_context_branch_gives_the_dense_embeddings_and_gradients():
    torch.manual_seed(0)
    net = RoutingNetwork(RoutingNetworkConfig(n_context=24, query_widths=(16, 16), context_widths=(16, 32),
                                              classifier_widths=(32, 32), hyper_widths=(16,)), depth=1, branching=4)
    q = torch.rand(50, 3) - 0.5
    ctx = torch.rand(50, 24, 7) - 0.5
    mask = torch.rand(50, 24) < 0.5
    mask[3] = False  # a query without any usable context point
    ctx = ctx * mask[..., None]

    def dense(query, context, m):
        c = net.context_mlp(context) * m.unsqueeze(-1).to(context.dtype)
        return torch.cat([net.query_mlp(query), c.amax(dim=1)], dim=1)

    a = net.encode(q, ctx, mask)
    a.square().sum().backward()
    grads_a = [p.grad.clone() for p in net.context_mlp.parameters()]
    net.zero_grad()
    b = dense(q, ctx, mask)
    b.square().sum().backward()
    grads_b = [p.grad.clone() for p in net.context_mlp.parameters()]
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    assert torch.all(a[3, 16:] == 0)
    for ga, gb in zip(grads_a, grads_b):
        torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-4)


def test_normals_equal_the_array_form():
    room = AnalyticRoom()
    for view in (([3.0, 2.8, 1.5], [1.2, 0.8, 0.6]), ([0.6, 0.5, 1.6], [3.0, 2.5, 0.8])):
        im = prepare_image(room.frame(look_at(*view), small_intrinsics(), noise_std=0.003), stride=1)
        valid = im.valid.copy()
        valid[::3, ::5] = False  # holes: windows with few neighbours
        got, ok = normals_from_points(im.points_cam, valid)
        ref, ok_ref = reference_normals(im.points_cam, valid)
        np.testing.assert_array_equal(ok, ok_ref)
        assert 0.3 < ok.mean() < 1.0
        np.testing.assert_allclose(got, ref, atol=1e-5)
