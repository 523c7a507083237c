"""Pose from routed correspondences: batched Kabsch and preemptive RANSAC (as in Grove v2).

Each query point (camera frame) comes with several candidate world positions: the Gaussian
modes of the leaves the router sent it to. A hypothesis is the rigid transform (Kabsch) of three
queries onto one mode each, accepted only if the triangle is large and rigid (pairwise camera
and world distances agree). The best ``n_keep`` hypotheses by Mahalanobis energy on a sample of
queries then go through rounds of: draw fresh samples, refine every survivor by Levenberg-Marquardt
on the Mahalanobis distance of its inliers to their modes, re-score on all samples so far, keep the
better half; until one is left. Scoring, assignment, LM and the rigidity tests run in compiled
kernels (nr_reloc.ransac_kernels, float64); the random draws stay here, in numpy.

Poses are ``T_world_cam`` (camera-to-world, metres). Pose increments are left-multiplied twists
``xi = (tx, ty, tz, rx, ry, rz)`` in the world frame, as nr_reloc.geometry.se3_exp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nr_reloc import ransac_kernels as kernels
from nr_reloc.config import Config, option


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transforms mapping ``src`` onto ``dst``, batched.

    Args:
        src: (B,n,3) or (n,3) points (e.g. camera frame), n >= 3 non-collinear.
        dst: same shape, corresponding points (e.g. world frame).
        weights: (B,n) or (n,) non-negative weights, default all 1.
    Returns:
        (B,4,4) float64 transforms T with ``dst ~ T[:3,:3] @ src + T[:3,3]`` ((4,4) for unbatched input).
    """
    s = np.asarray(src, np.float64)
    d = np.asarray(dst, np.float64)
    single = s.ndim == 2
    if single:
        s, d = s[None], d[None]
    if s.shape != d.shape or s.shape[-1] != 3:
        raise ValueError(f"src {s.shape} and dst {d.shape} must both be (B,n,3)")
    w = np.ones(s.shape[:2]) if weights is None else np.asarray(weights, np.float64).reshape(s.shape[:2])
    wsum = np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    cs = np.einsum("bn,bni->bi", w, s) / wsum
    cd = np.einsum("bn,bni->bi", w, d) / wsum
    h = np.einsum("bn,bni,bnj->bij", w, s - cs[:, None], d - cd[:, None])
    u, _, vt = np.linalg.svd(h)
    # Reflection guard: flip the last singular direction where det(V U^T) < 0.
    sign = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))
    sign[sign == 0] = 1.0
    dmat = np.zeros((len(s), 3, 3))
    dmat[:, 0, 0] = 1.0
    dmat[:, 1, 1] = 1.0
    dmat[:, 2, 2] = sign
    r = np.einsum("bji,bjk,blk->bil", vt, dmat, u)
    out = np.tile(np.eye(4), (len(s), 1, 1))
    out[:, :3, :3] = r
    out[:, :3, 3] = cd - np.einsum("bij,bj->bi", r, cs)
    return out[0] if single else out


def _skew(v: np.ndarray) -> np.ndarray:
    """(...,3) vectors -> (...,3,3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def twist_covariance_to_ros(cov_xi: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Covariance of a left world-frame twist -> ROS (x, y, z, roll, pitch, yaw) pose covariance.

    With ``T' = exp(xi) T`` the camera position moves by ``t_xi + w x p`` (p = camera centre) and
    the orientation by the small fixed-axis rotation ``w``: a linear map of xi.
    """
    a = np.eye(6)
    a[:3, 3:] = -_skew(np.asarray(T_world_cam, np.float64)[:3, 3])
    cov = a @ cov_xi @ a.T
    return 0.5 * (cov + cov.T)


@dataclass
class PreemptiveRansacConfig(Config):
    """Preemptive RANSAC settings (defaults from Grove v2 / the paper's authors' code); lengths in metres."""

    config_name = "ransac"

    n_hypotheses: int = option(1024, "hypotheses generated (paper: 1024)", ge=1)
    oversampling: int = option(4, "candidate pairs drawn per generation batch, times n_hypotheses", ge=1)
    max_generation_batches: int = option(16, "generation batches tried before giving up on filling n_hypotheses", ge=1)
    min_world_distance: float = option(0.3, "the three modes of a hypothesis must be pairwise at least this far apart, metres")
    min_camera_distance: float = option(0.3, "the three camera points likewise, metres")
    rigidity_tolerance: float = option(0.025, "pairwise camera and world distances must agree within this, metres")
    select_mode_by_weight: bool = option(True, "pick a query's mode with probability proportional to its weight (leaf "
                                         "probability x mode weight); uniform over the query's modes otherwise")
    n_keep: int = option(64, "hypotheses kept after the first scoring (paper: 64)", ge=1)
    samples_per_round: int = option(500, "queries drawn per round for scoring and refinement (paper: 500)", ge=1)
    inlier_threshold: float = option(0.2, "a query is an inlier of a pose when its transformed point lies within this "
                                     "distance of one of its modes, metres (Grove v2: 0.2)", gt=0)
    energy_cap: float = option(16.0, "per-sample energy (squared Mahalanobis distance to the nearest mode) is truncated "
                               "here: an outlier costs the same however far off it is")
    lm_iterations: int = option(3, "Levenberg-Marquardt iterations per round and survivor")
    final_lm_iterations: int = option(10, "LM iterations of the winner's final refinement")
    lm_lambda: float = option(1e-3, "initial LM damping, relative to the Hessian diagonal")
    min_refine_inliers: int = option(6, "a hypothesis with fewer inliers is not refined in that round")
    final_refinement: bool = option(True, "refine the winner once more on every query (its Hessian gives the covariance)")
    n_candidates: int = option(16, "best poses returned (the winner first) for refinement downstream", ge=1)
    third_point_tries: int = option(16, "third points drawn for each rigid pair; the first that keeps the triple rigid "
                                    "completes the hypothesis", ge=1)
    seed: int = option(0, "default seed when solve() is given no rng", ge=0)


@dataclass
class RansacResult:
    """Outcome of PreemptiveRansac.solve.

    Attributes:
        success: a pose was found (False: too few queries or no rigid hypothesis; see reason).
        reason: "ok" or why it failed.
        T_world_cam: (4,4) float64 camera-to-world pose of the winner, None on failure.
        inlier_mask: (Q,) bool, query within ``inlier_threshold`` of one of its modes under the pose.
        score: mean truncated Mahalanobis energy of the winner over the sampled queries (lower is better).
        covariance: (6,6) float64 in ROS order (x, y, z, roll, pitch, yaw), world frame, metres and
            radians, from the final LM Hessian scaled by the residual variance.
        candidates: (C,4,4) float64 best poses, winner first, then by how late they were dropped.
        candidate_scores: (C,) their last energies.
        n_hypotheses: rigid hypotheses generated.
    """

    success: bool
    reason: str
    T_world_cam: np.ndarray | None = None
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    score: float = float("inf")
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e3)
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    candidate_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_hypotheses: int = 0


class _Modes:
    """Per-query mode arrays prepared once per solve (float64, the layout of nr_reloc.ransac_kernels)."""

    def __init__(self, means: np.ndarray, covs: np.ndarray, valid: np.ndarray):
        valid = np.asarray(valid, bool)
        # The kernels read the first count[q] slots of each query: valid slots go to the front.
        order = np.argsort(~valid, axis=1, kind="stable")
        self.order = order
        self.valid = np.take_along_axis(valid, order, axis=1)
        self.count = self.valid.sum(axis=1).astype(np.int64)
        self.mu = np.ascontiguousarray(np.take_along_axis(np.asarray(means, np.float64), order[..., None], axis=1))
        cov = np.ascontiguousarray(np.take_along_axis(np.asarray(covs, np.float64), order[..., None, None], axis=1))
        self.info6 = kernels.information(cov, self.count)

    def euclidean2(self, q: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """q (H,S,3) -> (H,S,K) squared distances to the modes (invalid slots = inf)."""
        d2 = np.sum((q[:, :, None, :] - self.mu[idx][None]) ** 2, axis=-1)
        return np.where(self.valid[idx][None], d2, np.inf)


def _transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(H,4,4) poses, (S,3) points -> (H,S,3)."""
    return np.matmul(p[None], np.swapaxes(T[:, :3, :3], 1, 2)) + T[:, None, :3, 3]


class PreemptiveRansac:
    """Preemptive RANSAC over query-to-mode correspondences (see the module docstring)."""

    def __init__(self, config: PreemptiveRansacConfig | None = None):
        self.config = config or PreemptiveRansacConfig()

    # ------------------------------------------------------------------ pieces
    def _energies(self, T: np.ndarray, p: np.ndarray, modes: _Modes, idx: np.ndarray) -> np.ndarray:
        """(H,) mean truncated Mahalanobis energy of poses T on sampled queries idx."""
        return kernels.truncated_energies(np.ascontiguousarray(T, np.float64), p, np.asarray(idx, np.int64), modes.mu,
                                          modes.info6, modes.count, float(self.config.energy_cap))

    def _refine(self, T: np.ndarray, p: np.ndarray, modes: _Modes, idx: np.ndarray, iterations: int):
        """LM on the Mahalanobis distance of each pose's inliers among queries idx (each query
        paired with its nearest mode under the starting pose).

        Returns refined poses (H,4,4), Hessians (H,6,6), final costs (H,), inlier counts (H,).
        """
        cfg = self.config
        T = np.ascontiguousarray(T, np.float64)
        idx = np.asarray(idx, np.int64)
        mode, n_inl = kernels.assign_nearest(T, p, idx, modes.mu, modes.count, float(cfg.inlier_threshold) ** 2)
        T, hess, cost = kernels.levenberg_marquardt(T, p, idx, modes.mu, modes.info6, mode, n_inl, int(iterations),
                                                    float(cfg.lm_lambda), int(max(cfg.min_refine_inliers, 3)))
        return T, hess, cost, n_inl.astype(np.float64)

    def _generate(self, p: np.ndarray, modes: _Modes, weights: np.ndarray, eligible: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Rigid 3-point hypotheses: (H,4,4), H <= n_hypotheses."""
        cfg = self.config
        w = np.where(modes.valid, np.maximum(weights, 0.0), 0.0)
        if not cfg.select_mode_by_weight:
            w = modes.valid.astype(np.float64)
        tot = w.sum(axis=1, keepdims=True)
        # Queries whose weights are all zero fall back to uniform over their modes.
        w = np.where(tot > 0, w, modes.valid.astype(np.float64))
        cdf = np.ascontiguousarray(np.cumsum(w, axis=1) / np.maximum(w.sum(axis=1, keepdims=True), 1e-300))
        count = modes.count
        found_src, found_dst = [], []
        n_found = 0
        n_batch = cfg.oversampling * cfg.n_hypotheses
        n_third = cfg.third_point_tries
        limits = (float(cfg.min_camera_distance), float(cfg.min_world_distance), float(cfg.rigidity_tolerance))

        # Two stages: pairs first, then a few third points for each rigid pair. Only a few per
        # cent of random pairs pass the rigidity test; drawing whole triples at once wasted
        # almost every draw (about 55 of 1024 hypotheses from 65k triples on 7-Scenes queries).
        for _ in range(cfg.max_generation_batches):
            qi = eligible[rng.integers(0, len(eligible), (n_batch, 2))]
            ki, ok = kernels.rigid_pairs(p, modes.mu, cdf, count, qi, rng.random(qi.shape), *limits)
            qi, ki = qi[ok], ki[ok]
            if len(qi) == 0:
                continue
            q3 = eligible[rng.integers(0, len(eligible), (len(qi), n_third))]
            first, k3 = kernels.first_rigid_third(p, modes.mu, cdf, count, qi, ki, q3, rng.random(q3.shape), *limits)
            # The first rigid third of each pair: one hypothesis per pair keeps them diverse.
            has = first >= 0
            rows = np.nonzero(has)[0]
            q = np.concatenate([qi[has], q3[rows, first[has]][:, None]], axis=1)  # (M',3)
            k = np.concatenate([ki[has], k3[has][:, None]], axis=1)
            found_src.append(p[q])
            found_dst.append(modes.mu[q, k])
            n_found += int(has.sum())
            if n_found >= cfg.n_hypotheses:
                break
        if not found_src:
            return np.zeros((0, 4, 4))
        src = np.concatenate(found_src)[: cfg.n_hypotheses]
        dst = np.concatenate(found_dst)[: cfg.n_hypotheses]
        if len(src) == 0:
            return np.zeros((0, 4, 4))
        return kabsch(src, dst)

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        points_cam: np.ndarray,
        mode_means: np.ndarray,
        mode_covs: np.ndarray,
        mode_valid: np.ndarray,
        rng: np.random.Generator | None = None,
        mode_weights: np.ndarray | None = None,
    ) -> RansacResult:
        """Estimate T_world_cam from Q queries with up to K candidate modes each.

        Args:
            points_cam: (Q,3) camera-frame points, metres.
            mode_means: (Q,K,3) world positions of each query's candidate modes.
            mode_covs: (Q,K,3,3) their covariances, m^2 (positive definite where valid).
            mode_valid: (Q,K) bool, which candidate slots exist.
            rng: random generator (default: seeded with ``config.seed``); same rng state, same result.
            mode_weights: (Q,K) sampling weights of the modes (default uniform).
        Returns:
            RansacResult (success False with a reason when no pose can be formed).
        """
        cfg = self.config
        rng = np.random.default_rng(cfg.seed) if rng is None else rng
        p, means, covs, valid, weights = _correspondence_arrays(points_cam, mode_means, mode_covs, mode_valid, mode_weights)
        eligible = np.nonzero(valid.any(axis=1))[0]
        empty_mask = np.zeros(len(p), bool)
        if len(eligible) < 3:
            return RansacResult(False, f"too few queries with candidate modes ({len(eligible)} < 3)", inlier_mask=empty_mask)
        modes = _Modes(means, covs, valid)
        weights = np.take_along_axis(weights, modes.order, axis=1)

        hyps = self._generate(p, modes, weights, eligible, rng)
        if len(hyps) == 0:
            return RansacResult(False, "no rigid 3-point hypothesis among the routed correspondences", inlier_mask=empty_mask)
        T, energy, dropped_T, dropped_e = self._preempt(hyps, p, modes, eligible, rng)
        if cfg.final_refinement:
            T, hess, cost, n_inl = self._refine(T, p, modes, eligible, cfg.final_lm_iterations)
        else:
            _, hess, cost, n_inl = self._refine(T, p, modes, eligible, 0)
        T_best = T[0]
        # Candidates: the survivor(s), then the dropped ones, the latest dropped first.
        candidates = np.concatenate([T] + dropped_T[::-1])[: cfg.n_candidates]
        candidate_scores = np.concatenate([energy] + dropped_e[::-1])[: cfg.n_candidates]
        return RansacResult(
            True,
            "ok",
            T_world_cam=T_best,
            inlier_mask=self._inlier_mask(T_best, p, modes, eligible),
            score=float(energy[0]),
            covariance=_pose_covariance(hess[0], float(cost[0]), float(n_inl[0]), T_best),
            candidates=candidates,
            candidate_scores=candidate_scores,
            n_hypotheses=len(hyps),
        )

    def _preempt(self, hyps: np.ndarray, p: np.ndarray, modes: _Modes, eligible: np.ndarray, rng: np.random.Generator):
        """Preemption rounds over the (H,4,4) hypotheses: the best ``n_keep`` by energy, then each
        round fresh samples, LM of every survivor, re-scoring on all samples so far and the better
        half kept, until one is left.

        Returns the survivors (S,4,4) and their energies (S,), and the poses and energies dropped
        in each round (lists, in round order).
        """
        cfg = self.config
        # Each round adds fresh queries, drawn without replacement; once every query has been
        # drawn the rounds go on with all of them (no duplicates, which would only reweight).
        pool = rng.permutation(eligible)
        cursor = 0

        def draw(n: int) -> np.ndarray:
            nonlocal cursor
            out = pool[cursor : cursor + n]
            cursor += len(out)
            return out

        samples = draw(cfg.samples_per_round)
        energy = self._energies(hyps, p, modes, samples)
        order = np.argsort(energy, kind="stable")[: cfg.n_keep]
        T, energy = hyps[order], energy[order]
        dropped_T: list[np.ndarray] = []
        dropped_e: list[np.ndarray] = []
        while len(T) > 1:
            samples = np.concatenate([samples, draw(cfg.samples_per_round)])
            T, _, _, _ = self._refine(T, p, modes, samples, cfg.lm_iterations)
            energy = self._energies(T, p, modes, samples)
            order = np.argsort(energy, kind="stable")
            keep = (len(T) + 1) // 2
            dropped_T.append(T[order[keep:]])
            dropped_e.append(energy[order[keep:]])
            T, energy = T[order[:keep]], energy[order[:keep]]
        return T, energy, dropped_T, dropped_e

    def _inlier_mask(self, T_world_cam: np.ndarray, p: np.ndarray, modes: _Modes, eligible: np.ndarray) -> np.ndarray:
        """(Q,) bool: the eligible queries of the (Q,3) camera points within ``inlier_threshold``
        metres of one of their modes under the (4,4) pose."""
        q_all = _transform(T_world_cam[None], p[eligible])
        d2 = modes.euclidean2(q_all, eligible)[0].min(axis=1)
        inlier_mask = np.zeros(len(p), bool)
        inlier_mask[eligible] = d2 <= self.config.inlier_threshold**2
        return inlier_mask


def _correspondence_arrays(points_cam, mode_means, mode_covs, mode_valid, mode_weights):
    """The inputs of :meth:`PreemptiveRansac.solve` as float64 arrays: points (Q,3) contiguous, means
    (Q,K,3), covariances (Q,K,3,3), validity (Q,K) (false for non-finite points) and weights (Q,K)
    (ones when None)."""
    p = np.ascontiguousarray(np.asarray(points_cam, np.float64).reshape(-1, 3))
    nq = len(p)
    valid = np.asarray(mode_valid, bool).reshape(nq, -1)
    k = valid.shape[1]
    means = np.asarray(mode_means, np.float64).reshape(nq, k, 3)
    covs = np.asarray(mode_covs, np.float64).reshape(nq, k, 3, 3)
    weights = np.ones((nq, k)) if mode_weights is None else np.asarray(mode_weights, np.float64).reshape(nq, k)
    finite = np.all(np.isfinite(p), axis=1)
    return p, means, covs, valid & finite[:, None], weights


def _pose_covariance(hess: np.ndarray, cost: float, n_inliers: float, T_world_cam: np.ndarray) -> np.ndarray:
    """(6,6) ROS-order covariance of a pose from its LM Hessian (6,6) in twist coordinates, scaled
    by the residual variance of its ``n_inliers`` (final cost ``cost``, half the sum of squared
    Mahalanobis residuals); ``1e3 * I`` when the Hessian cannot be inverted."""
    dof = max(3.0 * n_inliers - 6.0, 1.0)
    sigma2 = max(2.0 * cost / dof, 1e-12)
    try:
        cov_xi = np.linalg.inv(hess) * sigma2
        return twist_covariance_to_ros(cov_xi, T_world_cam) if np.all(np.isfinite(cov_xi)) else np.eye(6) * 1e3
    except np.linalg.LinAlgError:
        return np.eye(6) * 1e3
