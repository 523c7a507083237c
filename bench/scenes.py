"""The scenes the confidence benches relocalize in, each with its map (built once, cached under
bench/work/) and its query sets.

A scene is one map of one room seen by one sensor; the covariance calibration is fitted
leave-one-room-out over them (bench_confidence.py: a scene's figures rest on no constant fitted on its
room, not even through another map of it), so a scene's figures never rest on constants fitted on it.

- ``7scenes``: 7-Scenes redkitchen, map 0-599, queries 600-999, clean and with pasted occluders;
- ``7scenes_reversed``: the same room split the other way (map 400-999, every 4th of 0-399 as queries,
  clean): a split nothing was fitted on, to see whether the calibration holds on it;
- ``study_room_1`` / ``study_room_2``: the two fragments of ../shared/data/study_room (another room,
  another sensor), map frames 0-34, queries 35-49 of each (the split its README names);
- ``synthetic{1,2}_kinect``: the synthetic room, seeds 1 and 2, seen by the Kinect-like sensor
  (depth noise, quantisation, lens distortion, time offsets, noisy reference poses), map 80 frames,
  40 queries of the changed room;
- ``demo_changed_room``: the demo's map (seed 0, exact frames) and 80 queries of its changed room.

Usage: scripts/env.sh python bench/scenes.py [--only NAME ...]  builds (or checks) the maps.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.harness import (CONFIG, SEVEN, SEVEN_SCENES_REVERSED_SPLIT, STUDY, WORK, OccludedSequence,  # noqa: E402
                           seed_torch, seven_scenes_available, seven_scenes_frames, seven_scenes_map,
                           seven_scenes_map_frames, seven_scenes_queries, study_room_sequence, synthetic_sequence)

STAGES_BEFORE_CONSISTENCY = ("scene", "tree", "routing", "leaves")


@dataclass
class Scene:
    """One room and sensor: ``map_dir()`` builds (or reuses) its map; ``queries()`` -> {set name: FrameSequence}.

    ``mapping`` reopens the mapping frames (the consistency stage needs them), ``config`` the map preset;
    ``room`` names the room (default: the scene's name): scenes of one room are left out together.
    """

    name: str
    mapping: Callable[[], object]
    queries: Callable[[], dict]
    config: Path
    available: Callable[[], str | None] = lambda: None
    build_dir: Path = field(default=None)  # type: ignore[assignment]
    room: str = ""

    def __post_init__(self) -> None:
        self.room = self.room or self.name

    def map_dir(self) -> Path:
        from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
        from nr_reloc.mapcache import cached_map, map_build_key, map_settings
        from nr_reloc.mapping import MapBuildConfig, build_map

        seed_torch(1)
        if self.name == "7scenes":  # the map bench_relocalization builds and every 7-Scenes figure uses
            return seven_scenes_map(SEVEN)
        cfg = MapBuildConfig.from_yaml(self.config)
        frames = self.mapping()
        d = WORK / "scenes" / self.name
        d.parent.mkdir(parents=True, exist_ok=True)
        # Without the consistency stage, which the confidence bench runs on the code of the day: the
        # routing networks need not be trained again when only refinement changed.
        key = map_build_key({"scene": self.name, "source": getattr(frames, "open_options", None), "n": len(frames),
                             "config": map_settings(cfg, consistency=False)}, code=CODE)
        cached_map(d, key, lambda path: build_map(frames, path, cfg, stages=STAGES_BEFORE_CONSISTENCY, progress=False))
        return d


def _study_available() -> str | None:
    return None if STUDY.is_dir() else f"study room data not found at {STUDY}"


def _seven_queries(query_step: int = 4, occluder_sets: int = 3) -> dict:
    sets = {"7scenes_clean": seven_scenes_queries(SEVEN, query_step)}
    for k in range(occluder_sets):
        sets[f"7scenes_occluded_set{k}"] = OccludedSequence(seven_scenes_queries(SEVEN, query_step), seed_offset=k)
    return sets


def scenes(query_step: int = 4, occluder_sets: int = 3, demo_queries: int = 80) -> list[Scene]:
    """Every bench scene, in report order."""
    out = [Scene("7scenes", lambda: seven_scenes_map_frames(SEVEN), lambda: _seven_queries(query_step, occluder_sets),
                 CONFIG / "map_cpu.yaml", lambda: seven_scenes_available(SEVEN))]
    out.append(Scene("7scenes_reversed", lambda: seven_scenes_frames(SEVEN_SCENES_REVERSED_SPLIT.map_frames),
                     lambda: {"7scenes_reversed_clean": seven_scenes_frames(SEVEN_SCENES_REVERSED_SPLIT.queries(query_step))},
                     CONFIG / "map_cpu.yaml", lambda: seven_scenes_available(SEVEN), room="7scenes"))
    for frag in (1, 2):
        out.append(Scene(f"study_room_{frag}", lambda f=frag: study_room_sequence(f, "map"),
                         lambda f=frag: {f"study_room_{f}": study_room_sequence(f, "query")}, CONFIG / "map_cpu.yaml",
                         _study_available))
    for seed in (1, 2):
        out.append(Scene(f"synthetic{seed}_kinect", lambda s=seed: synthetic_sequence(s, "map", 80, "kinect"),
                         lambda s=seed: {f"synthetic{s}_kinect_changed_room": synthetic_sequence(s, "query", 40, "kinect")},
                         CONFIG / "map_demo.yaml"))
    out.append(Scene("demo_changed_room", lambda: synthetic_sequence(0, "map", 80),
                     lambda: {"demo_changed_room": synthetic_sequence(0, "query", demo_queries)},
                     CONFIG / "map_demo.yaml"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="scene names (default: all)")
    args = ap.parse_args()
    import time

    for s in scenes():
        if args.only and s.name not in args.only:
            continue
        why = s.available()
        if why:
            print(f"{s.name}: skipped ({why})", flush=True)
            continue
        t = time.perf_counter()
        d = s.map_dir()
        print(f"{s.name}: map {d.relative_to(ROOT)} ready in {time.perf_counter() - t:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
