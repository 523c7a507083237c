"""Revealed-surface outlier training: what stands in front inside a rectangle replaced by the surfaces
around it continued, where those lie off the mapped structure; those pixels, and only those, are
outliers at every level."""

import numpy as np
import pytest
import torch

from test_moved_structure_training import TINY_NET
from test_occluder_training import small_room_and_tree
from nr_reloc.camera import Intrinsics
from nr_reloc.configtools import ConfigError
from nr_reloc.datasets.frame import DatasetError, Frame
from nr_reloc.datasets.occluders import _harmonic_fill, remove_foreground
from nr_reloc.features import prepare_image
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.mapping import MapBuildConfig
from nr_reloc.refine.grid import PointGrid
from nr_reloc.training import TrainingConfig, TrainingData, train_tree

STRIDE = 2
SEED = 777
COV = (0.05, 0.3)


def test_harmonic_fill_continues_a_plane_exactly():
    # Inverse depth of a plane is linear in the pixel coordinates; the fill must reproduce it.
    v, u = np.mgrid[0:40, 0:60].astype(np.float64)
    lin = 0.5 + 0.01 * u - 0.004 * v
    hole = np.zeros(lin.shape, bool)
    hole[10:30, 5:50] = True
    filled = _harmonic_fill(np.where(hole, 0.0, lin), hole)
    np.testing.assert_allclose(filled, lin, atol=1e-9)
    np.testing.assert_array_equal(filled[~hole], lin[~hole])


def _wall_and_box(box_z: float = 1.2) -> Frame:
    """A 160 x 120 view of a wall 2 m away with a box in front of it (textured, pose identity)."""
    intr = Intrinsics(fx=120.0, fy=120.0, cx=80.0, cy=60.0, width=160, height=120)
    depth = np.full((120, 160), 2.0, np.float32)
    depth[40:80, 60:110] = box_z
    rng = np.random.default_rng(0)
    color = rng.integers(0, 255, (120, 160, 3)).astype(np.uint8)
    return Frame(color, depth, intr, np.eye(4), "wall_and_box", 0.0)


def test_removed_foreground_shows_the_surroundings_behind_it():
    f = _wall_and_box()
    m = remove_foreground(f, np.random.default_rng(SEED), COV)
    mask, valid = m.changed_mask, f.depth > 0
    assert COV[0] <= mask.sum() / valid.sum() <= COV[1]
    # Only the box is replaced, by surfaces at least 10 cm behind it and no farther than the wall
    # around it (the continuation never overshoots what surrounds it).
    assert not mask[f.depth == 2.0].any()
    assert np.all(m.depth[mask] >= f.depth[mask] + 0.1)
    assert np.all(m.depth[mask] <= 2.0 + 1e-3)
    np.testing.assert_array_equal(m.depth[~mask], f.depth[~mask])
    np.testing.assert_array_equal(m.color[~mask], f.color[~mask])
    # Replaced colours are the frame's own kept colours (continued texture), not new ones.
    kept = {tuple(c) for c in f.color[~mask]}
    assert all(tuple(c) in kept for c in m.color[mask])
    # Deterministic in the seed.
    np.testing.assert_array_equal(remove_foreground(f, np.random.default_rng(SEED), COV).changed_mask, mask)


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
    flat = Frame(f.color, np.full_like(f.depth, 2.0), f.intrinsics, np.eye(4), "flat", 0.0)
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


def test_training_with_revealed_copies(room, tmp_path):
    frames, tree, pts, _, _ = room
    torch.set_num_threads(1)
    md = MapDirectory(tmp_path / "m", create=True)
    tree.save(md)
    cfg = TrainingConfig(frame_step=1, stride=STRIDE, batch_size=32, epochs=1, steps_per_epoch=3, revealed_copies=1,
                         revealed_coverage=list(COV), revealed_seed=SEED)
    train_tree(frames, tree, md, TINY_NET, cfg, preset_name="tiny", progress=False, scene_points=pts)
    assert md.section("routing")["revealed_copies"] == 1
