"""Routing inputs, networks, training (incl. DDP), checkpoints and query-time routing of the neural tree."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from nr_reloc.camera import Intrinsics
from nr_reloc.frame import Frame
from nr_reloc.features import (context_pattern, normals_from_points, point_pair_features, prepare_image,
                               sample_context)
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.partition import SpacePartitionTree, TreeConfig
from nr_reloc.router import NeuralRouter
from nr_reloc.routing import (MASKED_LOGIT, RoutingNetwork, RoutingNetworkConfig, load_checkpoint, preset,
                              save_checkpoint)
from nr_reloc.training import TrainingConfig, TrainingData, train_tree

ROOT = Path(__file__).resolve().parents[1]
TINY_NET = RoutingNetworkConfig(n_context=24, query_widths=(16, 16), context_widths=(16, 32),
                                classifier_widths=(64, 64), hyper_widths=(32,), min_context_points=4)
TINY_TRAIN = dict(frame_step=1, stride=2, batch_size=128, epochs=4, steps_per_epoch=100, lr_step_epochs=3, lr=3e-3,
                  jitter_gain=0.0, jitter_bias=0.0)


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ---------------------------------------------------------------------- features
def test_point_pair_features_are_invariant_to_rigid_transforms():
    rng = np.random.default_rng(0)
    p1, p2 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    n1 = rng.normal(size=(50, 3))
    n2 = rng.normal(size=(50, 3))
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
    R, t = _random_rotation(rng), rng.normal(size=3)
    f = point_pair_features(p1, n1, p2, n2)
    g = point_pair_features(p1 @ R.T + t, n1 @ R.T, p2 @ R.T + t, n2 @ R.T)
    assert f.shape == (50, 4)
    np.testing.assert_allclose(f, g, atol=1e-5)
    np.testing.assert_allclose(f[:, 0], np.linalg.norm(p2 - p1, axis=1), rtol=1e-6)
    assert np.all((f[:, 1:] >= 0) & (f[:, 1:] <= np.pi))
    # ...but not to a reflection-free change of one point alone.
    assert not np.allclose(point_pair_features(p1, n1, p2 + 0.5, n2), f, atol=1e-3)


def test_normals_of_a_plane_and_invalid_depth():
    intr = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    # Plane n . p = d with n pointing away from the camera: depth z = d / (n . ray).
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    depth = (2.0 / (rays @ n)).astype(np.float32)
    depth[10:20, 10:20] = 0.0
    frame = Frame(np.zeros((48, 64, 3), np.uint8), depth, intr, np.eye(4), "plane", 0.0)
    im = prepare_image(frame, stride=1)
    ok = im.valid
    assert not ok[12:18, 12:18].any() and ok[30:40, 40:60].all()
    np.testing.assert_allclose(im.normals[ok], np.broadcast_to(-n, (ok.sum(), 3)), atol=1e-4)  # faces the camera
    assert np.all(im.normals[~ok] == 0)
    # The same through normals_from_points on rotated points: normals rotate with them.
    R = _random_rotation(np.random.default_rng(1))
    nr, ok2 = normals_from_points(im.points_cam @ R.T, depth > 0)
    dots = np.abs(np.sum(nr[ok2] * (-n @ R.T), axis=1))
    assert np.all(dots > 0.9999)


def test_context_masks_invalid_depth_far_points_and_flags_starved_queries():
    intr = Intrinsics(40.0, 40.0, 39.5, 29.5, 80, 60)
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, 40:] = 3.5  # a step: right half is 1.5 m farther
    depth[0:20, 0:20] = 0.0  # a hole
    color = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    im = prepare_image(Frame(color, depth, intr, np.eye(4), "f", 0.0), stride=1)
    pattern = context_pattern(200, seed=3)
    rc = np.array([[30, 20], [30, 60], [21, 21], [30, 38]])
    args = (im.color[None], im.points_cam[None], im.normals[None], im.valid[None], intr.fx, np.zeros(4, int), rc,
            pattern)
    cs = sample_context(*args, radius=0.5, extent=0.6, min_points=10)
    assert cs.mask.shape == (4, 200) and cs.ppf.shape == (4, 200, 4)
    # Recompute the context pixels: no masked-in point has invalid depth or lies beyond the radius.
    z = im.points_cam[rc[:, 0], rc[:, 1], 2]
    cc = np.rint(rc[:, 1:2] + pattern[None, :, 0] * intr.fx * 0.6 / z[:, None]).astype(int)
    rr = np.rint(rc[:, 0:1] + pattern[None, :, 1] * intr.fx * 0.6 / z[:, None]).astype(int)
    inside = (rr >= 0) & (rr < 60) & (cc >= 0) & (cc < 80)
    assert not np.any(cs.mask & ~inside)
    rr, cc = np.clip(rr, 0, 59), np.clip(cc, 0, 79)
    assert not np.any(cs.mask & (depth[rr, cc] == 0))
    dist = np.linalg.norm(im.points_cam[rr, cc] - im.points_cam[rc[:, 0], rc[:, 1]][:, None], axis=2)
    assert np.all(dist[cs.mask] <= 0.5 + 1e-6)
    assert np.all(cs.ppf[~cs.mask] == 0) and np.all(cs.context_color[~cs.mask] == 0)
    # The query by the step only sees its own side (the far side is 1.5 m away).
    assert np.all(cc[3][cs.mask[3]] < 40)
    assert cs.enough[:2].all()
    # With a tiny radius almost nothing is left: the query is flagged, not silently used.
    starved = sample_context(*args, radius=0.01, extent=0.6, min_points=10)
    assert not starved.enough.any()
    q, c, m = starved.network_inputs()
    assert np.all(c[~m] == 0) and q.shape == (4, 3) and np.all(np.abs(q) <= 0.5)


# ---------------------------------------------------------------------- network
def test_network_masks_empty_children_and_the_hypernetwork_depends_on_the_node():
    torch.manual_seed(0)
    net = RoutingNetwork(TINY_NET, depth=2, branching=8)
    Q = 6
    q, c = torch.rand(Q, 3) - 0.5, torch.rand(Q, 24, 7)
    m = torch.rand(Q, 24) > 0.2
    child_mask = torch.ones(Q, 8, dtype=torch.bool)
    child_mask[:, 5:] = False
    routes = torch.tensor([[0, 1, -1]] * 3 + [[3, 4, -1]] * 3)
    logits = net(q, c, m, routes, child_mask)
    assert logits.shape == (Q, 9)
    assert torch.all(logits[:, 5:8] == MASKED_LOGIT)
    p = torch.softmax(logits, 1)
    assert torch.all(p[:, 5:8] == 0)
    # Identical pixels asked about two different nodes get different answers (node-conditioned norm).
    for param in net.hyper.head.parameters():
        torch.nn.init.normal_(param, std=0.5)
    qq, cc, mm = q[:1].repeat(2, 1), c[:1].repeat(2, 1, 1), m[:1].repeat(2, 1)
    two = net(qq, cc, mm, torch.tensor([[0, 1, -1], [3, 4, -1]]), child_mask[:2])
    assert not torch.allclose(two[0], two[1])
    # The context max-pool ignores masked points whatever their values.
    c2 = c.clone()
    c2[~m] = 100.0
    assert torch.allclose(net.encode(q, c, m), net.encode(q, c2, m))


def test_presets():
    assert preset("paper").n_context == 600 and preset("paper").context_widths == (64, 128, 512)
    assert preset("paper").classifier_widths == (2048, 1024)
    assert preset("cpu").n_context < 600
    with pytest.raises(Exception, match="unknown routing preset"):
        preset("gpu")


# ---------------------------------------------------------------------- training on a synthetic room
@pytest.fixture(scope="module")
def synthetic_map(tmp_path_factory):
    """A 3-level 8-way tree trained on a small synthetic room (module-scoped: trained once)."""
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    # One thread: on a loaded 2-core machine a second intra-op thread mostly spins.
    torch.set_num_threads(1)
    map_seq, query_seq, _ = make_synthetic_scene(seed=0, n_map=16, n_query=4, width=160, height=120)
    frames = list(map_seq)
    pts = np.concatenate([transform_points(f.T_world_cam, prepare_image(f, 2).points_cam[prepare_image(f, 2).valid])
                          for f in frames[::2]])
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8))
    md = MapDirectory(tmp_path_factory.mktemp("map") / "room", create=True)
    tree.save(md)
    cfg = TrainingConfig.from_dict(TINY_TRAIN)
    data = TrainingData.from_frames(frames, tree, cfg.stride, cfg.normal_window)
    results = train_tree(frames, tree, md, TINY_NET, cfg, preset_name="tiny", progress=False, data=data)
    return md, tree, frames, list(query_seq), results


def _teacher_forced_accuracy(router, frames, n=400):
    tree = router.tree
    acc = []
    for i, f in enumerate(frames):
        im = router.prepare(f)
        rc = np.argwhere(im.valid)
        rc = rc[np.random.default_rng(i).choice(len(rc), min(n, len(rc)), replace=False)]
        pw = transform_points(f.T_world_cam, im.points_cam[rc[:, 0], rc[:, 1]].astype(np.float64))
        gt = tree.labels(pw)
        per = []
        for d in range(tree.levels - 1):
            ok = (gt[:, d] >= 0) & (gt[:, d + 1] >= 0)
            p = router.node_probabilities(im, rc[ok], d, gt[ok, d])
            per.append(np.mean(p.argmax(1) == tree.slot[gt[ok, d + 1]]))
        acc.append(per)
    return np.mean(acc, axis=0)


def test_tiny_tree_learns_the_synthetic_room(synthetic_map):
    md, tree, frames, _, results = synthetic_map
    assert len(results) == tree.levels - 1
    router = NeuralRouter.load(md.path)
    acc = _teacher_forced_accuracy(router, frames[::4])
    print("teacher-forced accuracy per level", acc)
    # Chance is 1/8 per level; the tree must have learned where colours and shapes are.
    assert np.all(acc > 0.45), acc
    # Multi-leaf routing finds the true leaf for most pixels of a training view.
    f = frames[5]
    out = router.route(f, n_queries=300, top_k=4, rng=np.random.default_rng(0))
    gt = tree.labels(transform_points(f.T_world_cam, out.points_cam.astype(np.float64)))[:, -1]
    has = gt >= 0
    top4 = np.mean((out.leaf_ids[has] == gt[has, None]).any(1))
    print("top-4 leaf accuracy", top4, "inliers", out.inlier_mask.mean())
    assert top4 > 0.5
    assert out.inlier_mask.mean() > 0.8


def test_tiny_tree_routes_views_it_was_not_trained_on(synthetic_map):
    """Learning, not memorising: on the query trajectory of the changed room (views not among the
    training frames), the static pixels' true leaf is among the top 4 for most of them (chance:
    about 4 of the tree's leaves) and they are kept as inliers."""
    md, tree, _, queries, _ = synthetic_map
    router = NeuralRouter.load(md.path)
    hits = []
    for i, q in enumerate(queries):
        out = router.route(q, n_queries=300, top_k=4, rng=np.random.default_rng(i))
        gt = tree.labels(transform_points(q.T_world_cam, out.points_cam.astype(np.float64)))[:, -1]
        static = ~q.changed_mask[out.pixels[:, 1], out.pixels[:, 0]]
        has = (gt >= 0) & static
        hits.append(np.mean((out.leaf_ids[has] == gt[has, None]).any(1)))
        assert out.inlier_mask[static].mean() > 0.8
    print("top-4 leaf accuracy on held-out views", hits)
    assert len(tree.leaves) >= 32 and min(hits) > 0.45 and np.mean(hits) > 0.55, hits


def test_outlier_class_rejects_the_wrong_node(synthetic_map):
    md, tree, frames, _, _ = synthetic_map
    router = NeuralRouter.load(md.path)
    f = frames[9]
    im = router.prepare(f)
    rc = np.argwhere(im.valid)[::7][:300]
    gt = tree.labels(transform_points(f.T_world_cam, im.points_cam[rc[:, 0], rc[:, 1]].astype(np.float64)))
    nodes1 = tree.nodes_at_depth(1)
    wrong = nodes1[(np.searchsorted(nodes1, gt[:, 1]) + 1) % len(nodes1)]
    p_true = router.node_probabilities(im, rc, 1, gt[:, 1])
    p_wrong = router.node_probabilities(im, rc, 1, wrong)
    m = tree.branching
    assert np.mean(p_wrong.argmax(1) == m) > 0.6  # asked about another node: "not mine"
    assert np.mean(p_true.argmax(1) == m) < 0.1


def test_route_output_follows_the_interface(synthetic_map):
    md, tree, _, queries, _ = synthetic_map
    router = NeuralRouter.load(md.path)
    f = queries[0]
    out = router.route(f, n_queries=200, top_k=3, rng=np.random.default_rng(1))
    Q = len(out.pixels)
    assert Q == 200
    assert out.pixels.shape == (Q, 2) and np.issubdtype(out.pixels.dtype, np.integer)
    assert out.points_cam.shape == (Q, 3) and out.points_cam.dtype == np.float32
    assert out.colors.shape == (Q, 3) and out.colors.dtype == np.uint8
    assert out.leaf_ids.shape == (Q, 3) and out.leaf_ids.dtype == np.int64
    assert out.leaf_probs.shape == (Q, 3) and out.leaf_probs.dtype == np.float32
    assert out.inlier_mask.shape == (Q,) and out.inlier_mask.dtype == bool
    assert {"prepare", "level_1", "level_2", "total"} <= set(out.timings_ms)
    u, v = out.pixels[:, 0], out.pixels[:, 1]
    assert np.all(f.depth[v, u] > 0)
    np.testing.assert_allclose(out.points_cam[:, 2], f.depth[v, u], rtol=1e-6)
    assert np.array_equal(out.colors, f.color[v, u])
    leaves = set(tree.leaves.tolist())
    ids = out.leaf_ids[out.leaf_ids >= 0]
    assert set(ids.tolist()) <= leaves
    # Probabilities are sorted, in (0, 1], and -1 exactly where 0; outlier pixels have no route.
    assert np.all(np.diff(out.leaf_probs, axis=1) <= 1e-7)
    assert np.array_equal(out.leaf_ids >= 0, out.leaf_probs > 0)
    assert np.array_equal(out.inlier_mask, (out.leaf_ids >= 0).any(1))
    # A seeded rng repeats itself.
    again = router.route(f, n_queries=200, top_k=3, rng=np.random.default_rng(1))
    assert np.array_equal(again.leaf_ids, out.leaf_ids)


def test_a_pixel_is_dropped_when_the_outlier_class_wins(synthetic_map):
    md, tree, frames, _, _ = synthetic_map
    router = NeuralRouter.load(md.path)
    with torch.no_grad():
        router.networks[1].out.bias[-1] += 1e4  # the outlier class wins at level 2 for every node
    out = router.route(frames[0], n_queries=100, top_k=4)
    assert not out.inlier_mask.any()
    assert np.all(out.leaf_ids == -1) and np.all(out.leaf_probs == 0)


# ---------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_and_errors(synthetic_map, tmp_path):
    md, tree, frames, _, _ = synthetic_map
    path = md.section_dir("routing") / "level_1.pt"
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == 1 and raw["complete"] and raw["depth"] == 1
    ck = load_checkpoint(path)
    net = RoutingNetwork(RoutingNetworkConfig.from_dict(ck["network_config"]), 1, tree.branching)
    net.load_state_dict(ck["model"])
    router = NeuralRouter.load(md.path)
    for (k, a), b in zip(router.networks[1].state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    # Save + reload gives identical routing.
    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, {k: v for k, v in raw.items() if k not in ("format_version", "kind")})
    assert torch.equal(load_checkpoint(copy)["model"]["out.weight"], ck["model"]["out.weight"])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(MapError, match="corrupt"):
        load_checkpoint(bad)
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    with pytest.raises(MapError, match="corrupt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(MapError, match="not an nr_reloc routing checkpoint"):
        load_checkpoint(other)
    old = tmp_path / "old.pt"
    torch.save(dict(raw, format_version=99), old)
    with pytest.raises(MapError, match="format_version 99"):
        load_checkpoint(old)
    with pytest.raises(MapError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_resume_continues_a_partial_level(tmp_path):
    from nr_reloc.datasets.synthetic import make_synthetic_scene

    map_seq, _, _ = make_synthetic_scene(seed=1, n_map=6, n_query=1, width=96, height=72)
    frames = list(map_seq)
    pts = np.concatenate([transform_points(f.T_world_cam, prepare_image(f, 2).points_cam[prepare_image(f, 2).valid])
                          for f in frames])
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=2, branching=8))
    cfg = dict(TINY_TRAIN, epochs=2, steps_per_epoch=5)
    data = TrainingData.from_frames(frames, tree, 2)
    straight = MapDirectory(tmp_path / "a", create=True)
    train_tree(frames, tree, straight, TINY_NET, TrainingConfig.from_dict(cfg), progress=False, data=data)
    resumed = MapDirectory(tmp_path / "b", create=True)
    train_tree(frames, tree, resumed, TINY_NET, TrainingConfig.from_dict(dict(cfg, epochs=1)), progress=False, data=data)
    assert load_checkpoint(resumed.section_dir("routing") / "level_0.pt")["epoch"] == 0
    res = train_tree(frames, tree, resumed, TINY_NET, TrainingConfig.from_dict(cfg), progress=False, data=data,
                     resume=True, change_schedule=True)
    a = load_checkpoint(straight.section_dir("routing") / "level_0.pt")
    b = load_checkpoint(resumed.section_dir("routing") / "level_0.pt")
    assert b["epoch"] == 1 and b["complete"]
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k])
    # Resuming a finished map trains nothing.
    again = train_tree(frames, tree, resumed, TINY_NET, TrainingConfig.from_dict(cfg), progress=False, data=data,
                       resume=True)
    assert all(r.skipped for r in again) and not res[0].skipped


# ---------------------------------------------------------------------- distributed
DDP_SCRIPT = textwrap.dedent("""
    import gc, os, sys
    import numpy as np, torch
    # Only explicit collections: what is left uncollected at the end does not depend on when the
    # collector happened to run.
    gc.disable()
    sys.path.insert(0, {root!r})
    from nr_reloc.datasets.synthetic import make_synthetic_scene
    from nr_reloc.features import prepare_image
    from nr_reloc.geometry import transform_points
    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.partition import SpacePartitionTree, TreeConfig
    from nr_reloc.routing import RoutingNetworkConfig
    from nr_reloc.training import loop  # the loop looks these names up in its own module
    from nr_reloc.training import TrainingConfig, train_tree
    # Run by torchrun (two ranks, a 64-sample batch: 32 per rank), or alone with one 32-sample
    # batch: the data rank 0 gets under torchrun (same seeds, same initial weights), trained alone.
    alone = sys.argv[1] == "alone"
    rank = os.environ.get("RANK", "0")
    tag = "alone" if alone else "rank" + rank
    torch.set_num_threads(1)
    frames = list(make_synthetic_scene(seed=2, n_map=6, n_query=1, width=96, height=72)[0])
    pts = np.concatenate([transform_points(f.T_world_cam, prepare_image(f, 2).points_cam[prepare_image(f, 2).valid])
                          for f in frames])
    tree = SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8))
    md = MapDirectory(sys.argv[2], create=alone or rank == "0")
    net = RoutingNetworkConfig(n_context=16, query_widths=(8,), context_widths=(8, 16), classifier_widths=(32,),
                               hyper_widths=(16,), min_context_points=2)
    seen = {{}}
    orig = loop.sample_batch
    def spy(*a, **k):
        b = orig(*a, **k)
        seen.setdefault("n", b.query.shape[0])
        return b
    loop.sample_batch = spy
    nets = []
    class Recorded(loop.RoutingNetwork):  # keeps every level's network to read its final weights
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            nets.append(self)
    loop.RoutingNetwork = Recorded
    train_tree(frames, tree, md, net, TrainingConfig(frame_step=1, stride=2, batch_size=32 if alone else 64, epochs=1,
               steps_per_epoch=6), progress=False)
    # DistributedDataParallel wrappers sit in reference cycles and hold the process group; one still
    # alive at interpreter shutdown can abort the process while gloo is torn down.
    from torch.nn.parallel import DistributedDataParallel
    ddp_alive = sum(isinstance(o, DistributedDataParallel) for o in gc.get_objects())
    torch.save([{{k: v.detach().cpu() for k, v in n.state_dict().items()}} for n in nets],
               os.path.join({out_dir!r}, tag + "_weights.pt"))
    # One file per rank: both ranks share torchrun's stdout, where lines can interleave.
    with open(os.path.join({out_dir!r}, tag + ".txt"), "w") as f:
        f.write(" ".join(["RANK", rank, "WORLD", os.environ.get("WORLD_SIZE", "1"), "BATCH", str(seen["n"]),
                          "DDP_ALIVE", str(ddp_alive)]))
""")


def test_ddp_training_keeps_the_ranks_in_sync(tmp_path):
    """Under torchrun the two ranks draw different samples yet end with the same weights (DDP averages
    their gradients), and those weights differ from rank 0's samples trained alone: without the DDP wrap
    each rank would train alone on its shard."""
    script = tmp_path / "ddp_train.py"
    map_dir = tmp_path / "ddp_map"
    MapDirectory(map_dir, create=True)
    script.write_text(DDP_SCRIPT.format(root=str(ROOT), out_dir=str(tmp_path)))
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script), "ddp",
           str(map_dir)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=env, cwd=tmp_path)
        alone_env = {k: v for k, v in env.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
        solo = subprocess.run([sys.executable, str(script), "alone", str(tmp_path / "alone_map")], capture_output=True,
                              text=True, timeout=150, env=alone_env, cwd=tmp_path)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"training did not finish in 150 s: {e.stdout} {e.stderr}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert solo.returncode == 0, solo.stdout + solo.stderr
    lines = [p.read_text().split() for p in sorted(tmp_path.glob("rank*.txt"))]
    assert sorted(l[1] for l in lines) == ["0", "1"] and all(l[3] == "2" for l in lines)
    assert all(l[5] == "32" for l in lines)  # the 64-sample batch is split between the two ranks
    assert all(l[7] == "0" for l in lines), lines  # no DDP wrapper outlives the training's process group
    assert (tmp_path / "alone.txt").read_text().split()[5] == "32"
    md = MapDirectory(map_dir)
    assert md.section("routing")["levels"] == ["level_0.pt", "level_1.pt"]
    for name in md.section("routing")["levels"]:
        assert load_checkpoint(md.section_dir("routing") / name)["complete"]

    w0, w1, alone = (torch.load(tmp_path / f"{t}_weights.pt", weights_only=True) for t in ("rank0", "rank1", "alone"))
    assert len(w0) == len(w1) == len(alone) == 2  # one network per routing level
    for level, (a, b, s) in enumerate(zip(w0, w1, alone)):
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-6, atol=1e-7, msg=f"level {level} {k}: ranks differ")
        ck = load_checkpoint(md.section_dir("routing") / f"level_{level}.pt")["model"]
        for k in a:
            assert torch.equal(ck[k], a[k]), f"level {level} {k}: checkpoint is not rank 0's network"
        # Trained together they moved away from what rank 0's shard alone gives.
        diff = max(float((a[k] - s[k]).abs().max()) for k in a if a[k].is_floating_point())
        assert diff > 1e-4, f"level {level}: DDP weights equal rank 0 trained alone (max diff {diff})"


# ---------------------------------------------------------------------- command line
def test_cli_train_builds_the_tree_and_checkpoints(tmp_path, capsys):
    from nr_reloc.cli import main

    map_dir = tmp_path / "map"
    rc = main(["train", str(map_dir), "--sequence", "synthetic:seed=0,path=map,n=6,size=96x72", "--levels", "2",
               "--branching", "8", "--epochs", "1", "--steps-per-epoch", "3", "--device", "cpu"])
    assert rc == 0
    md = MapDirectory(map_dir)
    assert md.section("tree")["config"]["levels"] == 2
    assert md.section("routing")["levels"] == ["level_0.pt"] and md.section("routing")["preset"] == "cpu"
    router = NeuralRouter.load(map_dir)
    assert router.tree.levels == 2
    assert "trained 1 levels" in capsys.readouterr().out
    # --resume on the finished map trains nothing more.
    assert main(["train", str(map_dir), "--sequence", "synthetic:seed=0,path=map,n=6,size=96x72", "--resume",
                 "--epochs", "1", "--steps-per-epoch", "3"]) == 0
    assert "already trained" in capsys.readouterr().out


def test_cli_train_without_mapping_frames_is_one_clear_error(tmp_path, capsys):
    from nr_reloc.cli import main

    assert main(["train", str(tmp_path / "new_map")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sequence" in err[0]
