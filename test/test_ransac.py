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


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(4, 6, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # mirror image: best proper rotation, not the mirror
    T = kabsch(src, dst)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)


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


def test_ransac_prefers_the_mode_weights():
    """With two candidate modes per query, half of them a consistent decoy, weights pick the truth."""
    rng = np.random.default_rng(4)
    n = 400
    pc = rng.uniform([-1.5, -1.0, 0.8], [1.5, 1.0, 4.0], (n, 3))
    decoy = se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    means = np.stack([pc @ T_TRUE[:3, :3].T + T_TRUE[:3, 3], pc @ decoy[:3, :3].T + decoy[:3, 3]], axis=1)
    means[n // 2 :, 1] = rng.uniform(-3, 3, (n - n // 2, 3))  # the decoy explains only half
    covs = np.broadcast_to(np.eye(3) * 0.02**2, (n, 2, 3, 3)).copy()
    res = PreemptiveRansac().solve(pc, means, covs, np.ones((n, 2), bool), np.random.default_rng(0), mode_weights=np.tile([0.8, 0.2], (n, 1)))
    assert translation_error_m(res.T_world_cam, T_TRUE) < 0.01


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
