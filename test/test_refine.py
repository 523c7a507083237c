"""Pose refinement against a scene model: convergence, candidate choice, acceptance test."""

import numpy as np
import pytest

from _analytic_room import look_at, perturb, room, small_intrinsics, view  # noqa: F401 (fixtures)
from nr_reloc.config import ConfigError
from nr_reloc.geometry import rotation_error_deg, translation_error_m
from nr_reloc.refine import PoseRefiner, PoseRefinerConfig


@pytest.mark.parametrize("backend", ["open3d", "kiss"])
def test_refinement_converges_from_10cm_5deg(room, view, backend):
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(backend=backend, depth_stride=1))
    rng = np.random.default_rng(0)
    for _ in range(3):
        T0 = perturb(T, 0.10, 5.0, rng)
        res = refiner.refine(frame.depth, frame.intrinsics, T0[None])
        assert res.success, res.reason
        assert translation_error_m(res.T_world_cam, T) < 0.01
        assert rotation_error_deg(res.T_world_cam, T) < 0.5
        assert res.fitness > 0.95
        assert res.depth_error < 0.05
    cov = res.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.all(np.sqrt(np.diag(cov)) < 0.01)


def test_slightly_non_orthonormal_initial_guesses_are_accepted(room, view):
    """Recorded poses are orthonormal to ~1e-4 only; kiss-icp would abort the process on them."""
    T, frame = view
    T0 = perturb(T, 0.05, 2.0, np.random.default_rng(3))
    T0[:3, :3] *= 0.9997
    for backend in ("kiss", "open3d"):
        refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(backend=backend))
        res = refiner.refine(frame.depth, frame.intrinsics, T0[None])
        assert res.success and translation_error_m(res.T_world_cam, T) < 0.01


def test_refinement_keeps_the_candidate_whose_depth_agrees(room, view):
    """Three candidates that all pass the acceptance test (every frame point within 5 cm of the model),
    the correct one last: only the rendered-depth agreement tells them apart, and it picks the truth.
    ICP is held still (no iterations) so the candidates reach the choice as given."""
    T, frame = view
    cfg = PoseRefinerConfig(n_candidates=3, dedupe_distance=0.01, o3d_max_distances=(0.004,), o3d_iterations=(0,),
                            o3d_target_voxels=(0.015,), o3d_source_voxels=(), basin_probes=0)  # the candidates alone
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, cfg)
    along_view, sideways = np.eye(4), np.eye(4)
    along_view[2, 3], sideways[0, 3] = 0.04, 0.04  # camera frame: 4 cm along the optical axis / to the side
    cands = np.stack([T @ along_view, T @ sideways, T])
    res = refiner.refine(frame.depth, frame.intrinsics, cands)
    assert res.success, res.reason
    assert np.all(res.candidate_fitness >= cfg.min_fitness), res.candidate_fitness  # the fitness gate passes them all
    assert res.refined_from[res.candidate_index] == 2, (res.refined_from, res.candidate_depth_error)
    assert translation_error_m(res.T_world_cam, T) < 0.005
    errs = res.candidate_depth_error
    assert errs[res.candidate_index] + 0.005 < np.min(np.delete(errs, res.candidate_index))
    # every candidate refined, the first also with the finest stage alone
    assert res.refined_from.tolist() == [0, 0, 1, 2] and res.refined_fine_only.tolist() == [False, True, False, False]
    assert res.refined.shape == (4, 4, 4)


def test_refinement_refines_every_candidate_and_drops_those_that_fail_the_gate(room, view):
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(n_candidates=3, basin_probes=0, slide_distance=0))
    rng = np.random.default_rng(1)
    wrong = perturb(T, 1.2, 40.0, rng)
    cands = np.stack([wrong, perturb(T, 0.05, 3.0, rng), perturb(wrong, 0.1, 5.0, rng)])
    res = refiner.refine(frame.depth, frame.intrinsics, cands)
    assert res.success and res.refined_from[res.candidate_index] == 1
    assert translation_error_m(res.T_world_cam, T) < 0.01
    assert res.refined_from.tolist() == [0, 0, 1, 2] and res.refined_fine_only.tolist() == [False, True, False, False]
    assert res.refined.shape == (4, 4, 4) and np.isfinite(res.candidate_depth_error).any()


def test_a_pose_that_does_not_see_the_model_is_rejected_with_a_reason(room, view):
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth)
    outside = look_at([6.0, 1.7, 1.3], [9.0, 1.7, 1.3])  # outside the room, looking away from it
    res = refiner.refine(frame.depth, frame.intrinsics, outside[None])
    assert not res.success and "overlaps" in res.reason
    assert res.T_world_cam is not None  # kept for diagnostics


def test_a_frame_the_model_does_not_explain_is_rejected_even_at_the_true_pose(room, view):
    """70 % of the view replaced by a surface that is not in the map: fitness too low to accept."""
    T, frame = view
    depth = frame.depth.copy()
    depth[:, : int(0.7 * depth.shape[1])] = 0.8
    refiner = PoseRefiner(room.points, room.normals, room.render_depth)
    res = refiner.refine(depth, frame.intrinsics, T[None])
    assert not res.success
    assert "of the frame lies within 5 cm of the scene model" in res.reason
    assert res.fitness < 0.5


def test_see_through_depth_is_rejected(room, view):
    """Observed depth far behind the mapped surfaces (a removed wall?) fails the visibility check."""
    T, frame = view
    depth = frame.depth.copy()
    depth[:, : depth.shape[1] // 2] += 0.5
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(min_fitness=0.3))
    res = refiner.refine(depth, frame.intrinsics, T[None])
    assert not res.success and "behind the rendered scene model" in res.reason


def test_refinement_without_renderer_selects_by_fitness(room, view):
    T, frame = view
    refiner = PoseRefiner(room.points, None, None)  # normals estimated, no depth rendering
    rng = np.random.default_rng(2)
    res = refiner.refine(frame.depth, frame.intrinsics, np.stack([perturb(T, 1.0, 30, rng), perturb(T, 0.05, 2, rng)]))
    assert res.success and res.refined_from[res.candidate_index] == 1
    assert translation_error_m(res.T_world_cam, T) < 0.01


def test_empty_depth_and_no_candidates_fail_cleanly(room, view):
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth)
    res = refiner.refine(np.zeros_like(frame.depth), frame.intrinsics, T[None])
    assert not res.success and "too few valid depth points" in res.reason
    res = refiner.refine(frame.depth, frame.intrinsics, np.zeros((0, 4, 4)))
    assert not res.success and "no candidate" in res.reason


def test_config_validation():
    with pytest.raises(ConfigError, match="backend"):
        PoseRefinerConfig.from_dict({"backend": "icp9000"})
    with pytest.raises(ConfigError, match="unknown key"):
        PoseRefinerConfig.from_dict({"fitnes_distance": 0.1})
    with pytest.raises(ConfigError, match="depth_error_front_cap"):
        PoseRefinerConfig.from_dict({"depth_error_front_cap": -0.1})
    cfg = PoseRefinerConfig.from_dict({"o3d_max_distances": [0.1, 0.05], "o3d_iterations": [10, 10], "o3d_target_voxels": [0.03, 0.015],
                                       "o3d_source_voxels": [0.05, 0.0]})
    with pytest.raises(ConfigError, match="same length"):
        PoseRefinerConfig.from_dict({"o3d_max_distances": [0.1, 0.05]})
    with pytest.raises(ConfigError, match="o3d_source_voxels"):
        PoseRefinerConfig.from_dict({"o3d_max_distances": [0.1, 0.05], "o3d_iterations": [10, 10], "o3d_target_voxels": [0.03, 0.015]})
    assert cfg.o3d_max_distances == (0.1, 0.05)
    assert cfg.o3d_source_voxels == (0.05, 0.0)


def test_near_duplicate_candidates_are_refined_once(room, view):
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(n_candidates=3, basin_probes=0))
    rng = np.random.default_rng(4)
    a = perturb(T, 0.05, 2.0, rng)
    b = perturb(a, 0.005, 0.5, rng)  # same basin as a
    c = perturb(T, 0.5, 20.0, rng)
    res = refiner.refine(frame.depth, frame.intrinsics, np.stack([a, b, c]))
    assert sorted(set(res.refined_from.tolist())) == [0, 1]  # b skipped; the kept ones renumbered
    from_c = res.refined[(res.refined_from == 1) & ~res.refined_fine_only][0]
    np.testing.assert_allclose(from_c[:3, 3], refiner.align(refiner.prepare_frame_points(frame.depth, frame.intrinsics), c, intr=frame.intrinsics)[:3, 3], atol=1e-6)


def test_foreground_points_are_left_out(room, view):
    """Points of an object that is not in the map (a slab 30 cm in front of the scene over the left
    third of the image) are exactly the ones the foreground filter drops at the true pose."""
    from nr_reloc.camera import backproject

    T_true, frame = view
    depth = frame.depth.copy()
    w = depth.shape[1]
    slab = np.zeros(depth.shape, bool)
    slab[:, : w // 3] = depth[:, : w // 3] > 0.5
    depth[slab] -= 0.30
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(render_scale=1.0))
    pts = backproject(depth, frame.intrinsics)
    valid = depth > 0
    kept = refiner.without_foreground(pts[valid].astype(np.float64), frame.intrinsics, T_true, margin=0.15)
    assert len(kept) == np.count_nonzero(valid & ~slab)
    np.testing.assert_allclose(np.sort(kept[:, 2]), np.sort(depth[valid & ~slab].astype(np.float64)), atol=1e-6)
    # nothing is dropped from the unchanged frame
    clean = backproject(frame.depth, frame.intrinsics)[frame.depth > 0].astype(np.float64)
    assert len(refiner.without_foreground(clean, frame.intrinsics, T_true, margin=0.15)) == len(clean)


def test_fallback_candidates_are_refined_only_while_none_passes(room, view):
    T, frame = view
    outside = look_at([6.0, 1.7, 1.3], [9.0, 1.7, 1.3])  # sees nothing of the model
    good = perturb(T, 0.05, 3.0, np.random.default_rng(6))
    cands = np.stack([outside, perturb(outside, 0.5, 30.0, np.random.default_rng(7)), good, perturb(T, 0.4, 20.0, np.random.default_rng(8))])
    strict = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(n_candidates=1, fallback_candidates=0))
    res = strict.refine(frame.depth, frame.intrinsics, cands)
    assert not res.success and set(res.refined_from.tolist()) == {0}
    fallback = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(n_candidates=1, fallback_candidates=8))
    res = fallback.refine(frame.depth, frame.intrinsics, cands)
    assert res.success and res.refined_from[res.candidate_index] == 2
    assert res.refined_from.max() == 2  # stopped at the first acceptable candidate
    assert translation_error_m(res.T_world_cam, T) < 0.01


def test_an_acceptable_candidate_wins_over_a_better_agreeing_unacceptable_one(room, view):
    """A wrong pose can agree better on mean depth (objects in front of the model weigh on every
    candidate) while it looks through mapped surfaces; the acceptable candidate must be kept."""
    T, frame = view

    class Scripted(PoseRefiner):
        verdicts = iter([(0.10, 0.9, 0.5), (0.20, 0.9, 0.0)])  # (depth error, overlap, see-through)

        def depth_agreement(self, depth, intr, T_world_cam):
            return next(self.verdicts)

    refiner = Scripted(room.points, room.normals, room.render_depth,
                       PoseRefinerConfig(n_candidates=2, fine_only_candidates=0, dedupe_distance=0, dedupe_angle_deg=0,
                                         basin_probes=0))
    res = refiner.refine(frame.depth, frame.intrinsics, np.stack([perturb(T, 0.05, 3.0, np.random.default_rng(9)), T]))
    assert res.success and res.candidate_index == 1, res.reason


def test_colours_that_do_not_match_the_model_reject_a_geometrically_good_pose(room, view):
    """A mirror-symmetric room fits its mirrored pose geometrically; only colour tells them apart.
    Here the geometry is right and the frame's colours are inverted: the colour check must reject it,
    the true colours must pass, and without a colour image the check is skipped."""
    T, frame = view
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(), scene_colors=room.colors)
    T0 = perturb(T, 0.03, 1.0, np.random.default_rng(10))
    good = refiner.refine(frame.depth, frame.intrinsics, T0[None], color=frame.color)
    assert good.success, good.reason
    assert good.colour_agreement > 0.8
    inverted = refiner.refine(frame.depth, frame.intrinsics, T0[None], color=255 - frame.color)
    assert not inverted.success and "colours" in inverted.reason
    assert inverted.colour_agreement < 0.0
    assert translation_error_m(inverted.T_world_cam, T) < 0.01  # the geometry was right
    skipped = refiner.refine(frame.depth, frame.intrinsics, T0[None])
    assert skipped.success and np.isnan(skipped.colour_agreement)
    off = PoseRefiner(room.points, room.normals, room.render_depth, PoseRefinerConfig(min_colour_agreement=-1.0), scene_colors=room.colors)
    assert off.refine(frame.depth, frame.intrinsics, T0[None], color=255 - frame.color).success


def test_colour_check_configuration_is_validated(room):
    with pytest.raises(ValueError):
        PoseRefinerConfig(min_colour_agreement=1.5)
    with pytest.raises(ValueError):
        PoseRefinerConfig(colour_stride=0)
    with pytest.raises(ValueError, match="rows"):
        PoseRefiner(room.points, room.normals, room.render_depth, scene_colors=room.colors[:10])
    with pytest.raises(ValueError, match="fine_only_candidates"):
        PoseRefinerConfig(fine_only_candidates=-1)
    with pytest.raises(ValueError, match="colour_tie"):
        PoseRefinerConfig(colour_tie_margin=-0.1)


def test_fine_only_runs_the_finest_stage_alone(room, view):
    """``fine_only`` is the finest stage of the schedule and nothing else, for both backends."""
    T, frame = view
    pts = PoseRefiner(room.points, room.normals, room.render_depth).prepare_frame_points(frame.depth, frame.intrinsics)
    T0 = perturb(T, 0.03, 2.0, np.random.default_rng(11))
    for backend in ("open3d", "kiss"):
        cfg = PoseRefinerConfig(backend=backend, o3d_crop_margin=0.0)
        last = PoseRefinerConfig(backend=backend, o3d_crop_margin=0.0, o3d_max_distances=cfg.o3d_max_distances[-1:], o3d_iterations=cfg.o3d_iterations[-1:],
                                 o3d_target_voxels=cfg.o3d_target_voxels[-1:], o3d_source_voxels=cfg.o3d_source_voxels[-1:], kiss_voxel_sizes=cfg.kiss_voxel_sizes[-1:],
                                 kiss_max_distances=cfg.kiss_max_distances[-1:], kiss_kernels=cfg.kiss_kernels[-1:])
        full = PoseRefiner(room.points, room.normals, room.render_depth, cfg)
        single = PoseRefiner(room.points, room.normals, room.render_depth, last)
        a = full.align(pts, T0, intr=frame.intrinsics, fine_only=True)
        np.testing.assert_allclose(a, single.align(pts, T0, intr=frame.intrinsics), atol=1e-9)
        assert not np.allclose(a, full.align(pts, T0, intr=frame.intrinsics), atol=1e-6)


class _ScriptedAgreement(PoseRefiner):
    """Refiner whose depth and colour verdicts come from a script, one per refined pose."""

    def __init__(self, room, script, **cfg):
        super().__init__(room.points, room.normals, room.render_depth, PoseRefinerConfig(fine_only_candidates=0, dedupe_distance=0,
                                                                                     dedupe_angle_deg=0, basin_probes=0, **cfg),
                         scene_colors=room.colors)
        self.depth_script = iter([(d, 0.9, 0.0) for d, _ in script])
        self.colour_script = iter([c for _, c in script])

    def depth_agreement(self, depth, intr, T_world_cam):
        return next(self.depth_script)

    def colour_agreement(self, samples, T_world_cam):
        return next(self.colour_script)


@pytest.mark.parametrize("script, tolerance, winner", [
    ([(0.100, 0.75), (0.105, 0.95)], 0.01, 1),  # depth ties within 1 cm: the far better colours win
    ([(0.100, 0.75), (0.105, 0.80)], 0.01, 0),  # colours barely better: depth decides
    ([(0.100, 0.75), (0.130, 0.95)], 0.01, 0),  # depth clearly worse: depth decides
    ([(0.100, 0.75), (0.105, 0.95)], 0.0, 0),   # tie-break off
])
def test_colour_breaks_depth_ties(room, view, script, tolerance, winner):
    T, frame = view
    rng = np.random.default_rng(13)
    refiner = _ScriptedAgreement(room, script, n_candidates=2, colour_tie_depth_tolerance=tolerance)
    res = refiner.refine(frame.depth, frame.intrinsics, np.stack([perturb(T, 0.01, 0.5, rng), perturb(T, 0.01, 0.5, rng)]), color=frame.color)
    assert res.success and res.candidate_index == winner, res.reason


class _ScriptedConflict(_ScriptedAgreement):
    """Scripted verdicts, candidates kept where they start and every one fitting the geometry."""

    def align(self, pts_cam, T0, backend=None, intr=None, fine_only=False, first_stage=0, stop_stage=None):
        return np.asarray(T0, np.float64)

    def fitness(self, pts_cam, T_world_cam):
        return 0.9


@pytest.mark.parametrize("far_depth_error, conflicts, far_counts", [
    (0.050, True, True),    # the geometry clearly prefers the far pose; only colour rejected it
    (0.115, True, True),    # within the 1 cm tie band: colour picks the pose, the covariance keeps the other place
    (0.128, True, True),    # worse, but by less than the band: geometry still cannot tell them apart
    (0.135, True, False),   # worse by more than the band: the geometry rules it out too
    (0.050, False, False),  # switched off
])
def test_a_pose_won_on_colour_against_the_geometry_reports_the_other_place(room, view, far_depth_error, conflicts, far_counts):
    T, frame = view
    far = T.copy()
    far[:3, 3] += [1.0, 0.0, 0.0]
    # Candidate 0 (1 m away): better depth agreement, colours do not match; candidate 1 (the
    # true pose): passes everything and is chosen.
    refiner = _ScriptedConflict(room, [(far_depth_error, 0.1), (0.120, 0.9)], n_candidates=2,
                                covariance_geometry_conflicts=conflicts)
    res = refiner.refine(frame.depth, frame.intrinsics, np.stack([far, T]), color=frame.color)
    assert res.success and res.candidate_index == 1, res.reason
    sigma = np.sqrt(np.linalg.eigvalsh(res.covariance[:3, :3]).max())
    if far_counts:
        assert 0.9 <= sigma <= 1.1  # the spread about the chosen pose is the 1 m to the other one
    else:
        assert sigma < 0.05


@pytest.fixture(scope="module")
def changed_room_scene(tmp_path_factory):
    """Scene model of the synthetic room (the demo's, smaller) and query frames of its changed state."""
    from nr_reloc.cli.demo import DEFAULT_CONFIG
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map
    from nr_reloc.scene import SceneModel

    d = tmp_path_factory.mktemp("changed_room") / "map"
    build_map(open_sequence("synthetic:seed=0,path=map,n=40,size=160x120"), d, MapBuildConfig.from_yaml(DEFAULT_CONFIG),
              stages=("scene",), progress=False)
    return SceneModel.load(d), open_sequence("synthetic:seed=0,path=query,n=20,size=160x120")


def test_moved_objects_do_not_drag_a_close_pose_along_a_free_direction(changed_room_scene):
    """Query frames 15-18 of the changed room look at a wall, the floor and a table whose vase was
    moved 8-12 cm; little else fixes the pose along the wall. The coarse ICP stages reach the vase
    and drag a pose that starts 5 mm off by ~6 cm; the finest stage alone (with the colour
    tie-break) keeps it."""
    scene, queries = changed_room_scene
    coarse_only = PoseRefiner.from_scene(scene, PoseRefinerConfig(fine_only_candidates=0, colour_tie_depth_tolerance=0.0))
    default = PoseRefiner.from_scene(scene)
    for i in (15, 16, 17, 18):
        f = queries[i]
        T0 = perturb(f.T_world_cam, 0.005, 0.3, np.random.default_rng(i))[None]
        dragged = coarse_only.refine(f.depth, f.intrinsics, T0, color=f.color)
        assert translation_error_m(dragged.T_world_cam, f.T_world_cam) > 0.04
        kept = default.refine(f.depth, f.intrinsics, T0, color=f.color)
        assert kept.success, kept.reason
        assert translation_error_m(kept.T_world_cam, f.T_world_cam) < 0.01
        assert kept.refined_fine_only[kept.candidate_index]


@pytest.mark.parametrize("front_cap, winner", [(0.1, "truth"), (0.0, "shifted")])
def test_an_occluder_in_front_does_not_cost_the_true_pose_the_choice(room, view, front_cap, winner):
    """Most of the frame hidden by something 0.5 m in front of the mapped surfaces. A candidate
    8 cm forward along the optical axis renders every surface 8 cm nearer: its visible pixels
    disagree by 8 cm (not yet seeing through), its occluded ones by 8 cm less than the truth's.
    Counting the occluder's full depth difference, that wrong pose agrees better on average; with
    the in-front differences clipped (``depth_error_front_cap``) the truth wins. ICP is held still
    and the fitness gate off, so the two candidates reach the choice as given."""
    T, frame = view
    depth = frame.depth.copy()
    valid = depth > 0
    occluded = np.zeros_like(valid)
    occluded[:, : int(0.65 * depth.shape[1])] = True
    depth[occluded & valid] -= 0.5
    forward = np.eye(4)
    forward[2, 3] = 0.08
    cfg = PoseRefinerConfig(n_candidates=2, fine_only_candidates=0, min_fitness=0.0, basin_probes=0, o3d_max_distances=(0.004,), o3d_iterations=(0,),
                            o3d_target_voxels=(0.015,), o3d_source_voxels=(), depth_error_front_cap=front_cap)
    refiner = PoseRefiner(room.points, room.normals, room.render_depth, cfg)
    res = refiner.refine(depth, frame.intrinsics, np.stack([T @ forward, T]))
    assert res.success, res.reason
    assert np.all(np.asarray(res.candidate_depth_error) > 0)
    chosen = res.refined_from[res.candidate_index]
    assert chosen == (1 if winner == "truth" else 0), (res.refined_from, res.candidate_depth_error)
    if winner == "truth":
        assert translation_error_m(res.T_world_cam, T) < 1e-6


class _TwoBasins(PoseRefiner):
    """ICP stand-in with two basins of its cost, the true pose and a wrong one beside it: from
    any start within the coarse stage's 15 cm reach of a basin, it lands on the nearer one (the
    acceptance measures are the real ones)."""

    def __init__(self, room, basins, **cfg):
        super().__init__(room.points, room.normals, room.render_depth, PoseRefinerConfig(**cfg), scene_colors=room.colors)
        self.basins = [np.asarray(b, np.float64) for b in basins]

    def align(self, pts_cam, T0, backend=None, intr=None, fine_only=False, first_stage=0, stop_stage=None):
        d = [np.linalg.norm(b[:3, 3] - np.asarray(T0)[:3, 3]) for b in self.basins]
        k = int(np.argmin(d))
        return self.basins[k].copy() if d[k] < 0.15 else np.asarray(T0, np.float64)


@pytest.mark.parametrize("probes", [6, 0])
def test_the_basin_search_finds_the_right_pose_beside_a_wrong_basin(room, view, probes):
    """Every candidate lies in a wrong basin 8 cm to the side of the truth (along no axis of the
    camera), as RANSAC poses on a real room did 12-13 cm from it; the probes around the first choice
    reach the right basin, whose depth agrees better, and it is reported. The wrong basin passes the
    acceptance test too (fitness 0.72 in this room), so it widens the covariance to its distance."""
    T, frame = view
    offset = T[:3, :3] @ np.array([0.07, -0.045, 0.0])  # 8.3 cm, camera x and y
    wrong = T.copy()
    wrong[:3, 3] += offset
    rng = np.random.default_rng(21)
    cands = np.stack([perturb(wrong, 0.02, 1.0, rng) for _ in range(3)])
    refiner = _TwoBasins(room, [T, wrong], n_candidates=3, basin_probes=probes, covariance_alternatives_within=0.15)
    res = refiner.refine(frame.depth, frame.intrinsics, cands, color=frame.color)
    assert res.success, res.reason
    if probes:
        assert translation_error_m(res.T_world_cam, T) < 1e-6, (res.refined_from, res.candidate_depth_error)
        assert res.refined_from[res.candidate_index] == -1  # found by a probe
        sigma = np.sqrt(np.linalg.eigvalsh(res.covariance_alternatives[:3, :3]).max())
        assert 0.04 < sigma < 0.09  # the other basin, 8 cm away, is in the covariance
        assert np.allclose(res.covariance, res.covariance_frame + res.covariance_alternatives)
    else:  # without the search the wrong basin is all there is
        assert translation_error_m(res.T_world_cam, wrong) < 1e-6


class _ColourSaysTruth(_TwoBasins):
    """Two basins whose geometry both passes; only at the true pose do the colours agree. With
    ``slide``, the coarse ICP stages carry any start within reach onto the wrong basin and only the
    finest stage alone keeps a start near the truth, as walls that leave a direction free do."""

    def __init__(self, room, truth, wrong, slide=False, wrong_colour=0.1, **cfg):
        super().__init__(room, [truth, wrong], **cfg)
        self.truth, self.wrong, self.slide, self.wrong_colour = truth, wrong, slide, wrong_colour

    def align(self, pts_cam, T0, backend=None, intr=None, fine_only=False, first_stage=0, stop_stage=None):
        if self.slide and not fine_only:
            return self.wrong.copy() if np.linalg.norm(np.asarray(T0)[:3, 3] - self.truth[:3, 3]) < 0.15 else np.asarray(T0, np.float64)
        return super().align(pts_cam, T0, backend, intr, fine_only, first_stage, stop_stage)

    def colour_agreement(self, samples, T_world_cam):
        return 0.9 if np.linalg.norm(np.asarray(T_world_cam)[:3, 3] - self.truth[:3, 3]) < 0.01 else self.wrong_colour


@pytest.mark.parametrize("slide", [False, True], ids=["probes", "finest_stage"])
@pytest.mark.parametrize("second_look", [True, False])
def test_a_second_look_finds_the_right_pose_where_every_refined_one_fails_the_colour_check(room, view, slide, second_look):
    """Every refined candidate lies in a wrong basin whose geometry passes and whose colours do not
    (the first choice fails, so the basin search around it does not run). The second look reaches
    the right basin by the probes around that geometric best, or, where the coarse stages slide
    every start onto the wrong basin, by the finest stage alone; without it the frame is lost."""
    T, frame = view
    wrong = T.copy()
    wrong[:3, 3] += T[:3, :3] @ np.array([0.07, -0.045, 0.0])  # 8.3 cm beside the truth
    rng = np.random.default_rng(22)
    near = T if slide else wrong
    cands = np.stack([perturb(near, 0.01, 0.5, rng) for _ in range(3)])
    refiner = _ColourSaysTruth(room, T, wrong, slide=slide, n_candidates=3, fine_only_candidates=0, second_look=second_look,
                               slide_distance=0)
    res = refiner.refine(frame.depth, frame.intrinsics, cands, color=frame.color)
    if not second_look:
        assert not res.success and "colours do not match" in res.reason, res.reason
        assert not res.refined_fine_only.any() and (res.refined_from >= 0).all()
        return
    assert res.success, res.reason
    assert translation_error_m(res.T_world_cam, T) < 1e-6, (res.refined_from, res.candidate_colour_agreement)
    assert res.refined_fine_only[res.candidate_index] == slide
    assert (res.refined_from[res.candidate_index] == -1) != slide  # a probe, or a candidate by the finest stage


@pytest.mark.parametrize("slide_distance", [0.15, 0.0])
def test_a_candidate_the_coarse_stages_carry_away_is_refined_again_by_the_finest_stage(room, view, slide_distance):
    """Candidates a centimetre off the truth, which the coarse stages carry 25 cm away into a wrong
    basin that passes every check (colour agreement 0.6): refined again with the finest stage alone
    (it moved more than slide_distance), the start stays at the truth, whose depth and colours agree
    better, and it is reported; without the rule the wrong basin is."""
    T, frame = view
    wrong = T.copy()
    wrong[:3, 3] += T[:3, :3] @ np.array([0.2, -0.15, 0.0])  # 25 cm beside the truth
    rng = np.random.default_rng(23)
    cands = np.stack([perturb(T, 0.01, 0.5, rng) for _ in range(3)])
    refiner = _ColourSaysTruth(room, T, wrong, slide=True, wrong_colour=0.6, n_candidates=3, fine_only_candidates=0,
                               basin_probes=0, min_fitness=0.0, max_see_through=1.0, slide_distance=slide_distance)
    res = refiner.refine(frame.depth, frame.intrinsics, cands, color=frame.color)
    assert res.success, res.reason
    if slide_distance:
        assert translation_error_m(res.T_world_cam, T) < 1e-6, (res.refined_from, res.candidate_depth_error)
        assert res.refined_fine_only[res.candidate_index]
        assert res.refined_fine_only.tolist() == [False, True]  # one distinct candidate, refined twice
    else:
        assert translation_error_m(res.T_world_cam, wrong) < 1e-6
        assert not res.refined_fine_only.any()


class _ConvergesFromAnywhere(PoseRefiner):
    """ICP stand-in that lands on the true pose from any start (the acceptance measures are real)."""

    def __init__(self, room, truth, **cfg):
        super().__init__(room.points, room.normals, room.render_depth, PoseRefinerConfig(**cfg), scene_colors=room.colors)
        self.truth = np.asarray(truth, np.float64)

    def align(self, pts_cam, T0, backend=None, intr=None, fine_only=False, first_stage=0, stop_stage=None):
        return self.truth.copy()


@pytest.mark.parametrize("start_m, unsupported, widened", [(0.30, True, True), (0.05, True, False), (0.30, False, False)])
def test_a_pose_no_candidate_proposed_carries_the_nearest_candidate_in_its_covariance(room, view, start_m, unsupported, widened):
    """ICP reaches the pose from candidates ``start_m`` away. From beyond slide_distance (15 cm) the
    routing never proposed it, and the alternatives term holds the nearest candidate's offset; from
    5 cm it does not, nor with covariance_unsupported off."""
    T, frame = view
    offset = T.copy()
    offset[:3, 3] += T[:3, :3] @ np.array([start_m, 0.0, 0.0])
    cands = np.stack([offset, offset])
    refiner = _ConvergesFromAnywhere(room, T, n_candidates=2, basin_probes=0, covariance_unsupported=unsupported)
    res = refiner.refine(frame.depth, frame.intrinsics, cands, color=frame.color)
    assert res.success and translation_error_m(res.T_world_cam, T) < 1e-9, res.reason
    sigma = np.sqrt(np.linalg.eigvalsh(res.covariance_alternatives[:3, :3]).max())
    if widened:
        assert sigma == pytest.approx(start_m, rel=1e-6)
        assert np.allclose(res.covariance, res.covariance_frame + res.covariance_alternatives)
    else:
        assert sigma < 1e-9
