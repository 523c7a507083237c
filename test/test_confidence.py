"""The pose covariance: what a view constrains, the map's consistency, and what is done with both."""

import dataclasses
import logging

import numpy as np
import pytest

from _analytic_room import AnalyticRoom, look_at, small_intrinsics
from nr_reloc.confidence import (
    CHI2_3DOF_95, ConfidenceConfig, MapConsistency, nees, point_to_plane_covariance, pose_error_vectors, sigmas,
)
from nr_reloc.config import ConfigError
from nr_reloc.consistency import ConsistencyConfig, fused_positions, held_out_positions
from nr_reloc.geometry import se3_exp
from nr_reloc.mapdir import MapDirectory
from nr_reloc.pipeline import Relocalizer, RelocalizerConfig
from nr_reloc.refine import PoseRefiner
from test_pipeline import VIEWS, GroundTruthOracleRouter, leaves, room  # noqa: F401 (fixtures)


def test_a_corridor_view_is_uncertain_along_the_corridor():
    # An empty room seen so that only the wall y = 0 and the floor are in view: like a corridor,
    # nothing in the frame fixes the camera along x.
    room = AnalyticRoom(boxes=np.zeros((0, 2, 3)))
    T = look_at([2.0, 1.6, 1.3], [2.0, 0.0, 0.2])
    frame = room.frame(T, small_intrinsics(), noise_std=0.003)
    seen = frame.depth > 0
    refiner = PoseRefiner.from_scene(room)
    res = refiner.refine(frame.depth, frame.intrinsics, T, color=frame.color)
    assert res.success, res.reason
    pos = res.covariance[:3, :3]
    sigma_along, sigma_across = np.sqrt(pos[0, 0]), np.sqrt(pos[1, 1])
    assert sigma_along >= 5 * sigma_across, (sigma_along, sigma_across)
    assert sigmas(res.covariance)[0] == pytest.approx(sigma_along, rel=0.01)
    assert seen.mean() > 0.9  # the view is full of geometry; it just leaves x free
    # The same room seen into a corner constrains every direction.
    T2 = look_at([3.0, 2.8, 1.5], [0.3, 0.3, 0.4])
    f2 = room.frame(T2, small_intrinsics(), noise_std=0.003)
    r2 = refiner.refine(f2.depth, f2.intrinsics, T2, color=f2.color)
    assert r2.success and sigmas(r2.covariance)[0] < 0.01 * sigma_along


def test_point_to_plane_covariance_matches_the_residual_noise():
    # Points on three orthogonal planes with known normal noise: the predicted sigma of the
    # translation follows sigma_r / sqrt(points per plane).
    rng = np.random.default_rng(0)
    n_per = 2000
    q, s, n = [], [], []
    for axis in range(3):
        p = rng.uniform(0.5, 2.0, (n_per, 3))
        p[:, axis] = 0.0
        nn = np.zeros((n_per, 3))
        nn[:, axis] = 1.0
        s.append(p)
        n.append(nn)
        q.append(p + nn * rng.normal(0, 0.01, (n_per, 1)))
    cov, sr = point_to_plane_covariance(np.concatenate(q), np.concatenate(s), np.concatenate(n), np.eye(4))
    assert sr == pytest.approx(0.01, rel=0.05)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # Rotations share the planes' constraints with the translations, so the translation sigma is
    # a few times the one-plane figure 0.01 / sqrt(2000), and no more.
    assert 0.01 / np.sqrt(n_per) <= np.sqrt(cov[0, 0]) <= 5 * 0.01 / np.sqrt(n_per)


def test_nees_and_error_vectors():
    T = look_at([1.0, 2.0, 1.5], [0.0, 0.0, 0.5])
    d = np.array([0.01, -0.02, 0.005, 0.0, 0.0, 0.0])
    est = se3_exp(d) @ T
    dt, dw = pose_error_vectors(est, T)
    np.testing.assert_allclose(dt, est[:3, 3] - T[:3, 3])
    assert np.linalg.norm(dw) < 1e-9
    assert nees(np.array([0.02, 0.0, 0.0]), np.eye(3) * 0.01**2) == pytest.approx(4.0)
    assert CHI2_3DOF_95 == pytest.approx(7.8147, abs=1e-4)


def test_consistency_round_trips_through_the_manifest(tmp_path):
    c = MapConsistency.from_shifts(["a", "b", "c"], np.array([[0.01, 0, 0], [0, 0.02, 0], [0.06, 0, 0]]),
                                   np.radians([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]]), 4, ["d"], 0.05, 5.0)
    assert c.n_frames == 3 and c.n_tried == 4 and c.disagreeing == ["c"] and c.rejected == ["d"]
    assert c.position_sigma_m[0] == pytest.approx(np.sqrt((0.01**2 + 0.06**2) / 3))
    md = MapDirectory(tmp_path / "m", create=True)
    md.set_section("consistency", c.to_dict())
    back = MapConsistency.from_dict(MapDirectory(tmp_path / "m").section("consistency"))
    assert back == c
    np.testing.assert_allclose(np.diag(back.covariance(per_axis=True))[:3], np.square(c.position_sigma_m))


def test_disagreeing_frames_are_named_in_a_warning(caplog):
    from nr_reloc.consistency import warn_disagreeing

    c = MapConsistency.from_shifts(["f1", "f2", "f3"], np.array([[0.01, 0, 0], [0.0, 0.07, 0], [0, 0, 0.002]]),
                                   np.radians([[0, 0, 0], [0, 0, 0], [0, 6.0, 0]]), 3, [], 0.05, 5.0)
    assert c.disagreeing == ["f2", "f3"]
    with caplog.at_level(logging.WARNING, logger="nr_reloc.consistency"):
        warn_disagreeing(c, ConsistencyConfig())
    assert "2 of 3 held-out mapping frames disagree" in caplog.text and "f2, f3" in caplog.text


def test_held_out_frames_avoid_the_fused_ones():
    cfg = ConsistencyConfig(frame_step=10, max_frames=60)
    pos = held_out_positions(600, 2, cfg)
    assert len(pos) == 60 and all(p % 2 == 1 for p in pos)
    assert held_out_positions(600, 1, cfg)[:2] == [5, 15]
    assert len(held_out_positions(600, 2, ConsistencyConfig(frame_step=10, max_frames=7))) == 7
    assert held_out_positions(600, 2, ConsistencyConfig(frame_step=0)) == []
    # A short recording is held out more densely, so that it still measures its map term.
    short = held_out_positions(35, 2, cfg)
    assert len(short) >= cfg.min_frames and all(p % 2 == 1 for p in short)
    assert len(held_out_positions(35, 2, ConsistencyConfig(frame_step=10, min_frames=2))) == 4  # twice min_frames
    # Checked against other folds, the map itself fuses what it would without the estimate; checked
    # against its own model (one fold), a frame it would fuse is removed from fusion.
    held = held_out_positions(40, 1, cfg)
    assert fused_positions(40, 1, held, cfg) is None
    assert fused_positions(40, 1, held, ConsistencyConfig(folds=1)) == [p for p in range(40) if p not in held]
    assert fused_positions(600, 2, held_out_positions(600, 2, cfg), ConsistencyConfig(folds=1)) is None
    with pytest.raises(ConfigError, match="frame_step"):
        ConsistencyConfig.from_dict({"frame_step": -1})


def test_the_map_term_replaces_the_floor_and_uncertain_poses_fail_or_are_flagged(room, leaves):
    T = look_at(*VIEWS[0])
    frame = room.frame(T, small_intrinsics(), noise_std=0.003)
    base = {"routing": {"n_queries": 512}}
    cons = MapConsistency.fixed_floor(0.03, 1.0)
    res = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict(base), consistency=cons).relocalize(frame)
    assert res.success, res.reason
    std = np.sqrt(np.diag(res.covariance))
    assert np.all(std[:3] >= 0.03) and np.all(std[:3] < 0.035)
    assert res.position_sigma_m == pytest.approx(sigmas(res.covariance)[0]) and 0.03 <= res.position_sigma_m < 0.035
    assert 1.0 <= res.rotation_sigma_deg < 1.2 and not res.uncertain

    strict = {**base, "confidence": {"max_position_sigma_m": 0.02, "on_uncertain": "fail"}}
    failed = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict(strict),
                         consistency=cons).relocalize(frame)
    assert not failed.success and failed.reason.startswith("pose too uncertain") and failed.T_world_cam is not None
    flag = {**base, "confidence": {"max_position_sigma_m": 0.02, "on_uncertain": "flag"}}
    flagged = Relocalizer(room, GroundTruthOracleRouter(leaves), leaves, RelocalizerConfig.from_dict(flag),
                          consistency=cons).relocalize(frame)
    assert flagged.success and flagged.uncertain
    with pytest.raises(ConfigError, match="on_uncertain"):
        RelocalizerConfig.from_dict({"confidence": {"on_uncertain": "ignore"}})


class NoisyPoses:
    """A mapping sequence whose recorded poses carry Gaussian noise of known size (per world axis)."""

    def __init__(self, base, sigma_m, sigma_deg, seed=0):
        self.base, self.name = base, base.name + "+pose noise"
        rng = np.random.default_rng(seed)
        self.dt = rng.normal(0, sigma_m, (len(base), 3))
        self.dw = np.radians(rng.normal(0, sigma_deg, (len(base), 3)))

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        from nr_reloc.geometry import so3_exp

        f = self.base[i]
        T = np.array(f.T_world_cam, np.float64)
        T[:3, :3] = so3_exp(self.dw[i]) @ T[:3, :3]
        T[:3, 3] += self.dt[i]
        return dataclasses.replace(f, T_world_cam=T)


@pytest.mark.parametrize("sigma_m, folds", [(0.01, 1), (0.02, 4)])
def test_injected_pose_noise_is_recovered_by_the_consistency_estimate(tmp_path, sigma_m, folds):
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    frames = NoisyPoses(open_sequence("synthetic:seed=0,path=map,n=64,size=160x120"), sigma_m, 0.2, seed=1)
    cfg = MapBuildConfig.from_dict({"scene": {"voxel_size_m": 0.02, "sdf_trunc_m": 0.08, "frame_stride": 2, "depth_max_m": 6.0},
                                    "consistency": {"frame_step": 4, "folds": folds}})
    rep = build_map(frames, tmp_path / "m", cfg, stages=("scene", "consistency"), progress=False)
    c = rep.consistency
    assert c is not None and c.n_frames >= 12, c
    est = float(np.sqrt(np.mean(np.square(c.position_sigma_m))))
    assert est == pytest.approx(sigma_m, rel=0.3), (est, c.position_sigma_m)
    # Each shift is stored with its distance from the cameras its model was fused from, and the
    # map's own cameras are stored for the query's distance.
    assert c.distance_model is not None and len(c.map_camera_centres_m) >= 16
    assert len(c.map_camera_axes) == len(c.map_camera_centres_m) and 1.0 < c.view_depth_m < 6.0
    assert all(np.isfinite(r["nearest_map_camera_m"]) for r in c.shifts)
    assert len(c.shifts) > c.n_frames if folds > 1 else len(c.shifts) == c.n_frames  # two designs with folds
    assert MapConsistency.from_dict(MapDirectory(tmp_path / "m").section("consistency")) == c


class DriftingLaps(NoisyPoses):
    """Two laps of one mapping path whose recorded poses drift slowly: frame i of the 2N is off by
    ``drift_m`` x i / (2N - 1) along x (odometry drift between stretches of one recording)."""

    def __init__(self, base, drift_m):
        self.base, self.name, self.n = base, base.name + "+drift", len(base)
        ramp = np.arange(2 * self.n) / (2 * self.n - 1)
        self.dt = np.outer(ramp, [drift_m, 0.0, 0.0])
        self.dw = np.zeros((2 * self.n, 3))

    def __len__(self):
        return 2 * self.n

    def __getitem__(self, i):
        from nr_reloc.geometry import so3_exp

        f = self.base[i % self.n]
        T = np.array(f.T_world_cam, np.float64)
        T[:3, :3] = so3_exp(self.dw[i]) @ T[:3, :3]
        T[:3, 3] += self.dt[i]
        return dataclasses.replace(f, T_world_cam=T, frame_id=f"lap{i // self.n}/{f.frame_id}")


def test_a_drift_between_stretches_of_the_path_enters_the_map_term(tmp_path):
    """Neighbours of a held-out block drift with it, so the blocks' spread misses a drift that a
    query recorded on another stretch of the path is off by; held out as contiguous stretches,
    the same frames measure it, and the map term takes the larger spread."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    frames = DriftingLaps(open_sequence("synthetic:seed=0,path=map,n=32,size=160x120"), 0.08)
    base = {"scene": {"voxel_size_m": 0.02, "sdf_trunc_m": 0.08, "frame_stride": 2, "depth_max_m": 6.0},
            "consistency": {"frame_step": 4, "folds": 4}}
    c = build_map(frames, tmp_path / "m", MapBuildConfig.from_dict(base), stages=("scene", "consistency"), progress=False).consistency
    assert c is not None and c.stretch_position_sigma_m is not None and c.stretch_frames >= 8, c
    blocks, stretch = c.position_sigma_m[0], c.stretch_position_sigma_m[0]
    # The laps are 4 cm apart at every place; the blocks' far design sees part of it.
    assert stretch > 0.03 and stretch > 1.2 * blocks, (c.position_sigma_m, c.stretch_position_sigma_m)
    # Close to a mapping camera the blocks' term shrinks; the stretch spread holds.
    near = np.asarray(frames[10].T_world_cam, np.float64)
    assert np.diag(c.covariance(near, per_axis=True))[0] == pytest.approx(stretch**2)
    assert "other stretches of the path" in c.summary_line()
    assert MapConsistency.from_dict(MapDirectory(tmp_path / "m").section("consistency")) == c
    off = MapBuildConfig.from_dict({**base, "consistency": {**base["consistency"], "contiguous_design": False}})
    c_off = build_map(frames, tmp_path / "n", off, stages=("scene", "consistency"), progress=False).consistency
    assert c_off.stretch_position_sigma_m is None and c_off.position_sigma_m == c.position_sigma_m


def test_the_map_term_is_the_larger_of_the_two_spreads_per_axis_then_isotropic():
    c = MapConsistency(8, 8, (0.01, 0.02, 0.005), (0.5, 0.4, 0.3), stretch_position_sigma_m=(0.03, 0.01, 0.005),
                       stretch_rotation_sigma_deg=(0.2, 0.8, 0.3), stretch_frames=8)
    np.testing.assert_allclose(np.sqrt(np.diag(c.covariance(per_axis=True)))[:3], [0.03, 0.02, 0.005])
    np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(c.covariance(per_axis=True))))[3:], [0.5, 0.8, 0.3])
    # As the relocalizer takes it: every axis of a block at the block's largest.
    np.testing.assert_allclose(np.sqrt(np.diag(c.covariance()))[:3], [0.03] * 3)
    np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(c.covariance())))[3:], [0.8] * 3)
    pose = np.eye(4)
    assert np.count_nonzero(c.covariance(pose) - np.diag(np.diag(c.covariance(pose)))) == 0  # still diagonal
    # A manifest written before the stretch spread existed loads without it.
    d = c.to_dict()
    for k in ("stretch_position_sigma_m", "stretch_rotation_sigma_deg", "stretch_frames"):
        d.pop(k)
    old = MapConsistency.from_dict(d)
    assert old.stretch_position_sigma_m is None
    np.testing.assert_allclose(np.sqrt(np.diag(old.covariance(per_axis=True)))[:3], [0.01, 0.02, 0.005])


def test_a_map_without_consistency_loads_with_the_floor_and_a_warning(tmp_path, caplog):
    from test_mapping import SPEC, TINY

    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapping import MapBuildConfig, build_map

    cfg = MapBuildConfig.from_dict({**TINY, "consistency": {"frame_step": 0}})
    build_map(open_sequence(SPEC), tmp_path / "m", cfg, progress=False)
    assert not MapDirectory(tmp_path / "m").has_section("consistency")
    with caplog.at_level(logging.WARNING, logger="nr_reloc.pipeline"):
        reloc = Relocalizer.from_map_dir(tmp_path / "m")
    assert "no consistency estimate" in caplog.text and "fixed floor" in caplog.text
    assert reloc.consistency.source == "fixed_floor"
    np.testing.assert_allclose(np.sqrt(np.diag(reloc.consistency.covariance()))[:3], 0.01)
    # With the section present it is used instead, and no warning is given.
    MapDirectory(tmp_path / "m").set_section("consistency", MapConsistency.from_shifts(
        [f"x{i}" for i in range(5)], np.full((5, 3), 0.004), np.zeros((5, 3)), 5, [], 0.05, 5.0).to_dict())
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="nr_reloc.pipeline"):
        reloc = Relocalizer.from_map_dir(tmp_path / "m")
    assert "no consistency estimate" not in caplog.text
    np.testing.assert_allclose(reloc.consistency.position_sigma_m, 0.004)


def test_the_map_term_is_the_measured_spread():
    """Without a position (or a distance model) the map term is the measured mean square shift per
    axis (each block at its largest axis, as the relocalizer takes it), whatever the number of
    frames; a fixed floor is used as given."""
    rms = np.array([0.01, 0.02, 0.005])
    for n in (8, 60):
        c = MapConsistency(n, n, tuple(rms), (0.5, 0.4, 0.3))
        np.testing.assert_allclose(np.diag(c.covariance(per_axis=True))[:3], rms**2)
        np.testing.assert_allclose(np.diag(c.covariance(per_axis=True))[3:], np.radians([0.5, 0.4, 0.3]) ** 2)
        np.testing.assert_allclose(np.diag(c.covariance())[:3], 0.02**2)
        np.testing.assert_allclose(np.diag(c.covariance())[3:], np.radians(0.5) ** 2)
        np.testing.assert_allclose(c.covariance(np.array([1.0, 2.0, 3.0])), c.covariance())  # no cameras recorded
    np.testing.assert_allclose(np.diag(MapConsistency.fixed_floor(0.01, 0.5).covariance())[:3], 1e-4)


def test_the_map_term_grows_with_the_distance_from_the_mapping_cameras(tmp_path):
    """Shifts whose spread grows with the distance from the nearest fused camera (variance
    a + b d^2, known) give back that law; the map term at a pose is taken at its distance from
    the map's cameras: the measured mean square at the held-out frames' mean distance, more
    farther out, less (down to the intercept) right at a camera."""
    from nr_reloc.confidence import fit_distance_model

    rng = np.random.default_rng(3)
    n = 400
    d = rng.uniform(0.0, 0.6, n)
    a, b = 0.01**2, 0.04**2  # per-axis variance (m^2) at d = 0, growth per m^2
    t = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(a + b * d**2)[:, None]
    w = np.radians(rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(0.2**2 + 1.0 * d**2)[:, None])
    model = fit_distance_model(d, np.linalg.norm(t, axis=1), np.degrees(np.linalg.norm(w, axis=1)))
    assert model["position"][0] == pytest.approx(3 * a, rel=0.3) and model["position"][1] == pytest.approx(3 * b, rel=0.3)
    assert model["rotation"][1] == pytest.approx(3.0, rel=0.3)

    centres = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    cams = np.tile(np.eye(4), (2, 1, 1))
    cams[:, :3, 3] = centres
    c = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, w, n, [], 0.5, 20.0, distances_m=d, map_cameras=cams)
    assert c.nearest_map_camera_m([0.5, 0.3, 1.0]) == pytest.approx(np.hypot(0.5, 0.3))
    assert c.nearest_map_camera_m(np.array([[1.0, 0, 0, 0.5], [0, 1, 0, 0.3], [0, 0, 1, 1.0], [0, 0, 0, 1]])) == pytest.approx(
        np.hypot(0.5, 0.3))  # view_depth_m 0: centre distance alone
    mean_d = np.sqrt(np.mean(d**2))
    at_mean = c.covariance(np.array([0.0, mean_d, 1.0]))
    np.testing.assert_allclose(np.diag(at_mean), np.diag(c.covariance()), rtol=1e-9)
    near, far = c.covariance(np.array([0.0, 0.0, 1.0])), c.covariance(np.array([0.0, 0.6, 1.0]))
    expected_far = (a + b * 0.36) / (a + b * mean_d**2)
    assert np.diag(far)[0] / np.diag(at_mean)[0] == pytest.approx(expected_far, rel=0.25)
    assert np.diag(near)[0] < np.diag(at_mean)[0] < np.diag(far)[0]
    assert np.diag(near)[3] < np.diag(at_mean)[3] < np.diag(far)[3]
    assert all(r["nearest_map_camera_m"] == pytest.approx(x, abs=1e-4) for r, x in zip(c.shifts, d))
    # Round trip, and a section without distances (maps built before) keeps a constant map term.
    md = MapDirectory(tmp_path / "m", create=True)
    md.set_section("consistency", c.to_dict())
    back = MapConsistency.from_dict(MapDirectory(tmp_path / "m").section("consistency"))
    assert back == c
    np.testing.assert_allclose(back.covariance(np.array([0.0, 0.6, 1.0])), far)
    old = {k: v for k, v in c.to_dict().items() if k not in ("distance_model", "map_camera_centres_m", "map_camera_axes",
                                                              "view_depth_m")}
    np.testing.assert_allclose(MapConsistency.from_dict(old).covariance(np.array([0.0, 0.6, 1.0])), c.covariance())


def test_the_rotation_map_term_grows_at_least_as_the_position_term():
    """Held-out frames whose rotation shifts show no growth with distance (flat slope) while their
    position shifts do: farther out than their mean distance the rotation variance grows by the
    position's factor; closer in it keeps its own (flat) value, not the position's smaller one."""
    rng = np.random.default_rng(7)
    n = 200
    d = rng.uniform(0.0, 0.4, n)
    t = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(0.005**2 + 0.03**2 * d**2)[:, None]
    w = np.radians(rng.normal(0.0, 0.4, (n, 3)))
    cams = np.tile(np.eye(4), (1, 1, 1))
    c = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, w, n, [], 0.5, 20.0, distances_m=d, map_cameras=cams)
    m = c.distance_model

    def own(block, dist):
        a, b = m[block]
        return (a + b * dist**2) / (a + b * m["mean_d2"])

    mean = c.covariance()
    for dist in (0.0, 0.2, 0.8):
        cov = c.covariance(np.array([dist, 0.0, 0.0]))
        fp = np.diag(cov)[0] / np.diag(mean)[0]
        assert fp == pytest.approx(own("position", dist), rel=1e-9)
        np.testing.assert_allclose(np.diag(cov)[3:] / np.diag(mean)[3:], max(fp, own("rotation", dist)), rtol=1e-9)
    assert own("rotation", 0.8) < 0.5 * own("position", 0.8)  # far out the position's growth decides
    assert own("rotation", 0.0) > own("position", 0.0)  # close in the rotation keeps its own


def test_a_map_term_close_to_a_mapping_camera_keeps_a_tenth_of_the_mean_square():
    from nr_reloc.confidence import fit_distance_model

    d = np.linspace(0.0, 0.5, 50)
    shift = 0.1 * d  # no error at all at a camera, by construction
    m = fit_distance_model(d, shift, np.zeros_like(d) + 0.3)
    assert m["position"][0] == pytest.approx(0.1 * np.mean(shift**2))
    assert m["rotation"][1] == pytest.approx(0.0, abs=1e-12)
    assert fit_distance_model(d[:4], shift[:4], shift[:4]) is None


def test_the_map_term_leaves_out_the_held_out_refinements_own_noise():
    """Shifts = map disagreement (known) + refinement noise whose size each refinement reported:
    the map term keeps the disagreement only (a query adds its own frame term on top), per axis
    and in the distance model, and never drops below a tenth of the mean square shift."""
    from nr_reloc.confidence import fit_distance_model

    rng = np.random.default_rng(5)
    n = 2000
    d = rng.uniform(0.0, 0.5, n)
    map_var, noise_var = 0.01**2, 0.015**2  # per axis, m^2
    t = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(map_var + noise_var)
    w = np.radians(rng.normal(0.0, 0.3, (n, 3)))
    covs = np.zeros((n, 6, 6))
    covs[:, [0, 1, 2], [0, 1, 2]] = noise_var
    covs[:, [3, 4, 5], [3, 4, 5]] = np.radians(0.2) ** 2
    c = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, w, n, [], 0.5, 20.0, distances_m=d, frame_covariances=covs)
    np.testing.assert_allclose(c.position_sigma_m, np.sqrt(map_var), rtol=0.1)
    np.testing.assert_allclose(c.rotation_sigma_deg, np.sqrt(0.3**2 - 0.2**2), rtol=0.1)
    assert c.distance_model["position"][0] == pytest.approx(3 * map_var, rel=0.2)
    assert c.shifts[0]["frame_sigma_m"] == pytest.approx(np.sqrt(3 * noise_var), rel=1e-3)
    plain = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, w, n, [], 0.5, 20.0, distances_m=d)
    np.testing.assert_allclose(plain.position_sigma_m, np.sqrt(map_var + noise_var), rtol=0.1)
    # Noise larger than the shifts themselves: a tenth of the mean square stays.
    loud = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, w, n, [], 0.5, 20.0, frame_covariances=covs * 10)
    np.testing.assert_allclose(np.square(loud.position_sigma_m), 0.1 * np.mean(t**2, axis=0), rtol=1e-9)
    m = fit_distance_model(d, np.linalg.norm(t, axis=1), np.zeros(n), np.full(n, 30 * noise_var), np.zeros(n))
    assert m["position"] == [pytest.approx(0.1 * np.mean(np.sum(t**2, axis=1))), 0.0]


def test_a_camera_turned_on_the_spot_is_as_far_in_view_as_one_moved_by_depth_times_angle():
    """The view distance counts a turn of one radian as ``view_depth_m`` metres; the map term
    grows with it, and a map without stored axes measures centre distance alone."""
    from scipy.spatial.transform import Rotation

    from nr_reloc.confidence import view_distance

    centres = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    turned = Rotation.from_euler("y", 30, degrees=True).apply([0.0, 0.0, 1.0])
    assert view_distance([0.1, 0.0, 0.0], turned, centres, axes, 2.0) == pytest.approx(0.1 + 2.0 * np.radians(30))
    assert view_distance([0.1, 0.0, 0.0], turned, centres, axes, 0.0) == pytest.approx(0.1)
    assert view_distance([0.1, 0.0, 0.0], None, centres, None, 2.0) == pytest.approx(0.1)
    assert view_distance([0.0, 0.0, 0.0], axes[0], np.zeros((0, 3)), np.zeros((0, 3)), 2.0) == float("inf")

    rng = np.random.default_rng(0)
    n = 50
    d = rng.uniform(0.0, 0.5, n)
    t = rng.normal(0.0, 1.0, (n, 3)) * np.sqrt(0.005**2 + 0.03**2 * d**2)[:, None]
    cams = np.tile(np.eye(4), (3, 1, 1))
    cams[:, 0, 3] = [0.0, 0.005, 1.0]  # the first two share a centimetre cell and an axis: thinned to one
    c = MapConsistency.from_shifts([f"f{i}" for i in range(n)], t, np.zeros((n, 3)), n, [], 0.5, 20.0, distances_m=d,
                                   map_cameras=cams, view_depth_m=2.0)
    assert len(c.map_camera_centres_m) == 2 and c.view_depth_m == 2.0
    here = np.eye(4)
    away = np.eye(4)
    away[:3, :3] = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    assert c.nearest_map_camera_m(away) == pytest.approx(2.0 * np.radians(10))
    assert c.covariance(away)[0, 0] > c.covariance(here)[0, 0]
    back = MapConsistency.from_dict(c.to_dict())
    assert back == c and back.nearest_map_camera_m(away) == pytest.approx(c.nearest_map_camera_m(away))
    legacy = MapConsistency.from_dict({k: v for k, v in c.to_dict().items() if k not in ("map_camera_axes", "view_depth_m")})
    assert legacy.nearest_map_camera_m(away) == pytest.approx(0.0)
