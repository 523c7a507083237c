"""Build a tiny but real nr_reloc map of a synthetic room with the library's own map builder
(scene fusion, space partition, routing training, leaf modes), for node integration tests and
the node benchmark. Small on purpose: 160x120 frames, a 3-level 8-way tree, a tiny network."""

from __future__ import annotations

from pathlib import Path

SCENE_SEED = 0
N_MAP = 24
WIDTH, HEIGHT = 160, 120


def library_ready() -> str | None:
    """None when every stage the map needs is importable, else why not (for pytest.skip)."""
    missing = []
    for mod in ("nr_reloc.datasets.synthetic", "nr_reloc.scene", "nr_reloc.partition", "nr_reloc.training",
                "nr_reloc.routing", "nr_reloc.router", "nr_reloc.leaves", "nr_reloc.mapping", "nr_reloc.pipeline"):
        try:
            __import__(mod)
        except Exception as e:  # ImportError, or a half-written module
            missing.append(f"{mod} ({type(e).__name__}: {e})")
    return "map-building stages not available yet: " + "; ".join(missing) if missing else None


def tiny_map_settings(seed: int = SCENE_SEED, epochs: int = 3, steps_per_epoch: int = 100) -> dict:
    """The tiny map's settings, as a MapBuildConfig dict (also what `nr-reloc map --config` reads)."""
    return {
        "scene": {"voxel_size_m": 0.03, "sdf_trunc_m": 0.12, "frame_stride": 1, "depth_max_m": 8.0},
        "tree": {"levels": 3, "branching": 8},
        "network": {"n_context": 24, "query_widths": [16, 16], "context_widths": [16, 32],
                    "classifier_widths": [64, 64], "hyper_widths": [32], "min_context_points": 4},
        "training": {"frame_step": 1, "stride": 2, "batch_size": 128, "epochs": epochs,
                     "steps_per_epoch": steps_per_epoch, "lr_step_epochs": 3, "lr": 3e-3, "seed": seed,
                     "device": "cpu"},
    }


def build_tiny_map(map_dir: Path, seed: int = SCENE_SEED, n_map: int = N_MAP, epochs: int = 3,
                   steps_per_epoch: int = 100, log=print) -> dict:
    """Build the map of the synthetic room ``seed`` with nr_reloc.mapping.build_map; returns seconds per stage."""
    import torch

    from nr_reloc.datasets.synthetic import make_synthetic_scene
    from nr_reloc.mapping import MapBuildConfig, build_map

    torch.set_num_threads(2)
    torch.manual_seed(seed)
    map_seq, _, _ = make_synthetic_scene(seed=seed, n_map=n_map, n_query=4, width=WIDTH, height=HEIGHT)
    config = MapBuildConfig.from_dict(tiny_map_settings(seed, epochs, steps_per_epoch))
    report = build_map(map_seq, map_dir, config, source=map_seq.spec, progress=False)
    log(f"tiny map built in {sum(report.seconds.values()):.1f} s: {report.seconds}")
    return report.seconds


def relocalizable_frames(map_dir: Path, candidates=range(1, N_MAP, 2), max_error_m: float = 0.03,
                         max_error_deg: float = 2.0) -> list[int]:
    """Indices of mapping frames the map's Relocalizer (default config) solves within the bounds.

    A tiny map is not an accurate one: tests that check the node's plumbing against ground truth
    stream only frames the library itself gets right (the pipeline is seeded, so a frame's result
    is reproducible). Each frame is checked as the node receives it from stream_frames.py: depth
    rounded to millimetres (16UC1) and decoded as the node decodes it.
    """
    import dataclasses

    import numpy as np

    from nr_reloc.datasets.synthetic import make_synthetic_scene
    from nr_reloc.geometry import rotation_error_deg, translation_error_m
    from nr_reloc.pipeline import Relocalizer, RelocalizerConfig

    cfg = RelocalizerConfig.from_dict({"routing": {"n_queries": 512}})
    reloc = Relocalizer.from_map_dir(map_dir, config=cfg)
    map_seq, _, _ = make_synthetic_scene(seed=SCENE_SEED, n_map=N_MAP, n_query=4, width=WIDTH, height=HEIGHT)
    good = []
    for i in candidates:
        f = map_seq[i]
        mm = np.clip(np.round(np.nan_to_num(np.asarray(f.depth, np.float32), nan=0.0, posinf=0.0) * 1000.0), 0, 65535)
        f = dataclasses.replace(f, depth=np.divide(mm.astype(np.uint16), np.float32(1000.0), dtype=np.float32))
        res = reloc.relocalize(f)
        if (res.success and translation_error_m(res.T_world_cam, f.T_world_cam) < max_error_m
                and rotation_error_deg(res.T_world_cam, f.T_world_cam) < max_error_deg):
            good.append(int(i))
    return good
