"""Space partition: geometry of the cuts, pruning, vectorized labels, persistence."""

import numpy as np
import pytest

from nr_reloc.config import ConfigError
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.partition import SpacePartitionTree, TreeConfig, cut_grid


def _room_points(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.0, 0.0, 0.5], [3.0, 2.0, 1.5], (n, 3))


def _brute_force_labels(tree, pts):
    """Node containing each point at each depth by testing every node's box (no tree traversal)."""
    pb = tree.to_box_frame(pts)
    out = np.full((len(pts), tree.levels), -1)
    for d in range(tree.levels):
        nodes = tree.nodes_at_depth(d)
        inside = np.all((pb[:, None] >= tree.box_min[nodes]) & (pb[:, None] < tree.box_max[nodes]), axis=2)
        hit = inside.any(axis=1)
        out[hit, d] = nodes[inside[hit].argmax(axis=1)]
    # A point whose ancestor was pruned has no node below it either.
    for d in range(1, tree.levels):
        out[out[:, d - 1] < 0, d] = -1
    return out


def test_cut_grid_halves_the_longest_edge_each_time():
    div, axes = cut_grid(np.array([4.0, 2.0, 1.0]), 4)
    # (4,2,1) -> x (2,2,1) -> tie, lowest axis x (1,2,1) -> y (1,1,1) -> x (0.5,1,1)
    assert axes == [0, 0, 1, 0]
    assert div.tolist() == [8, 2, 1]
    div, axes = cut_grid(np.array([1.0, 3.0, 1.4]), 3)
    assert axes == [1, 1, 2] and div.tolist() == [1, 4, 2]  # 1.5 > 1.4: y again, then z


def test_children_tile_the_parent_and_follow_the_longest_edge_rule():
    tree = SpacePartitionTree.build(_room_points(), TreeConfig(levels=3, branching=8, padding=0.0))
    for d in range(tree.levels - 1):
        for parent in tree.nodes_at_depth(d):
            kids = tree.children[parent][tree.children[parent] >= 0]
            assert len(kids) == tree.branching  # uniform points: nothing pruned
            lo, hi = tree.box_min[parent], tree.box_max[parent]
            vol = np.prod(hi - lo)
            kvol = np.prod(tree.box_max[kids] - tree.box_min[kids], axis=1)
            np.testing.assert_allclose(kvol.sum(), vol, rtol=1e-9)
            assert np.all(tree.box_min[kids] >= lo - 1e-12) and np.all(tree.box_max[kids] <= hi + 1e-12)
            # Disjoint: sample points of each child's interior fall in no sibling.
            centres = (tree.box_min[kids] + tree.box_max[kids]) / 2
            inside = np.all((centres[:, None] > tree.box_min[kids]) & (centres[:, None] < tree.box_max[kids]), axis=2)
            assert np.array_equal(inside, np.eye(len(kids), dtype=bool))
            # Each child is the parent cut by the longest-edge rule.
            div, _ = cut_grid(hi - lo, 3)
            np.testing.assert_allclose(tree.box_max[kids] - tree.box_min[kids], np.broadcast_to((hi - lo) / div, (8, 3)))
            assert np.array_equal(tree.parent[kids], np.full(8, parent))
            assert sorted(tree.slot[kids].tolist()) == list(range(8))


def test_empty_nodes_are_pruned_and_point_counts_add_up():
    rng = np.random.default_rng(1)
    # Points on two small patches far apart: most cells of the box stay empty.
    pts = np.concatenate([rng.uniform([0, 0, 0], [0.3, 0.3, 0.3], (500, 3)),
                          rng.uniform([3.7, 1.7, 0.7], [4, 2, 1], (500, 3))])
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=16, padding=0.0))
    per_depth = [len(tree.nodes_at_depth(d)) for d in range(3)]
    assert per_depth[1] == 2 and per_depth[2] < 2 * 16
    for n in range(tree.n_nodes):
        kids = tree.children[n][tree.children[n] >= 0]
        assert np.all(tree.n_points[kids] >= 1)
        if len(kids):
            assert tree.n_points[kids].sum() == tree.n_points[n]
    labels = tree.labels(pts)
    assert np.all(labels >= 0)  # every scene point has a node at every depth
    # The empty middle of the box has no node below the root.
    mid = tree.labels(np.array([[2.0, 1.0, 0.5]]))
    assert mid[0, 0] == 0 and np.all(mid[0, 1:] == -1)


@pytest.mark.parametrize("root_box", ["aabb", "pca"])
def test_labels_agree_with_brute_force(root_box):
    rng = np.random.default_rng(2)
    pts = _room_points(5000)
    pts = np.concatenate([pts[pts[:, 0] < 1.5], rng.uniform([-1, 0, 0.5], [3, 0.5, 1.5], (300, 3))])
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=4, branching=8, root_box=root_box))
    queries = np.concatenate([pts[:2000], rng.uniform([-2, -1, 0], [4, 3, 2], (3000, 3)),
                              np.full((1, 3), np.nan)])
    got = tree.labels(queries)
    assert got.shape == (len(queries), 4) and got.dtype == np.int64
    want = _brute_force_labels(tree, queries)
    assert np.array_equal(got, want)
    assert np.all(got[-1] == -1)
    assert np.any(got[:, 0] == -1) and np.any(got[:, -1] >= 0)


def test_compact_box_is_tighter_for_a_rotated_scene():
    rng = np.random.default_rng(3)
    local = rng.uniform([-2, -0.5, -0.25], [2, 0.5, 0.25], (4000, 3))
    a = np.deg2rad(35)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    pts = local @ R.T + [1, 2, 3]
    vol = {}
    for kind in ("aabb", "pca"):
        t = SpacePartitionTree.build(pts, TreeConfig(levels=2, branching=8, root_box=kind, padding=0.0))
        vol[kind] = np.prod(t.box_max[0] - t.box_min[0])
        assert np.allclose(t.R_box_world @ t.R_box_world.T, np.eye(3)) and np.linalg.det(t.R_box_world) > 0
    assert vol["pca"] < 0.6 * vol["aabb"]


def test_routes_identify_nodes():
    tree = SpacePartitionTree.build(_room_points(3000), TreeConfig(levels=3, branching=8))
    r = tree.routes(np.arange(tree.n_nodes))
    assert np.all(r[0] == -1)
    for n in tree.nodes_at_depth(2):
        p = tree.parent[n]
        assert r[n, 0] == tree.slot[p] and r[n, 1] == tree.slot[n]
    assert len(np.unique(r, axis=0)) == tree.n_nodes


def test_save_load_round_trip_and_errors(tmp_path):
    pts = _room_points(3000)
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=16, root_box="pca"))
    md = MapDirectory(tmp_path / "map", create=True)
    tree.save(md)
    back = SpacePartitionTree.load(MapDirectory(tmp_path / "map"))
    assert back.config == tree.config
    assert np.array_equal(back.labels(pts), tree.labels(pts))
    assert md.section("tree")["nodes_per_depth"][0] == 1
    (md.section_dir("tree") / "tree.npz").write_bytes(b"not a zip archive")
    with pytest.raises(MapError, match="tree.npz"):
        SpacePartitionTree.load(md)
    with pytest.raises(MapError, match="no 'tree' section"):
        SpacePartitionTree.load(MapDirectory(tmp_path / "empty", create=True))


def test_config_rejects_unknown_keys_and_bad_values():
    assert TreeConfig.from_dict({"levels": 5, "branching": 8}).levels == 5
    with pytest.raises(ConfigError, match="levls"):
        TreeConfig.from_dict({"levls": 5})
    with pytest.raises(ConfigError, match="power of two"):
        TreeConfig.from_dict({"branching": 12})
