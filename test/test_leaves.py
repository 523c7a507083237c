"""Leaf modes: mean shift finds known cluster centres, CSR lookup, persistence, config errors."""

import numpy as np
import pytest

from nr_reloc.config import ConfigError
from nr_reloc.leaves import LeafModes, LeafModesConfig
from nr_reloc.mapdir import MapDirectory, MapError


def _blobs(centres, n_each, std, rng):
    return np.concatenate([np.asarray(c) + rng.normal(0.0, std, (n, 3)) for c, n in zip(centres, n_each)]).astype(np.float32)


def test_mean_shift_finds_known_cluster_centres_and_weights():
    rng = np.random.default_rng(0)
    c0 = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.3, 0.2]])
    c1 = np.array([[2.0, 1.0, 0.5], [2.0, 1.5, 0.5]])
    p0 = _blobs(c0, [600, 300, 100], 0.01, rng)
    p1 = _blobs(c1, [200, 200], 0.015, rng)
    pts = np.concatenate([p0, p1])
    ids = np.concatenate([np.full(len(p0), 0), np.full(len(p1), 2)])
    lm = LeafModes.fit(pts, ids)
    assert lm.n_leaves == 3
    assert lm.leaf_offsets.tolist() == [0, 3, 3, 5]
    m0 = lm.means[0:3]
    # Sorted by weight: the 600-point blob first.
    np.testing.assert_allclose(m0, c0, atol=0.004)
    np.testing.assert_allclose(lm.weights[0:3], [0.6, 0.3, 0.1], atol=0.01)
    m1 = lm.means[3:5]
    assert min(np.linalg.norm(m1 - c1[0], axis=1)) < 0.005 and min(np.linalg.norm(m1 - c1[1], axis=1)) < 0.005
    # Covariance of an isotropic 1 cm blob (plus the 1e-4 m^2 regularization).
    np.testing.assert_allclose(np.diag(lm.covariances[0]), 1e-4 + 1e-4, rtol=0.2)
    assert not lm.uninformative.any()


def test_small_leaves_get_no_modes_and_spread_leaves_are_uninformative():
    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5), [0], indexing="ij"), -1).reshape(-1, 3) * 0.5
    spread = _blobs(grid, [40] * len(grid), 0.01, rng)  # 25 well separated modes
    tiny = rng.normal(size=(5, 3)).astype(np.float32)
    pts = np.concatenate([spread, tiny])
    ids = np.concatenate([np.zeros(len(spread), int), np.ones(5, int)])
    lm = LeafModes.fit(pts, ids, LeafModesConfig(max_modes=20, max_seeds=400))
    assert lm.modes_per_leaf_count[0] == 25
    assert lm.uninformative.tolist() == [True, False]
    assert lm.modes_per_leaf_count[1] == 0
    cand = lm.modes_of(np.array([[0, 1]]))
    assert not cand.valid.any()  # uninformative leaf skipped, empty leaf has nothing
    cand = lm.modes_of(np.array([[0, 1]]), skip_uninformative=False, modes_per_leaf=4)
    assert cand.valid.sum() == 4


def test_modes_of_gathers_valid_candidates_first_with_weights():
    rng = np.random.default_rng(2)
    a = _blobs([[0, 0, 0], [0.5, 0, 0]], [300, 100], 0.01, rng)
    b = _blobs([[3, 0, 0]], [100], 0.01, rng)
    lm = LeafModes.fit(np.concatenate([a, b]), np.concatenate([np.zeros(len(a), int), np.full(len(b), 1)]))
    ids = np.array([[1, 0], [-1, -1], [0, 7]])
    probs = np.array([[0.5, 0.25], [0.0, 0.0], [1.0, 0.1]], np.float32)
    c = lm.modes_of(ids, probs)
    assert c.means.shape == (3, 3, 3)
    assert c.valid.tolist() == [[True, True, True], [False, False, False], [True, True, False]]
    np.testing.assert_allclose(c.means[0, 0], [3, 0, 0], atol=0.005)
    np.testing.assert_allclose(c.weights[0], [0.5, 0.25 * 0.75, 0.25 * 0.25], atol=0.01)
    assert c.mode_index[1].tolist() == [-1, -1, -1]
    assert c.has_any.tolist() == [True, False, True]


def test_save_load_roundtrip_and_errors(tmp_path):
    rng = np.random.default_rng(3)
    pts = _blobs([[0, 0, 0], [1, 1, 1]], [50, 50], 0.01, rng)
    lm = LeafModes.fit(pts, np.repeat([0, 3], 50), LeafModesConfig(bandwidth=0.04))
    md = MapDirectory(tmp_path / "map", create=True)
    with pytest.raises(MapError, match="leaves"):
        LeafModes.load(md)
    lm.save(md)
    back = LeafModes.load(tmp_path / "map")
    for name in ("leaf_offsets", "means", "covariances", "weights", "uninformative"):
        np.testing.assert_array_equal(getattr(back, name), getattr(lm, name))
    assert back.config.bandwidth == 0.04
    assert md.section("leaves")["n_modes"] == 2
    (tmp_path / "map" / "leaves" / "leaf_modes.npz").write_bytes(b"garbage")
    with pytest.raises(MapError, match="leaf_modes.npz"):
        LeafModes.load(md)


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ConfigError, match="bandwith"):
        LeafModesConfig.from_dict({"bandwith": 0.05})
    with pytest.raises(ConfigError, match="bandwidth"):
        LeafModesConfig.from_dict({"bandwidth": -1.0})
    assert LeafModesConfig.from_dict({"max_modes": 12}).max_modes == 12


def test_collect_leaf_points_strides_frames_and_pixels():
    from nr_reloc.camera import Intrinsics
    from nr_reloc.frame import Frame
    from nr_reloc.leaves import collect_leaf_points

    intr = Intrinsics(50.0, 50.0, 9.5, 7.5, 20, 16)
    depth = np.full((16, 20), 2.0, np.float32)
    depth[0, 0] = 0.0
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    frames = [Frame(np.zeros((16, 20, 3), np.uint8), depth, intr, T if i != 2 else None, f"f{i}", 0.0) for i in range(4)]
    pts = collect_leaf_points(frames, LeafModesConfig(frame_stride=2, pixel_stride=4))
    # frames 0 and 2 selected, frame 2 has no pose; 4x5 pixels, pixel (0, 0) invalid
    assert pts.shape == (19, 3)
    np.testing.assert_allclose(pts[:, 2], 5.0)
