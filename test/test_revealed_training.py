"""Revealed-surface outlier training: what stands in front inside a rectangle replaced by the surfaces
around it continued, where those lie off the mapped structure; those pixels, and only those, are
outliers at every level."""

import numpy as np
import pytest
import torch

from test_moved_structure_training import TINY_NET
from test_occluder_training import small_room_and_tree
from nr_reloc.camera import Intrinsics
from nr_reloc.config import ConfigError
from nr_reloc.datasets.occluders import remove_foreground
from nr_reloc.features import prepare_image
from nr_reloc.frame import DatasetError, Frame
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.mapping import MapBuildConfig
from nr_reloc.refine.grid import PointGrid
from nr_reloc.training import TrainingConfig, TrainingData, train_tree

STRIDE = 2
SEED = 777
COV = (0.05, 0.3)


INTR = Intrinsics(fx=120.0, fy=120.0, cx=80.0, cy=60.0, width=160, height=120)
_RAY = np.stack([(np.arange(160)[None, :] - 80.0) / 120.0 + 0 * np.arange(120)[:, None],
                 (np.arange(120)[:, None] - 60.0) / 120.0 + 0 * np.arange(160)[None, :], np.ones((120, 160))], axis=-1)


def _plane_depth(n, d) -> np.ndarray:
    """(120, 160) depth of the plane n . x + d = 0 (camera frame; inf where the ray misses it)."""
    nr = _RAY @ np.asarray(n, float)
    with np.errstate(divide="ignore"):
        return np.where(nr < 0, -d / nr, np.inf)


def _frame(depth: np.ndarray, name: str) -> Frame:
    color = np.random.default_rng(0).integers(0, 255, depth.shape + (3,)).astype(np.uint8)
    return Frame(color, depth.astype(np.float32), INTR, np.eye(4), name, 0.0)


WALL = (np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0]), 2.0)  # a wall 2 m away, turned


def _wall_and_box(box_z: float = 1.2) -> Frame:
    """A 160 x 120 view of a turned wall with a box in front of it (textured, pose identity)."""
    depth = _plane_depth(*WALL)
    depth[40:80, 60:110] = box_z
    return _frame(depth, "wall_and_box")


def test_removed_foreground_shows_the_surface_behind_it():
    f = _wall_and_box()
    m = remove_foreground(f, np.random.default_rng(SEED), COV)
    mask, valid = m.changed_mask, f.depth > 0
    assert COV[0] <= mask.sum() / valid.sum() <= COV[1]
    # Only the box is replaced, by the wall continued behind it (exactly: it is one plane).
    wall = _plane_depth(*WALL)
    assert not mask[f.depth != 1.2].any()
    np.testing.assert_allclose(m.depth[mask], wall[mask], atol=5e-3)
    np.testing.assert_array_equal(m.depth[~mask], f.depth[~mask])
    np.testing.assert_array_equal(m.color[~mask], f.color[~mask])
    # Replaced colours are the frame's own kept colours (continued texture), not new ones.
    kept = {tuple(c) for c in f.color[~mask]}
    assert all(tuple(c) in kept for c in m.color[mask])
    # Deterministic in the seed.
    np.testing.assert_array_equal(remove_foreground(f, np.random.default_rng(SEED), COV).changed_mask, mask)


def test_behind_a_cupboard_in_a_corner_the_wall_and_the_floor_meet():
    # Camera 1.2 m above a floor, looking at a wall 2.5 m away; a cupboard in front of the corner.
    floor, wall = (np.array([0.0, -1.0, 0.0]), 1.2), (np.array([0.0, 0.0, -1.0]), 2.5)
    room = np.minimum(_plane_depth(*floor), _plane_depth(*wall))
    depth = room.copy()
    depth[50:110, 50:110] = 1.9
    f = _frame(depth, "corner")
    m = remove_foreground(f, np.random.default_rng(SEED), (0.05, 0.2))
    mask = m.changed_mask
    assert mask.sum() > 0 and not mask[depth != 1.9].any()
    # The nearest continued surface behind the cupboard: the wall above the corner, the floor below.
    np.testing.assert_allclose(m.depth[mask], room[mask], atol=5e-3)


def test_surfaces_the_map_has_are_never_shown_as_revealed():
    f = _wall_and_box()
    # Everything mapped: nothing can be revealed.
    with pytest.raises(DatasetError, match="could not uncover"):
        remove_foreground(f, SEED, COV, free_space=lambda p: np.zeros(len(p), bool))
    # The map has the left half of the space behind the box: only the right half is revealed.
    m = remove_foreground(f, SEED, COV, free_space=lambda p: p[:, 0] > 0.0)
    r, c = np.nonzero(m.changed_mask)
    assert len(r) and np.all((c - f.intrinsics.cx) > 0)
    # A flat wall has nothing in front of it.
    flat = _frame(_plane_depth(*WALL), "flat")
    with pytest.raises(DatasetError):
        remove_foreground(flat, SEED, COV)
    with pytest.raises(DatasetError, match="no pose"):
        remove_foreground(Frame(f.color, f.depth, f.intrinsics, None, "x", 0.0), SEED, COV)
    with pytest.raises(ValueError, match="coverage"):
        remove_foreground(f, SEED, (0.3, 0.1))


@pytest.fixture(scope="module")
def room():
    frames, tree = small_room_and_tree()
    # The scene model of the test: every mapping frame's points.
    pts = np.concatenate([transform_points(f.T_world_cam, prepare_image(f, 1).points_cam[prepare_image(f, 1).valid])
                          for f in frames])
    clean = TrainingData.from_frames(frames, tree, STRIDE)
    revealed = TrainingData.from_frames(frames, tree, STRIDE, revealed_copies=1, revealed_coverage=COV,
                                        revealed_seed=SEED, scene_points=pts)
    return frames, tree, pts, clean, revealed


def test_revealed_data_labels_exactly_the_replaced_pixels_off_the_map(room):
    frames, tree, pts, clean, revealed = room
    assert revealed.n_frames > len(frames)  # at least one frame got a copy
    grid = PointGrid(pts, 0.03)
    k_copy, row = 0, 0
    off = STRIDE // 2
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(revealed.labels[row], clean.labels[k])
        assert not revealed.occluder[row].any()
        row += 1
        try:
            m = remove_foreground(f, np.random.default_rng(SEED + k_copy), COV,
                                  lambda p: ~np.isfinite(grid.nearest(p, 0.03)[0]))
        except DatasetError:
            k_copy += 1
            continue
        k_copy += 1
        got = revealed.occluder[row]
        np.testing.assert_array_equal(got, m.changed_mask[off::STRIDE, off::STRIDE] & revealed.valid[row])
        assert np.all(revealed.labels[row][got] == -1)
        keep = ~got & revealed.valid[row] & clean.valid[k]
        np.testing.assert_array_equal(revealed.labels[row][keep], clean.labels[k][keep])
        # Every revealed pixel lies off the scene model.
        p = transform_points(f.T_world_cam, prepare_image(m, STRIDE).points_cam[got])
        assert np.all(~np.isfinite(grid.nearest(p, 0.03)[0]))
        row += 1
    assert row == revealed.n_frames


def test_revealed_options_are_checked():
    frames, tree = small_room_and_tree()
    with pytest.raises(MapError, match="scene model"):
        TrainingData.from_frames(frames[:1], tree, STRIDE, revealed_copies=1)
    with pytest.raises(ConfigError, match="outlier_labels"):
        TrainingConfig(revealed_copies=1, outlier_labels=False)
    with pytest.raises(ConfigError, match="revealed_coverage"):
        MapBuildConfig.from_dict({"training": {"revealed_coverage": [0.5, 0.2]}})
    with pytest.raises(ConfigError, match="revealed_seed"):
        MapBuildConfig.from_dict({"training": {"revealed_seed": -1}})
    assert TrainingConfig().revealed_copies == 0  # off by default, as in the paper


def test_training_with_revealed_copies(room, tmp_path, monkeypatch):
    from test_occluder_training import spy_on_batches

    frames, tree, pts, _, _ = room
    torch.set_num_threads(1)
    md = MapDirectory(tmp_path / "m", create=True)
    tree.save(md)
    cfg = TrainingConfig(frame_step=1, stride=STRIDE, batch_size=32, epochs=1, steps_per_epoch=3, revealed_copies=1,
                         revealed_coverage=list(COV), revealed_seed=SEED, outlier_fraction=0.0,
                         occluder_sample_fraction=0.25)
    seen = spy_on_batches(monkeypatch)
    train_tree(frames, tree, md, TINY_NET, cfg, preset_name="tiny", progress=False, scene_points=pts)
    assert md.section("routing")["revealed_copies"] == 1
    # The networks were trained on the revealed copies: the frames and their copies (a frame with
    # nothing in front to reveal has none), the revealed pixels
    # offered to every batch, and a quarter of each batch drawn from them as outliers.
    assert len(seen) == 3 * (tree.levels - 1)
    for s in seen:
        assert len(frames) < s["n_frames"] <= 2 * len(frames) and s["occluder_pixels"] > 0
        assert s["outlier_samples"] == round(0.25 * s["samples"])
