"""Occluder-augmented outlier training: pasted occluder pixels are outliers at every level, nothing else changes."""

import numpy as np
import pytest
import torch

from nr_reloc.config import ConfigError
from nr_reloc.datasets.occluders import paste_occluders
from nr_reloc.datasets.synthetic import make_synthetic_scene
from nr_reloc.features import prepare_image
from nr_reloc.geometry import transform_points
from nr_reloc.mapdir import MapDirectory
from nr_reloc.partition import SpacePartitionTree, TreeConfig
from nr_reloc.routing import LevelSpec, RoutingNetworkConfig
from nr_reloc.training import TrainingConfig, TrainingData, sample_batch, train_tree

TINY_NET = RoutingNetworkConfig(n_context=16, query_widths=(8, 8), context_widths=(8, 16),
                                classifier_widths=(32, 32), hyper_widths=(16,), min_context_points=4)
STRIDE = 2
SEED = 123


def small_room_and_tree():
    """(6 mapping frames of the synthetic room at 160x120, a 3-level 8-way tree over their points)."""
    map_seq, _, _ = make_synthetic_scene(seed=0, n_map=6, n_query=1, width=160, height=120)
    frames = list(map_seq)
    pts = np.concatenate([transform_points(f.T_world_cam, prepare_image(f, STRIDE).points_cam[prepare_image(f, STRIDE).valid])
                          for f in frames])
    return frames, SpacePartitionTree.build(pts, TreeConfig(levels=3, branching=8))


@pytest.fixture(scope="module")
def room():
    frames, tree = small_room_and_tree()
    clean = TrainingData.from_frames(frames, tree, STRIDE)
    occ = TrainingData.from_frames(frames, tree, STRIDE, occluder_copies=1, occluder_coverage=(0.15, 0.3),
                                   occluder_seed=SEED)
    return frames, tree, clean, occ


def test_occluder_augmented_data_labels_exactly_the_pasted_pixels(room):
    frames, tree, clean, occ = room
    assert clean.occluder is None and len(clean.occluder_pixels()) == 0
    assert occ.n_frames == 2 * len(frames)
    # The clean frames come first in each pair and are untouched.
    np.testing.assert_array_equal(occ.labels[0::2], clean.labels)
    np.testing.assert_array_equal(occ.valid[0::2], clean.valid)
    assert not occ.occluder[0::2].any()
    off = STRIDE // 2
    for k, f in enumerate(frames):
        pasted_full = paste_occluders(f, np.random.default_rng(SEED + k), (0.15, 0.3)).changed_mask
        pasted = pasted_full[off::STRIDE, off::STRIDE]
        got = occ.occluder[2 * k + 1]
        # Exactly the pasted pixels (where the sub-image has a valid point) are occluder pixels ...
        np.testing.assert_array_equal(got, pasted & occ.valid[2 * k + 1])
        assert 0.1 < got.sum() / occ.valid[2 * k + 1].sum() < 0.4
        # ... with no node at any depth (outlier at every level) ...
        assert np.all(occ.labels[2 * k + 1][got] == -1)
        # ... and every other pixel keeps the label of its world point.
        both = ~pasted & occ.valid[2 * k + 1] & clean.valid[k]
        assert both.sum() > 0.5 * (~pasted & clean.valid[k]).sum()
        np.testing.assert_array_equal(occ.labels[2 * k + 1][both], clean.labels[k][both])
    # Occluder pixels are never drawn as inlier samples.
    assert not np.isin(occ.occluder_pixels(), occ.eligible(0)).any()


@pytest.mark.parametrize("depth", [0, 1])
def test_occluder_samples_get_the_outlier_label_at_every_level(room, depth):
    _, tree, clean, occ = room
    cfg = TrainingConfig(outlier_fraction=0.0, occluder_copies=1, occluder_sample_fraction=0.25,
                         jitter_gain=0.0, jitter_bias=0.0)
    spec = LevelSpec.for_level(tree, depth, TINY_NET)
    ra, cm = tree.routes(np.arange(tree.n_nodes)), tree.child_mask()
    n = 64
    b = sample_batch(occ, tree, spec, occ.eligible(depth), ra, cm, TINY_NET, cfg, n, np.random.default_rng(0),
                     occluder_flat=occ.occluder_pixels())
    n_occ = round(n * 0.25)
    expected = np.r_[np.zeros(n - n_occ, bool), np.ones(n_occ, bool)]
    np.testing.assert_array_equal(b.is_outlier.numpy(), expected)
    np.testing.assert_array_equal(b.target.numpy() == tree.branching, expected)
    # The occluder samples are asked about real nodes of the level.
    level_routes = {tuple(r) for r in ra[tree.nodes_at_depth(depth)]}
    assert all(tuple(r) in level_routes for r in b.routes.numpy()[expected])
    # Without occluder pixels the same config gives inlier samples only at this outlier_fraction.
    b0 = sample_batch(clean, tree, spec, clean.eligible(depth), ra, cm, TINY_NET, cfg, n, np.random.default_rng(0),
                      occluder_flat=clean.occluder_pixels())
    assert not b0.is_outlier.any() and np.all(b0.target.numpy() < tree.branching)


def spy_on_batches(monkeypatch) -> list[dict]:
    """Record, for every batch the training loop draws, the frames of its training data, the occluder
    pixels it was offered and how many of its samples are outliers (the loop's own ``sample_batch``)."""
    import nr_reloc.training.loop as loop

    seen = []
    real = loop.sample_batch

    def recording(data, *args, occluder_flat=None, **kwargs):
        b = real(data, *args, occluder_flat=occluder_flat, **kwargs)
        seen.append({"n_frames": data.n_frames, "occluder_pixels": 0 if occluder_flat is None else len(occluder_flat),
                     "outlier_samples": int(b.is_outlier.sum()), "samples": len(b.is_outlier)})
        return b

    monkeypatch.setattr(loop, "sample_batch", recording)
    return seen


def test_training_with_occluder_copies_runs_from_the_config(room, tmp_path, monkeypatch):
    frames, tree, _, occ = room
    torch.set_num_threads(1)
    md = MapDirectory(tmp_path / "m", create=True)
    tree.save(md)
    cfg = TrainingConfig(frame_step=2, stride=STRIDE, batch_size=32, epochs=1, steps_per_epoch=3,
                         occluder_copies=1, occluder_seed=SEED, outlier_fraction=0.0, occluder_sample_fraction=0.25)
    seen = spy_on_batches(monkeypatch)
    train_tree(frames, tree, md, TINY_NET, cfg, preset_name="tiny", progress=False)
    assert md.section("routing")["occluder_copies"] == 1
    # The networks were trained on the occluded copies: each used frame and its copy, the pasted
    # pixels offered to every batch, and a quarter of each batch drawn from them as outliers.
    used = len(frames[::2])
    assert len(seen) == 3 * (tree.levels - 1)
    for s in seen:
        assert s["n_frames"] == 2 * used and s["occluder_pixels"] > 0
        assert s["outlier_samples"] == round(0.25 * s["samples"])


def test_occluder_options_are_checked():
    with pytest.raises(ConfigError, match="outlier_labels"):
        TrainingConfig(occluder_copies=1, outlier_labels=False)
    with pytest.raises(ConfigError, match="occluder_coverage"):
        TrainingConfig(occluder_coverage=(0.5, 0.2))
    with pytest.raises(ConfigError, match="occluder_copies"):
        TrainingConfig(occluder_copies=-1)
