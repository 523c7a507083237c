"""Batched Kabsch and preemptive RANSAC on synthetic correspondences with known pose."""

import numpy as np
import pytest

from nr_reloc.geometry import rotation_error_deg, se3_exp, translation_error_m
from nr_reloc.ransac import PreemptiveRansac, PreemptiveRansacConfig, kabsch

T_TRUE = se3_exp([1.2, -0.4, 0.9, 0.4, -0.7, 1.1])


def test_kabsch_is_exact_on_noiseless_data_batched_and_weighted():
    rng = np.random.default_rng(0)
    Ts = np.stack([se3_exp(rng.normal(size=6)) for _ in range(8)])
    src = rng.normal(size=(8, 5, 3))
    dst = np.einsum("bij,bnj->bni", Ts[:, :3, :3], src) + Ts[:, None, :3, 3]
    np.testing.assert_allclose(kabsch(src, dst), Ts, atol=1e-10)
    np.testing.assert_allclose(kabsch(src[0], dst[0]), Ts[0], atol=1e-10)
    # Weights: a corrupted point with zero weight does not matter.
    dst_bad = dst.copy()
    dst_bad[:, 0] += 5.0
    w = np.ones((8, 5))
    w[:, 0] = 0
    np.testing.assert_allclose(kabsch(src, dst_bad, w), Ts, atol=1e-10)


def _cost(R, t, src, dst, w):
    return float(np.sum(w * np.sum((src @ R.T + t - dst) ** 2, axis=-1)))


def test_kabsch_never_returns_a_reflection_and_returns_the_least_squares_rotation():
    """On mirrored points the unconstrained optimum is a reflection; Kabsch must return the best
    proper rotation instead: scipy's independent solver (Rotation.align_vectors) agrees, and no
    nearby or random rotation fits better."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    src = rng.normal(size=(4, 6, 3)) * [3.0, 1.5, 0.5]  # distinct spreads: a unique optimum
    dst = src * np.array([1.0, 1.0, -1.0]) + [0.3, -0.2, 1.0]  # mirror image
    w = rng.uniform(0.2, 1.0, (4, 6))
    for weights in (None, w):
        T = kabsch(src, dst, weights)
        assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)
        for b in range(len(src)):
            wb = np.ones(6) if weights is None else weights[b]
            cs, cd = np.average(src[b], 0, wb), np.average(dst[b], 0, wb)
            R_ref, _ = Rotation.align_vectors(dst[b] - cd, src[b] - cs, weights=wb)
            np.testing.assert_allclose(T[b, :3, :3], R_ref.as_matrix(), atol=1e-8)
            np.testing.assert_allclose(T[b, :3, 3], cd - R_ref.as_matrix() @ cs, atol=1e-8)
            best = _cost(T[b, :3, :3], T[b, :3, 3], src[b], dst[b], wb)
            for R in Rotation.random(200, random_state=b).as_matrix():
                assert best <= _cost(R, cd - R @ cs, src[b], dst[b], wb) + 1e-9
            for d in rng.normal(0, 0.02, (50, 3)):
                R = Rotation.from_rotvec(d).as_matrix() @ T[b, :3, :3]
                assert best <= _cost(R, cd - R @ cs, src[b], dst[b], wb) + 1e-9


def _correspondences(rng, n=800, k=1, outlier_fraction=0.7, noise=0.005):
    """Queries in front of the camera, k candidate modes each; only inliers hold one correct mode."""
    pc = rng.uniform([-1.5, -1.0, 0.8], [1.5, 1.0, 4.0], (n, 3))
    pw = pc @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]
    lo, hi = pw.min(0), pw.max(0)
    means = rng.uniform(lo, hi, (n, k, 3))  # wrong modes anywhere in the scene
    inlier = rng.random(n) >= outlier_fraction
    slot = rng.integers(0, k, n)
    means[inlier, slot[inlier]] = pw[inlier] + rng.normal(0, noise, (inlier.sum(), 3))
    covs = np.broadcast_to(np.eye(3) * 0.02**2, (n, k, 3, 3)).copy()
    return pc, means, covs, np.ones((n, k), bool), inlier


@pytest.mark.parametrize("k", [1, 3])
def test_ransac_recovers_known_pose_with_70_percent_outliers(k):
    rng = np.random.default_rng(2)
    pc, means, covs, valid, inlier = _correspondences(rng, k=k)
    res = PreemptiveRansac(PreemptiveRansacConfig()).solve(pc, means, covs, valid, np.random.default_rng(0))
    assert res.success, res.reason
    assert translation_error_m(res.T_world_cam, T_TRUE) < 0.01
    assert rotation_error_deg(res.T_world_cam, T_TRUE) < 0.5
    # The inlier mask finds the true inliers (an outlier may land within 0.2 m of a mode by chance).
    assert res.inlier_mask[inlier].mean() > 0.99
    assert res.inlier_mask[~inlier].mean() < 0.1
    assert res.candidates.shape[1:] == (4, 4) and np.allclose(res.candidates[0], res.T_world_cam)
    cov = res.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.all(np.sqrt(np.diag(cov)) < 0.01)  # metres / radians: tight on 240 good points


def test_ransac_is_deterministic_under_a_seed():
    rng = np.random.default_rng(3)
    pc, means, covs, valid, _ = _correspondences(rng, n=300, outlier_fraction=0.5)
    cfg = PreemptiveRansacConfig(n_hypotheses=256)
    a = PreemptiveRansac(cfg).solve(pc, means, covs, valid, np.random.default_rng(7))
    b = PreemptiveRansac(cfg).solve(pc, means, covs, valid, np.random.default_rng(7))
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    np.testing.assert_array_equal(a.candidates, b.candidates)


def test_ransac_follows_the_mode_weights_where_they_alone_decide():
    """Every query has two modes, one on the true pose and one on a decoy pose; both poses explain
    every query equally well, so only the sampling weights can tell them apart: the heavy mode's
    pose wins, and reversing the weights on the same data and seed reverses the answer."""
    rng = np.random.default_rng(4)
    n = 400
    pc = rng.uniform([-1.5, -1.0, 0.8], [1.5, 1.0, 4.0], (n, 3))
    decoy = se3_exp([0.6, 0.3, -0.2, 0.1, -0.2, 0.8]) @ T_TRUE
    means = np.stack([pc @ T_TRUE[:3, :3].T + T_TRUE[:3, 3], pc @ decoy[:3, :3].T + decoy[:3, 3]], axis=1)
    means += rng.normal(0, 0.003, means.shape)
    covs = np.broadcast_to(np.eye(3) * 0.02**2, (n, 2, 3, 3)).copy()
    valid = np.ones((n, 2), bool)
    assert translation_error_m(decoy, T_TRUE) > 0.5
    for weights, expected in (([0.97, 0.03], T_TRUE), ([0.03, 0.97], decoy)):
        res = PreemptiveRansac().solve(pc, means, covs, valid, np.random.default_rng(0),
                                       mode_weights=np.tile(weights, (n, 1)))
        assert res.success, res.reason
        assert translation_error_m(res.T_world_cam, expected) < 0.01, weights
        assert rotation_error_deg(res.T_world_cam, expected) < 0.5, weights


def test_ransac_reports_failures_instead_of_raising():
    ransac = PreemptiveRansac()
    pc = np.zeros((2, 3))
    res = ransac.solve(pc, np.zeros((2, 1, 3)), np.tile(np.eye(3), (2, 1, 1, 1)), np.ones((2, 1), bool))
    assert not res.success and "too few" in res.reason
    # Collinear / tiny triangles never pass the 0.3 m rigidity test.
    rng = np.random.default_rng(5)
    pc = rng.normal(0, 0.01, (50, 3)) + [0, 0, 2]
    res = ransac.solve(pc, pc[:, None, :].copy(), np.tile(np.eye(3) * 1e-4, (50, 1, 1, 1)), np.ones((50, 1), bool))
    assert not res.success and "rigid" in res.reason


def test_hypothesis_generation_is_not_starved_by_outliers():
    """Hypotheses grow from rigid pairs. With 70 % outliers and 3 modes per query only about one
    random triple in a thousand is all-correct, so drawing whole triples (16 batches of 4096)
    gave some 60 hypotheses; growing them from rigid pairs gives hundreds from the same draws."""
    rng = np.random.default_rng(5)
    pc, means, covs, valid, _ = _correspondences(rng, k=3, noise=0.005)
    from nr_reloc.ransac import _Modes

    cfg = PreemptiveRansacConfig()
    hyps = PreemptiveRansac(cfg)._generate(pc, _Modes(means, covs, valid), np.ones(valid.shape), np.arange(len(pc)), np.random.default_rng(1))
    assert len(hyps) >= 256
    assert np.allclose(np.linalg.det(hyps[:, :3, :3]), 1.0)
    # most of them are near the true pose (those grown from correct pairs)
    near = [translation_error_m(h, T_TRUE) < 0.05 and rotation_error_deg(h, T_TRUE) < 3.0 for h in hyps]
    assert np.mean(near) > 0.5
