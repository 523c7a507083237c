"""The Relocalizer end to end, downstream of routing.

The routing stage here is a ground-truth oracle (``GroundTruthOracleRouter``): it derives each query's
leaf from the frame's true pose and a fixed grid partition, then misroutes a share of the queries
on purpose. This tests leaf modes, RANSAC, refinement and the result assembly without a trained
network; it says nothing about the routing networks' accuracy.
"""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from _analytic_room import look_at, room, small_intrinsics  # noqa: F401 (fixtures)
from nr_reloc.camera import backproject_pixels
from nr_reloc.config import ConfigError
from nr_reloc.frame import Frame
from nr_reloc.geometry import rotation_error_deg, transform_points, translation_error_m
from nr_reloc.leaves import LeafModes
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

ROOT = Path(__file__).resolve().parents[1]
CELL = 0.3


def grid_leaf(points_world: np.ndarray) -> np.ndarray:
    """Leaf id of world points: the index of their 0.3 m grid cell in the room."""
    g = np.clip(np.floor(np.asarray(points_world) / CELL).astype(np.int64), 0, 15)
    return (g[:, 0] * 16 + g[:, 1]) * 16 + g[:, 2]


class GroundTruthOracleRouter:
    """Router stand-in: true leaf from the ground-truth pose, with deliberate misrouting."""

    def __init__(self, leaves: LeafModes, misroute_fraction: float = 0.3, outlier_class_fraction: float = 0.1):
        self.nonempty = np.flatnonzero(leaves.modes_per_leaf_count > 0)
        self.misroute_fraction = misroute_fraction
        self.outlier_class_fraction = outlier_class_fraction

    def route(self, frame, n_queries=1024, top_k=4, rng=None):
        rng = rng or np.random.default_rng(0)
        v, u = np.nonzero(frame.depth > 0)
        pick = rng.choice(len(u), min(n_queries, len(u)), replace=False)
        uv = np.stack([u[pick], v[pick]], 1)
        pc = backproject_pixels(uv, frame.depth[v[pick], u[pick]], frame.intrinsics).astype(np.float32)
        q = len(pc)
        ids = self.nonempty[rng.integers(0, len(self.nonempty), (q, top_k))]
        right = rng.random(q) >= self.misroute_fraction
        ids[right, 0] = grid_leaf(transform_points(frame.T_world_cam, pc.astype(np.float64)))[right]
        probs = np.tile(np.array([0.6, 0.2, 0.1, 0.1][:top_k], np.float32), (q, 1))
        return SimpleNamespace(
            pixels=uv, points_cam=pc, colors=frame.color[uv[:, 1], uv[:, 0]], leaf_ids=ids, leaf_probs=probs,
            inlier_mask=rng.random(q) >= self.outlier_class_fraction, timings_ms={},
        )


class NothingRouter:
    def route(self, frame, n_queries=1024, top_k=4, rng=None):
        z = np.zeros((5, 3), np.float32)
        return SimpleNamespace(pixels=np.zeros((5, 2), int), points_cam=z, colors=z.astype(np.uint8),
                               leaf_ids=np.full((5, top_k), -1), leaf_probs=np.zeros((5, top_k), np.float32),
                               inlier_mask=np.zeros(5, bool), timings_ms={})


@pytest.fixture(scope="module")
def leaves(room):
    return LeafModes.fit(room.points, grid_leaf(room.points))


VIEWS = [([3.0, 2.8, 1.5], [1.2, 0.8, 0.6]), ([0.6, 0.5, 1.6], [3.0, 2.5, 0.8])]


@pytest.mark.parametrize("view", VIEWS)
def test_oracle_routed_frames_are_relocalized(room, leaves, view):
    T = look_at(*view)
    frame = room.frame(T, small_intrinsics(), noise_std=0.003)
    reloc = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 512}}))
    res = reloc.relocalize(frame)
    assert res.success, res.reason
    assert translation_error_m(res.T_world_cam, T) < 0.02
    assert rotation_error_deg(res.T_world_cam, T) < 1.0
    assert res.reason == "ok" and res.fitness > 0.9
    assert res.n_inliers + res.n_outliers == 512
    # About 70 % of queries were routed right; the inliers are those consistent with the pose.
    assert 0.45 < res.inlier_ratio < 0.8
    assert res.inlier_points_cam.shape == (res.n_inliers, 3) and res.inlier_colors.dtype == np.uint8
    assert res.outlier_points_cam.shape == (res.n_outliers, 3)
    assert set(res.timings_ms) == {"routing", "ransac", "refine", "total"}
    assert res.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.covariance) > 0)
    # The configured floor (1 cm, 0.5 deg) bounds the reported uncertainty from below.
    std = np.sqrt(np.diag(res.covariance))
    assert np.all(std[:3] >= 0.01) and np.all(std[3:] >= np.radians(0.5)) and np.all(std[:3] < 0.02)
    # Same frame, same seed, same answer.
    again = reloc.relocalize(frame)
    np.testing.assert_allclose(again.T_world_cam, res.T_world_cam, atol=1e-9)  # ICP sums run multithreaded


def test_without_refinement_the_ransac_pose_is_returned(room, leaves):
    T = look_at(*VIEWS[0])
    frame = room.frame(T, small_intrinsics())
    cfg = RelocalizerConfig.from_dict({"use_refinement": False, "routing": {"n_queries": 512}})
    res = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, cfg).relocalize(frame)
    assert res.success and translation_error_m(res.T_world_cam, T) < 0.05 and res.timings_ms["refine"] == 0.0


def test_frame_without_valid_depth_fails_with_a_reason(room, leaves):
    T = look_at(*VIEWS[0])
    frame = room.frame(T, small_intrinsics())
    empty = Frame(frame.color, np.zeros_like(frame.depth), frame.intrinsics, None, "empty", 0.0)
    res = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves).relocalize(empty)
    assert not res.success and res.reason == "frame has no valid depth"
    assert res.T_world_cam is None and "total" in res.timings_ms
    nan_depth = Frame(frame.color, np.full_like(frame.depth, np.nan), frame.intrinsics, None, "nan", 0.0)
    assert not Relocalizer(room, GroundTruthOracleRouter(leaves), leaves).relocalize(nan_depth).success


def test_too_few_routed_inliers_fails_with_a_reason(room, leaves):
    frame = room.frame(look_at(*VIEWS[0]), small_intrinsics())
    res = Relocalizer(room, NothingRouter(), leaves).relocalize(frame)
    assert not res.success and "too few routed inlier queries" in res.reason
    assert res.n_outliers == 5 and res.n_inliers == 0


class FirstDrawsFailRouter:
    """Routes nothing on the first ``n_failing`` calls, then like the oracle; records each call's seed stream."""

    def __init__(self, leaves: LeafModes, n_failing: int):
        self.oracle, self.n_failing, self.first_draws = GroundTruthOracleRouter(leaves), n_failing, []

    def route(self, frame, n_queries=1024, top_k=4, rng=None):
        self.first_draws.append(rng.bit_generator.state["state"]["state"])
        if len(self.first_draws) <= self.n_failing:
            return NothingRouter().route(frame, n_queries, top_k, rng)
        return self.oracle.route(frame, n_queries, top_k, rng)


def seed_state(seed: int) -> int:
    return np.random.default_rng(seed).bit_generator.state["state"]["state"]


def test_a_failed_draw_is_retried_with_the_next_seed(room, leaves):
    frame = room.frame(look_at(*VIEWS[0]), small_intrinsics(), noise_std=0.003)
    cfg = {"routing": {"n_queries": 512}, "seed": 7}
    router = FirstDrawsFailRouter(leaves, n_failing=1)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({**cfg, "retries": 1})).relocalize(frame)
    assert res.success and res.draws == 2, res.reason
    assert translation_error_m(res.T_world_cam, frame.T_world_cam) < 0.02
    assert router.first_draws == [seed_state(7), seed_state(8)]
    # Without retries the first draw's failure is the answer.
    router = FirstDrawsFailRouter(leaves, n_failing=1)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({**cfg, "retries": 0})).relocalize(frame)
    assert not res.success and "too few routed inlier queries" in res.reason and res.draws == 1
    assert len(router.first_draws) == 1
    # Every draw failing: the first draw's reason, the time of all of them.
    router = FirstDrawsFailRouter(leaves, n_failing=10)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({**cfg, "retries": 3})).relocalize(frame)
    assert not res.success and "too few routed inlier queries" in res.reason and res.draws == 4
    assert router.first_draws == [seed_state(s) for s in (7, 8, 9, 10)]
    assert res.timings_ms["total"] >= res.timings_ms["routing"] > 0


def test_one_retry_by_default(room, leaves):
    frame = room.frame(look_at(*VIEWS[0]), small_intrinsics(), noise_std=0.003)
    assert RelocalizerConfig().retries == 1
    router = FirstDrawsFailRouter(leaves, n_failing=1)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 512}})).relocalize(frame)
    assert res.success and res.draws == 2, res.reason
    router = FirstDrawsFailRouter(leaves, n_failing=2)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 512}})).relocalize(frame)
    assert not res.success and res.draws == 2


def test_frames_found_on_the_first_draw_are_not_retried(room, leaves):
    frame = room.frame(look_at(*VIEWS[1]), small_intrinsics(), noise_std=0.003)
    router = FirstDrawsFailRouter(leaves, n_failing=0)
    res = Relocalizer(room, router, leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 512}, "retries": 3})).relocalize(frame)
    assert res.success and res.draws == 1 and len(router.first_draws) == 1


def test_negative_retries_are_refused():
    with pytest.raises(ValueError, match="retries"):
        RelocalizerConfig.from_dict({"retries": -1})


def test_config_yaml_holds_the_defaults_and_unknown_keys_are_rejected(tmp_path):
    assert RelocalizerConfig.from_yaml(ROOT / "config" / "relocalizer.yaml") == RelocalizerConfig()
    with pytest.raises(ConfigError, match="n_querys"):
        RelocalizerConfig.from_dict({"routing": {"n_querys": 10}})
    with pytest.raises(ConfigError, match="ransak"):
        RelocalizerConfig.from_dict({"ransak": {}})
    bad = tmp_path / "bad.yaml"
    bad.write_text("refine: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        RelocalizerConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        RelocalizerConfig.from_yaml(tmp_path / "missing.yaml")
    cfg = RelocalizerConfig.from_dict({"routing": {"top_k": 1}, "refine": {"backend": "kiss"}, "seed": 3})
    assert cfg.routing.top_k == 1 and cfg.refine.backend == "kiss" and cfg.seed == 3


def test_from_map_dir_reports_missing_sections(tmp_path):
    md = MapDirectory(tmp_path / "map", create=True)
    with pytest.raises(MapError):
        Relocalizer.from_map_dir(md.path)


def test_a_prior_pose_is_refined_as_a_candidate_and_checked(room, leaves):
    from _analytic_room import perturb
    from nr_reloc.errors import NrRelocError

    T = look_at(*VIEWS[0])
    frame = room.frame(T, small_intrinsics())
    reloc = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 256}}))
    prior = perturb(T, 0.08, 4.0, np.random.default_rng(0))
    res = reloc.relocalize(frame, prior_T_world_cam=prior)
    assert res.success and translation_error_m(res.T_world_cam, T) < 0.02
    # The prior is refined like a RANSAC candidate: with refinement limited to one candidate and
    # a wrong prior beside it, the result still comes from the candidate that fits.
    wrong_prior = perturb(T, 1.5, 60.0, np.random.default_rng(1))
    cfg = RelocalizerConfig.from_dict({"routing": {"n_queries": 256}, "refine": {"n_candidates": 1}})
    res = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, cfg).relocalize(frame, prior_T_world_cam=wrong_prior)
    assert res.success and translation_error_m(res.T_world_cam, T) < 0.02
    with pytest.raises(NrRelocError, match="prior_T_world_cam"):
        reloc.relocalize(frame, prior_T_world_cam=np.ones((4, 4)))


def test_a_prior_pose_is_used_where_ransac_offers_no_good_candidate(room, leaves):
    """RANSAC's candidates all moved 1.5 m / 60 deg off (its success and inliers kept): without a prior
    no right pose can come out; with a prior near the truth, the pose comes from refining the prior."""
    import dataclasses

    from _analytic_room import perturb

    T = look_at(*VIEWS[0])
    frame = room.frame(T, small_intrinsics())
    reloc = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict({"routing": {"n_queries": 256}}))
    solve = reloc.ransac.solve
    moved = np.random.default_rng(2)

    def wrong_candidates(*args, **kwargs):
        r = solve(*args, **kwargs)
        cands = np.stack([perturb(c, 1.5, 60.0, moved) for c in r.candidates])
        return dataclasses.replace(r, T_world_cam=cands[0], candidates=cands)

    reloc.ransac.solve = wrong_candidates
    alone = reloc.relocalize(frame)
    assert not (alone.success and translation_error_m(alone.T_world_cam, T) < 0.05), alone.reason
    prior = perturb(T, 0.08, 4.0, np.random.default_rng(0))
    res = reloc.relocalize(frame, prior_T_world_cam=prior)
    assert res.success, res.reason
    assert translation_error_m(res.T_world_cam, T) < 0.02 and rotation_error_deg(res.T_world_cam, T) < 1.0


def test_routing_runs_on_the_configured_torch_threads_and_restores_them(room, leaves):
    """A library user who never calls torch.set_num_threads still routes on one thread (the
    default); 0 keeps the caller's setting; the caller's setting is back afterwards."""
    import torch

    seen = []

    class RecordingRouter(GroundTruthOracleRouter):
        def route(self, frame, n_queries=1024, top_k=4, rng=None):
            seen.append(torch.get_num_threads())
            return super().route(frame, n_queries, top_k, rng)

    frame = room.frame(look_at(*VIEWS[0]), small_intrinsics())
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for threads in (1, 0):
            cfg = RelocalizerConfig.from_dict({"routing": {"n_queries": 256}, "use_refinement": False, "torch_threads": threads})
            Relocalizer(room, RecordingRouter(leaves), leaves, cfg).relocalize(frame)
            assert torch.get_num_threads() == 2
        assert seen == [1, 2]
        with pytest.raises(ValueError, match="torch_threads"):
            RelocalizerConfig.from_dict({"torch_threads": -1})
    finally:
        torch.set_num_threads(before)
