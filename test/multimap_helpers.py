"""Three small synthetic rooms (seeds 0, 1, 2) for the map-set tests (test_multimap.py, test_mapset_cli.py).

Room 0 is the tiny map the node tests use (bench/tiny_map.py, cached under .pytest_cache and shared
with them); rooms 1 and 2 are cheaper maps of the same settings with a shorter training, enough to
rank, load and reject frames. :func:`good_frames` are the tiny map's mapping frames that its own
single-map Relocalizer solves (cached beside it, as the node tests do). A test module uses the
fixtures by importing them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOM_SEEDS = (0, 1, 2)
UNMAPPED_SEED = 3


def _cache(request, tmp_path_factory, name: str) -> Path:
    provider = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    return Path(provider.mkdir(name)) if provider else tmp_path_factory.mktemp(name)


def _depth_as_16uc1(f):
    """The frame with its depth rounded to millimetres, as the node tests stream it."""
    mm = np.clip(np.round(np.nan_to_num(np.asarray(f.depth, np.float32), nan=0.0, posinf=0.0) * 1000.0), 0, 65535)
    return dataclasses.replace(f, depth=np.divide(mm.astype(np.uint16), np.float32(1000.0), dtype=np.float32))


@pytest.fixture(scope="module")
def room_maps(request, tmp_path_factory) -> dict[int, Path]:
    """Seed -> map directory of rooms 0, 1, 2."""
    from bench.tiny_map import HEIGHT, N_MAP, WIDTH, build_tiny_map, tiny_map_settings

    from nr_reloc.datasets.synthetic import make_synthetic_scene
    from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY, cached_map, map_build_key
    from nr_reloc.mapping import MapBuildConfig, build_map

    maps = {}
    # Room 0: the node tests' tiny map (same cache folder and key, so one build serves both).
    target = _cache(request, tmp_path_factory, "nr_reloc_node_tiny_map") / "map"
    cached_map(target, map_build_key(extra_files=[ROOT / "bench" / "tiny_map.py"]), build_tiny_map)
    maps[0] = target
    cache = _cache(request, tmp_path_factory, "nr_reloc_multimap_rooms")
    for seed in ROOM_SEEDS[1:]:
        settings = tiny_map_settings(seed, epochs=1, steps_per_epoch=60)

        def build(path: Path, seed=seed, settings=settings) -> None:
            import torch

            torch.set_num_threads(2)
            torch.manual_seed(seed)
            frames, _, _ = make_synthetic_scene(seed=seed, n_map=N_MAP, n_query=4, width=WIDTH, height=HEIGHT)
            build_map(frames, path, MapBuildConfig.from_dict(settings), stages=("scene", "tree", "routing", "leaves"),
                      source=frames.spec, progress=False)

        d = cache / f"room{seed}"
        cached_map(d, map_build_key({"seed": seed, "n_map": N_MAP, "settings": settings},
                                    code=MAP_STAGE_CODE_WITHOUT_CONSISTENCY), build)
        maps[seed] = d
    return maps


@pytest.fixture(scope="module")
def good_frames(room_maps) -> list:
    """Mapping frames of room 0 its single-map Relocalizer solves (indices cached as the node tests cache them)."""
    from bench.tiny_map import HEIGHT, N_MAP, WIDTH, relocalizable_frames

    from nr_reloc.datasets.synthetic import make_synthetic_scene

    f = room_maps[0] / "node_test_good_frames.json"
    if not f.exists():
        f.write_text(json.dumps(relocalizable_frames(room_maps[0])))
    good = json.loads(f.read_text())
    if len(good) < 2:
        pytest.fail(f"the tiny map relocalizes only frames {good} of its own mapping trajectory correctly")
    seq, _, _ = make_synthetic_scene(seed=0, n_map=N_MAP, n_query=4, width=WIDTH, height=HEIGHT)
    return [_depth_as_16uc1(seq[i]) for i in good[:2]]
