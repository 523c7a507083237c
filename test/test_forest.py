"""The neural forest: turned root boxes, a forest of one tree routes as the tree, forest maps save and load."""

import json
import shutil

import numpy as np
import pytest
import torch

from nr_reloc.datasets import open_sequence
from nr_reloc.forest import NeuralForest, load_routing, pool_leaves
from nr_reloc.leaves import LeafModes
from nr_reloc.mapdir import FORMAT_VERSION, MapDirectory, MapError
from nr_reloc.mapping import MapBuildConfig, build_map
from nr_reloc.partition import SpacePartitionTree, TreeConfig
from nr_reloc.pipeline import Relocalizer
from nr_reloc.router import NeuralRouter
from nr_reloc.config import ConfigError
from nr_reloc.geometry import translation_error_m

MAP_SPEC = "synthetic:seed=0,path=map,n=12,size=160x120"
QUERY_SPEC = "synthetic:seed=0,path=query,n=2,size=160x120"
TINY = {
    "scene": {"voxel_size_m": 0.04, "sdf_trunc_m": 0.12, "depth_max_m": 6.0, "frame_stride": 1},
    "tree": {"levels": 3, "branching": 8},
    "network": {"n_context": 16, "query_widths": [8, 8], "context_widths": [8, 16], "classifier_widths": [32, 32],
                "hyper_widths": [16], "min_context_points": 4},
    "training": {"frame_step": 2, "stride": 4, "batch_size": 64, "epochs": 1, "steps_per_epoch": 20},
    "leaves": {"frame_stride": 2, "pixel_stride": 4},
    "forest_trees": 2,
}


@pytest.fixture(scope="module")
def forest_map(tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("forest") / "map"
    build_map(open_sequence(MAP_SPEC), path, MapBuildConfig.from_dict(TINY), source=MAP_SPEC, progress=False)
    return path


def test_a_turned_root_box_still_holds_every_point():
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [4.0, 3.0, 2.5], (3000, 3))
    base = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8))
    same = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8, root_yaw_deg=0.0))
    np.testing.assert_array_equal(base.box_min, same.box_min)
    turned = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8, root_yaw_deg=30.0))
    # Turned about the shortest (vertical, z) axis: z stays the box's z, x and y turn by 30 degrees.
    np.testing.assert_allclose(turned.R_box_world[2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arccos(turned.R_box_world[0, 0])), 30.0, atol=1e-9)
    assert np.all(turned.labels(pts)[:, 0] == 0)
    assert not np.array_equal(base.labels(pts)[:, -1], turned.labels(pts)[:, -1])


def test_a_forest_of_one_tree_routes_as_the_tree(forest_map):
    router = NeuralRouter.load(MapDirectory(forest_map))
    forest = NeuralForest([router])
    for i, f in enumerate(open_sequence(QUERY_SPEC)):
        a = router.route(f, 300, 4, rng=np.random.default_rng(i))
        b = forest.route(f, 300, 4, rng=np.random.default_rng(i))
        for name in ("pixels", "points_cam", "colors", "leaf_ids", "leaf_probs", "inlier_mask"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    leaves = LeafModes.load(MapDirectory(forest_map))
    assert pool_leaves([leaves]) is leaves


def test_forest_maps_save_and_load(forest_map):
    md = MapDirectory(forest_map)
    assert md.manifest["format_version"] == FORMAT_VERSION == 2
    assert md.section("forest") == {"n_trees": 2, "trees": ["forest/tree_1"], "root_yaw_deg": [0.0, 45.0]}
    router, leaves = load_routing(md)
    assert isinstance(router, NeuralForest) and router.n_trees == 2
    t0, t1 = (r.tree for r in router.routers)
    assert not np.allclose(t0.R_box_world, t1.R_box_world)
    assert t1.config.root_yaw_deg == 45.0
    assert leaves.n_leaves == t0.n_nodes + t1.n_nodes
    np.testing.assert_array_equal(router.node_offsets, [0, t0.n_nodes])
    f = open_sequence(QUERY_SPEC)[0]
    out = router.route(f, 200, 3, rng=np.random.default_rng(0))
    assert out.leaf_ids.shape == (len(out.pixels), 6)
    # Columns 3..5 are tree 1's own routing, in pooled numbering.
    own = router.routers[1].route(f, 200, 3, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(out.leaf_ids[:, 3:], np.where(own.leaf_ids >= 0, own.leaf_ids + t0.n_nodes, -1))
    # The pooled leaf modes of a tree-1 leaf are that leaf's modes in tree 1's own leaf modes.
    lv1 = LeafModes.load(MapDirectory(forest_map / "forest" / "tree_1"))
    leaf = int(np.flatnonzero(lv1.modes_per_leaf_count > 0)[0])
    a, b = leaves.modes_of(np.array([[leaf + t0.n_nodes]])), lv1.modes_of(np.array([[leaf]]))
    np.testing.assert_array_equal(a.means, b.means)
    # The relocalizer loads the forest from the map directory and pools its correspondences.
    reloc = Relocalizer.from_map_dir(forest_map)
    assert isinstance(reloc.router, NeuralForest) and reloc.leaves.n_leaves == t0.n_nodes + t1.n_nodes
    asked = []
    real_modes_of = reloc.leaves.modes_of

    def recording(leaf_ids, *args, **kwargs):
        asked.append(np.asarray(leaf_ids).copy())
        return real_modes_of(leaf_ids, *args, **kwargs)

    reloc.leaves.modes_of = recording
    res = reloc.relocalize(f)
    assert res.reason  # a result (success or a reason), not an exception
    # Every routed pixel asked for the modes of both trees' leaves (top_k columns each), in pooled numbering.
    ids = asked[0]
    k = reloc.config.routing.top_k
    assert ids.shape[1] == 2 * k
    assert np.all(ids[:, :k] < t0.n_nodes) and np.all((ids[:, k:] == -1) | (ids[:, k:] >= t0.n_nodes))
    assert (ids[:, :k] >= 0).any() and (ids[:, k:] >= t0.n_nodes).any()


def test_a_map_written_before_forests_still_loads(forest_map, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(forest_map, old)
    shutil.rmtree(old / "forest")
    m = json.loads((old / "manifest.json").read_text())
    m["format_version"] = 1
    del m["sections"]["forest"]
    (old / "manifest.json").write_text(json.dumps(m))
    router, leaves = load_routing(old)
    assert isinstance(router, NeuralRouter)
    f = open_sequence(QUERY_SPEC)[0]
    forest, _ = load_routing(forest_map)
    a = router.route(f, 200, 3, rng=np.random.default_rng(1))
    b = forest.route(f, 200, 3, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a.leaf_ids, b.leaf_ids[:, :3])
    assert isinstance(Relocalizer.from_map_dir(old).router, NeuralRouter)
    # Unknown versions are still refused.
    m["format_version"] = 99
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(MapError, match="format_version 99"):
        MapDirectory(old)


def test_forest_trees_is_checked():
    with pytest.raises(ConfigError, match="forest_trees"):
        MapBuildConfig.from_dict({"forest_trees": 0})


def test_train_refuses_a_forest_map_instead_of_retraining_its_first_tree(forest_map, capsys):
    from nr_reloc.cli import main

    before = {p: p.stat().st_mtime_ns for p in forest_map.rglob("*.pt")}
    assert main(["train", str(forest_map), "--epochs", "1", "--steps-per-epoch", "1"]) != 0
    err = capsys.readouterr().err
    assert "neural forest of 2 trees" in err and "--stages tree routing leaves" in err
    assert {p: p.stat().st_mtime_ns for p in forest_map.rglob("*.pt")} == before
