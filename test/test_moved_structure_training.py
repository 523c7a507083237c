"""Moved-structure outlier training: patches of other mapping frames pasted where that structure is not
are outliers at every level; nothing else changes. Also the routing's outlier-probability threshold."""

import numpy as np
import pytest
import torch

from test_occluder_training import small_room_and_tree
from nr_reloc.config import ConfigError
from nr_reloc.datasets.occluders import paste_moved_structure
from nr_reloc.frame import DatasetError
from nr_reloc.mapdir import MapDirectory
from nr_reloc.mapping import MapBuildConfig
from nr_reloc.pipeline import RelocalizerConfig
from nr_reloc.router import NeuralRouter
from nr_reloc.routing import RoutingNetworkConfig
from nr_reloc.training import TrainingConfig, TrainingData, train_tree

TINY_NET = RoutingNetworkConfig(n_context=16, query_widths=(8, 8), context_widths=(8, 16),
                                classifier_widths=(32, 32), hyper_widths=(16,), min_context_points=4)
STRIDE = 2
SEED = 321
COV = (0.1, 0.3)


@pytest.fixture(scope="module")
def room():
    frames, tree = small_room_and_tree()
    clean = TrainingData.from_frames(frames, tree, STRIDE)
    moved = TrainingData.from_frames(frames, tree, STRIDE, occluder_coverage=COV, moved_copies=1, moved_seed=SEED)
    return frames, tree, clean, moved


def test_pasted_structure_comes_from_another_frame_and_sits_where_it_is_not(room):
    frames, _, _, _ = room
    f = frames[0]
    m = paste_moved_structure(f, frames, np.random.default_rng(SEED), COV, min_shift_m=0.5)
    mask, valid = m.changed_mask, f.depth > 0
    assert COV[0] <= (mask & valid).sum() / valid.sum() <= COV[1]
    # Outside the patch nothing changed; inside, the depth is never the frame's own surface.
    np.testing.assert_array_equal(m.color[~mask], f.color[~mask])
    np.testing.assert_array_equal(m.depth[~mask], f.depth[~mask])
    assert np.all(m.depth[mask] > 0)
    assert np.all((f.depth[mask] <= 0) | (np.abs(m.depth[mask] - f.depth[mask]) > 0.1))
    # The pasted colours are those of one other frame (a patch cut from it), not of this one.
    pasted = {tuple(c) for c in m.color[mask][:: max(1, mask.sum() // 200)]}
    others = [{tuple(c) for c in g.color.reshape(-1, 3)} for g in frames[1:]]
    assert any(pasted <= o for o in others)
    # Deterministic in the seed; no other frame to cut from is an error.
    m2 = paste_moved_structure(f, frames, np.random.default_rng(SEED), COV, min_shift_m=0.5)
    np.testing.assert_array_equal(m2.changed_mask, mask)
    with pytest.raises(DatasetError, match="no other frame"):
        paste_moved_structure(f, [f], SEED, COV)


def test_moved_structure_data_labels_exactly_the_pasted_pixels(room):
    frames, tree, clean, moved = room
    assert moved.n_frames == 2 * len(frames)
    np.testing.assert_array_equal(moved.labels[0::2], clean.labels)
    assert not moved.occluder[0::2].any()
    off = STRIDE // 2
    for k, f in enumerate(frames):
        pasted = paste_moved_structure(f, frames, np.random.default_rng(SEED + k), COV, 0.5).changed_mask[off::STRIDE, off::STRIDE]
        got = moved.occluder[2 * k + 1]
        np.testing.assert_array_equal(got, pasted & moved.valid[2 * k + 1])
        assert got.sum() > 0
        # Outlier at every level (no node at any depth) ...
        assert np.all(moved.labels[2 * k + 1][got] == -1)
        # ... and every other pixel keeps the label of its world point.
        both = ~pasted & moved.valid[2 * k + 1] & clean.valid[k]
        np.testing.assert_array_equal(moved.labels[2 * k + 1][both], clean.labels[k][both])
    assert not np.isin(moved.occluder_pixels(), moved.eligible(0)).any()


def test_occluded_copies_come_before_moved_ones(room):
    frames, tree, _, moved = room
    both = TrainingData.from_frames(frames, tree, STRIDE, occluder_copies=1, occluder_coverage=COV,
                                    occluder_seed=SEED, moved_copies=1, moved_seed=SEED)
    assert both.n_frames == 3 * len(frames)
    np.testing.assert_array_equal(both.occluder[2::3], moved.occluder[1::2])
    assert both.occluder[1::3].any() and not both.occluder[0::3].any()


def test_moved_options_are_checked_at_config_load():
    with pytest.raises(ConfigError, match="outlier_labels"):
        TrainingConfig(moved_copies=1, outlier_labels=False)
    with pytest.raises(ConfigError, match="moved_copies"):
        MapBuildConfig.from_dict({"training": {"moved_copies": -1}})
    with pytest.raises(ConfigError, match="moved_seed"):
        MapBuildConfig.from_dict({"training": {"moved_seed": "x"}})
    with pytest.raises(ConfigError, match="moved_min_shift_m"):
        TrainingConfig(moved_min_shift_m=0.0)
    assert TrainingConfig().moved_copies == 0  # off by default, as in the paper
    with pytest.raises(ConfigError, match="outlier_threshold"):
        RelocalizerConfig.from_dict({"routing": {"outlier_threshold": 0.0}})
    assert RelocalizerConfig().routing.outlier_threshold is None


def test_training_with_moved_copies_and_the_outlier_threshold(room, tmp_path):
    frames, tree, _, _ = room
    torch.set_num_threads(1)
    md = MapDirectory(tmp_path / "m", create=True)
    tree.save(md)
    cfg = TrainingConfig(frame_step=1, stride=STRIDE, batch_size=32, epochs=1, steps_per_epoch=3, moved_copies=1,
                         moved_seed=SEED)
    train_tree(frames, tree, md, TINY_NET, cfg, preset_name="tiny", progress=False)
    assert md.section("routing")["moved_copies"] == 1
    f = frames[1]
    route = {t: NeuralRouter.load(md, outlier_threshold=t).route(f, 256, 4, rng=np.random.default_rng(0))
             for t in (None, 1.0, 1e-6)}
    # Threshold 1: the outlier class never ends a route; a tiny one ends every route.
    assert route[1.0].inlier_mask.sum() >= route[None].inlier_mask.sum()
    assert not route[1e-6].inlier_mask.any()
    # With the root's outlier probability set to 0.9 for every other pixel: the argmax rule and any
    # threshold up to 0.9 make those pixels outliers; a threshold above 0.9 (1 among them) keeps them,
    # routed as without the outlier class; the other pixels are routed alike by all.
    from nr_reloc.router import sample_queries

    def routed(t, patched=True):
        router = NeuralRouter.load(md, outlier_threshold=t)
        real = router._node_probs

        def outlier_at_root(d, emb, qi, nodes):
            p = real(d, emb, qi, nodes)
            if d == 0:
                m = p.shape[1] - 1
                odd = qi % 2 == 1
                p[odd, :m] *= 0.1 / p[odd, :m].sum(dim=1, keepdim=True)
                p[odd, m] = 0.9
            return p

        if patched:
            router._node_probs = outlier_at_root
        im = router.prepare(f)
        ids, _, kept = router.route_pixels(im, sample_queries(im, 256, np.random.default_rng(0)), 4)
        return ids, kept

    odd = np.arange(256) % 2 == 1
    free_ids, free_kept = routed(1.0, patched=False)
    assert free_kept[odd].sum() > 100
    for t in (None, 0.5, 0.85, 0.95, 1.0):
        ids, kept = routed(t)
        own_ids, own_kept = routed(t, patched=False)
        np.testing.assert_array_equal(kept[~odd], own_kept[~odd])
        if t is None or t < 0.9:
            assert not kept[odd].any(), t
        else:
            np.testing.assert_array_equal(kept[odd], free_kept[odd])
            np.testing.assert_array_equal(ids[odd], free_ids[odd])
    with pytest.raises(ValueError, match="outlier_threshold"):
        NeuralRouter.load(md, outlier_threshold=1.5)
