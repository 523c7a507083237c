"""The compiled RANSAC kernels (nr_reloc.ransac_kernels) against plain array implementations.

The reference below is the straightforward NumPy form of each piece (float64, (H,S,K) arrays and
masks; the shape the solver had before the kernels), kept here and not in the library. On fixed
seeds the kernels must give the same hypotheses, the same energies and ranking, the same LM
results to 1e-6 and the same final pose; the pipeline's poses on the test room must not move by
more than 1 mm.
"""

import numpy as np
import pytest

from nr_reloc.geometry import se3_exp
from nr_reloc.ransac import PreemptiveRansac, PreemptiveRansacConfig, _Modes, _skew, _transform, kabsch

T_TRUE = se3_exp([1.2, -0.4, 0.9, 0.4, -0.7, 1.1])


def _se3_exp_batch(xi: np.ndarray) -> np.ndarray:
    """(B,6) twists (t, axis-angle) -> (B,4,4), the batched form of nr_reloc.geometry.se3_exp."""
    w = xi[:, 3:]
    th = np.linalg.norm(w, axis=1)
    k = w / np.maximum(th, 1e-12)[:, None]
    kx = _skew(k)
    s = np.sin(th)[:, None, None]
    c = (1.0 - np.cos(th))[:, None, None]
    out = np.tile(np.eye(4), (len(xi), 1, 1))
    out[:, :3, :3] = np.eye(3) + s * kx + c * (kx @ kx)
    out[:, :3, 3] = xi[:, :3]
    return out


def _reference_modes(means, covs, valid):
    info = np.linalg.inv(np.where(valid[..., None, None], covs, np.eye(3)))
    info = 0.5 * (info + np.swapaxes(info, -1, -2))
    white = np.swapaxes(np.linalg.cholesky(info), -1, -2)
    return info, white


class ReferenceRansac(PreemptiveRansac):
    """PreemptiveRansac with every kernel replaced by its array form (masks instead of counts);
    the information matrices come from the problem's own covariances (Q,K,3,3)."""

    def __init__(self, config=None, covs=None):
        super().__init__(config)
        self.covs = covs

    def solve(self, points_cam, mode_means, mode_covs, mode_valid, rng=None, mode_weights=None):
        q = len(np.asarray(points_cam).reshape(-1, 3))
        self.covs = np.asarray(mode_covs, np.float64).reshape(q, -1, 3, 3)
        return super().solve(points_cam, mode_means, mode_covs, mode_valid, rng=rng, mode_weights=mode_weights)

    def _prepare(self, modes):
        self._valid = modes.valid
        covs = np.take_along_axis(self.covs, modes.order[..., None, None], axis=1)
        self._info, self._white = _reference_modes(modes.mu, covs, modes.valid)

    def _energies(self, T, p, modes, idx):
        self._prepare(modes)
        q = _transform(T, p[idx])  # (H,S,3)
        d = q[:, :, None, :] - modes.mu[idx][None]  # (H,S,K,3)
        d2 = np.einsum("hski,skij,hskj->hsk", d, self._info[idx], d)
        d2 = np.where(self._valid[idx][None], np.maximum(d2, 0.0), np.inf)
        return np.minimum(d2.min(axis=2), self.config.energy_cap).mean(axis=1)

    def _refine(self, T, p, modes, idx, iterations):
        cfg = self.config
        self._prepare(modes)
        ps = p[idx]
        d2 = modes.euclidean2(_transform(T, ps), idx)
        best = np.argmin(d2, axis=2)
        inl = np.take_along_axis(d2, best[..., None], axis=2)[..., 0] <= cfg.inlier_threshold**2
        n_inl = inl.sum(axis=1).astype(np.float64)
        mu = modes.mu[idx[None], best]  # (H,S,3)
        white = self._white[idx[None], best]  # (H,S,3,3)
        w = inl.astype(np.float64)
        active = n_inl >= max(cfg.min_refine_inliers, 3)

        def terms(Tc):
            qc = np.matmul(ps[None], np.swapaxes(Tc[:, :3, :3], 1, 2)) + Tc[:, None, :3, 3]
            r = np.einsum("hsij,hsj->hsi", white, qc - mu)
            cost = 0.5 * np.einsum("hs,hsi,hsi->h", w, r, r)
            skew = np.zeros(qc.shape + (3,))
            skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 2] = -qc[..., 2], qc[..., 1], -qc[..., 0]
            skew = skew - np.swapaxes(skew, -1, -2)
            jac = np.concatenate([white, -white @ skew], axis=-1)  # (H,S,3,6) = W [I, -[q]x]
            hess = np.einsum("hs,hsia,hsib->hab", w, jac, jac)
            grad = np.einsum("hs,hsia,hsi->ha", w, jac, r)
            return cost, hess, grad

        lam = np.full(len(T), cfg.lm_lambda)
        T = T.copy()
        cost, hess, grad = terms(T)
        for _ in range(iterations):
            damp = hess + lam[:, None, None] * (np.eye(6) * np.diagonal(hess, axis1=1, axis2=2)[:, None, :]) + np.eye(6) * 1e-9
            delta = -np.linalg.solve(damp, grad[..., None])[..., 0]
            delta[~active] = 0.0
            T_try = _se3_exp_batch(delta) @ T
            cost_try, _, _ = terms(T_try)
            better = (cost_try < cost) & active
            T[better] = T_try[better]
            lam = np.where(better, lam * 0.1, lam * 10.0)
            if not np.any(better):
                break
            c, h, g = terms(T)
            cost[better], hess[better], grad[better] = c[better], h[better], g[better]
        return T, hess, cost, n_inl

    def _generate(self, p, modes, weights, eligible, rng):
        cfg = self.config
        count = modes.valid.sum(axis=1)
        w = np.where(modes.valid, np.maximum(weights, 0.0), 0.0)
        if not cfg.select_mode_by_weight:
            w = modes.valid.astype(np.float64)
        w = np.where(w.sum(axis=1, keepdims=True) > 0, w, modes.valid.astype(np.float64))
        cdf = np.cumsum(w, axis=1) / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)

        def pick(qi):
            u = rng.random(qi.shape)
            return np.minimum((cdf[qi] < u[..., None]).sum(axis=-1), count[qi] - 1)

        def rigid(sa, sb, da, db):
            dc, dw = np.linalg.norm(sa - sb, axis=-1), np.linalg.norm(da - db, axis=-1)
            return (dc >= cfg.min_camera_distance) & (dw >= cfg.min_world_distance) & (np.abs(dc - dw) <= cfg.rigidity_tolerance)

        found_src, found_dst, n_found = [], [], 0
        for _ in range(cfg.max_generation_batches):
            qi = eligible[rng.integers(0, len(eligible), (cfg.oversampling * cfg.n_hypotheses, 2))]
            ki = pick(qi)
            src, dst = p[qi], modes.mu[qi, ki]
            ok = (qi[:, 0] != qi[:, 1]) & rigid(src[:, 0], src[:, 1], dst[:, 0], dst[:, 1])
            qi, src, dst = qi[ok], src[ok], dst[ok]
            if len(qi) == 0:
                continue
            q3 = eligible[rng.integers(0, len(eligible), (len(qi), cfg.third_point_tries))]
            k3 = pick(q3)
            s3, d3 = p[q3], modes.mu[q3, k3]
            ok3 = ((q3 != qi[:, :1]) & (q3 != qi[:, 1:2]) & rigid(s3, src[:, None, 0], d3, dst[:, None, 0])
                   & rigid(s3, src[:, None, 1], d3, dst[:, None, 1]))
            has = ok3.any(axis=1)
            first, rows = np.argmax(ok3, axis=1)[has], np.nonzero(has)[0]
            found_src.append(np.concatenate([src[has], s3[rows, first][:, None]], axis=1))
            found_dst.append(np.concatenate([dst[has], d3[rows, first][:, None]], axis=1))
            n_found += int(has.sum())
            if n_found >= cfg.n_hypotheses:
                break
        if not found_src:
            return np.zeros((0, 4, 4))
        return kabsch(np.concatenate(found_src)[: cfg.n_hypotheses], np.concatenate(found_dst)[: cfg.n_hypotheses])


def _problem(seed, n=600, k=5, outlier_fraction=0.6):
    """Queries with up to k modes each (a random number valid, not all at the front), anisotropic
    covariances, one correct mode for the inliers."""
    rng = np.random.default_rng(seed)
    pc = rng.uniform([-1.5, -1.0, 0.8], [1.5, 1.0, 4.0], (n, 3))
    pw = pc @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]
    means = rng.uniform(pw.min(0), pw.max(0), (n, k, 3))
    valid = rng.random((n, k)) < 0.7
    inlier = rng.random(n) >= outlier_fraction
    slot = rng.integers(0, k, n)
    valid[inlier, slot[inlier]] = True
    means[inlier, slot[inlier]] = pw[inlier] + rng.normal(0, 0.01, (inlier.sum(), 3))
    a = rng.normal(0, 0.03, (n, k, 3, 3))
    covs = a @ np.swapaxes(a, -1, -2) + np.eye(3) * 1e-4
    weights = rng.uniform(0.1, 1.0, (n, k))
    return pc, means, covs, valid, weights


def _hypotheses(rng, n):
    near = np.stack([se3_exp(rng.normal(0, [0.05] * 3 + [0.03] * 3)) @ T_TRUE for _ in range(n // 2)])
    far = np.stack([se3_exp(rng.normal(0, [1.0] * 3 + [0.8] * 3)) @ T_TRUE for _ in range(n - n // 2)])
    return np.concatenate([near, far])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_energies_and_their_ranking_equal_the_reference(seed):
    pc, means, covs, valid, _ = _problem(seed)
    modes = _Modes(means, covs, valid)
    rng = np.random.default_rng(seed + 10)
    T = _hypotheses(rng, 300)
    idx = rng.choice(len(pc), 400, replace=False)
    got = PreemptiveRansac()._energies(T, pc, modes, idx)
    ref = ReferenceRansac(covs=covs)._energies(T, pc, modes, idx)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.argsort(got, kind="stable"), np.argsort(ref, kind="stable"))
    assert 0 < got.min() < got.max() <= PreemptiveRansacConfig().energy_cap


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("iterations", [0, 3, 10])
def test_levenberg_marquardt_equals_the_reference(seed, iterations):
    pc, means, covs, valid, _ = _problem(seed)
    modes = _Modes(means, covs, valid)
    rng = np.random.default_rng(seed + 20)
    T = _hypotheses(rng, 40)
    idx = rng.choice(len(pc), 500, replace=False)
    T_k, h_k, c_k, n_k = PreemptiveRansac()._refine(T, pc, modes, idx, iterations)
    T_r, h_r, c_r, n_r = ReferenceRansac(covs=covs)._refine(T, pc, modes, idx, iterations)
    np.testing.assert_array_equal(n_k, n_r)
    np.testing.assert_allclose(T_k, T_r, atol=1e-6)
    np.testing.assert_allclose(c_k, c_r, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(h_k, h_r, rtol=1e-6, atol=1e-6 * np.abs(h_r).max())
    if iterations:
        moved = np.abs(T_k - T).max(axis=(1, 2)) > 1e-6
        assert moved[:20].mean() > 0.8  # the near hypotheses have inliers and move


@pytest.mark.parametrize("by_weight", [True, False])
def test_hypothesis_generation_draws_the_same_hypotheses(by_weight):
    pc, means, covs, valid, weights = _problem(3)
    cfg = PreemptiveRansacConfig(n_hypotheses=512, select_mode_by_weight=by_weight)
    modes = _Modes(means, covs, valid)
    w = np.take_along_axis(weights, modes.order, axis=1)
    eligible = np.nonzero(modes.valid.any(axis=1))[0]
    got = PreemptiveRansac(cfg)._generate(pc, modes, w, eligible, np.random.default_rng(5))
    ref = ReferenceRansac(cfg, covs)._generate(pc, modes, w, eligible, np.random.default_rng(5))
    assert len(got) > 100
    np.testing.assert_allclose(got, ref, atol=1e-12)


def test_kabsch_equals_a_per_problem_svd():
    rng = np.random.default_rng(6)
    src = rng.normal(size=(50, 3, 3))
    dst = src @ T_TRUE[:3, :3].T + T_TRUE[:3, 3] + rng.normal(0, 0.05, (50, 3, 3))
    got = kabsch(src, dst)
    for b in range(50):
        cs, cd = src[b].mean(0), dst[b].mean(0)
        u, _, vt = np.linalg.svd((src[b] - cs).T @ (dst[b] - cd))
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        r = vt.T @ d @ u.T
        np.testing.assert_allclose(got[b, :3, :3], r, atol=1e-6)
        np.testing.assert_allclose(got[b, :3, 3], cd - r @ cs, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 4])
def test_solve_gives_the_reference_pose_candidates_and_scores(seed):
    pc, means, covs, valid, weights = _problem(seed)
    got = PreemptiveRansac().solve(pc, means, covs, valid, np.random.default_rng(seed), mode_weights=weights)
    ref = ReferenceRansac(covs=covs).solve(pc, means, covs, valid, np.random.default_rng(seed), mode_weights=weights)
    assert got.success and ref.success
    np.testing.assert_allclose(got.T_world_cam, ref.T_world_cam, atol=1e-6)
    np.testing.assert_allclose(got.candidates, ref.candidates, atol=1e-6)
    np.testing.assert_allclose(got.candidate_scores, ref.candidate_scores, rtol=1e-6)
    np.testing.assert_array_equal(got.inlier_mask, ref.inlier_mask)
    np.testing.assert_allclose(got.covariance, ref.covariance, rtol=1e-5, atol=1e-12)
    assert np.linalg.norm(got.T_world_cam[:3, 3] - T_TRUE[:3, 3]) < 0.02


@pytest.mark.parametrize("view", [0, 1])
def test_pipeline_poses_on_the_test_room_do_not_move(view):
    """The whole relocalizer (oracle routing, refinement) with the kernels and with the reference
    solver: the same pose within 1 mm / 0.05 deg."""
    from _analytic_room import AnalyticRoom, look_at, small_intrinsics
    from test_pipeline import VIEWS, GroundTruthOracleRouter, grid_leaf

    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.leaves import LeafModes
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    room = AnalyticRoom()
    leaves = LeafModes.fit(room.points, grid_leaf(room.points))
    T = look_at(*VIEWS[view])
    frame = room.frame(T, small_intrinsics(), noise_std=0.003)
    cfg = RelocalizerConfig.from_dict({"routing": {"n_queries": 512}})
    for use_refinement in (False, True):
        cfg.use_refinement = use_refinement
        fast = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, cfg)
        slow = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, cfg)
        slow.ransac = ReferenceRansac(cfg.ransac)
        a, b = fast.relocalize(frame), slow.relocalize(frame)
        assert a.success and b.success, (a.reason, b.reason)
        assert translation_error_m(a.T_world_cam, b.T_world_cam) < 1e-3
        assert rotation_error_deg(a.T_world_cam, b.T_world_cam) < 0.05
        assert translation_error_m(a.T_world_cam, T) < 0.05


def test_information_equals_the_inverse():
    pc, means, covs, valid, _ = _problem(5)
    modes = _Modes(means, covs, valid)
    info, _ = _reference_modes(modes.mu, np.take_along_axis(covs, modes.order[..., None, None], axis=1), modes.valid)
    iu = np.triu_indices(3)
    v = modes.valid
    np.testing.assert_allclose(modes.info6[v], info[..., iu[0], iu[1]][v], rtol=1e-9, atol=1e-6)
    assert np.all(modes.info6[~v] == [1, 0, 0, 1, 0, 1])
