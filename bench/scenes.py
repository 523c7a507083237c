"""The scenes the confidence benches relocalize in, each with its map (built once, cached under
bench/work/) and its query sets.

A scene is one room seen by one sensor; the covariance calibration is fitted leave-one-scene-out
over them (bench_confidence.py), so a scene's figures never rest on constants fitted on it.

- ``7scenes``: 7-Scenes redkitchen, map 0-599, queries 600-999, clean and with pasted occluders;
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
sys.path.insert(0, str(ROOT / "bench"))

SHARED = ROOT.parent / "shared" / "data"
SEVEN = SHARED / "7scenes_redkitchen_seq01"
STUDY = SHARED / "study_room"
STUDY_INTRINSICS = (570.342205, 570.342205, 320.0, 240.0)
WORK = ROOT / "bench" / "work"
SYNTHETIC_SIZE = "320x240"
STAGES_BEFORE_CONSISTENCY = ("scene", "tree", "routing", "leaves")


@dataclass
class Scene:
    """One room and sensor: ``map_dir()`` builds (or reuses) its map; ``queries()`` -> {set name: FrameSequence}.

    ``mapping`` reopens the mapping frames (the consistency stage needs them), ``config`` the map preset.
    """

    name: str
    mapping: Callable[[], object]
    queries: Callable[[], dict]
    config: Path
    available: Callable[[], str | None] = lambda: None
    build_dir: Path = field(default=None)  # type: ignore[assignment]

    def map_dir(self) -> Path:
        from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
        from nr_reloc.mapcache import cached_map, map_build_key, map_settings
        from nr_reloc.mapping import MapBuildConfig, build_map

        if self.name == "7scenes":  # the map bench_relocalization builds and every 7-Scenes figure uses
            from bench_relocalization import build_maps, seven_scenes_map_frames

            work = WORK / "reloc_7scenes"
            build_maps(work, SEVEN, seven_scenes_map_frames(SEVEN), {"full": {}}, False)
            return work / "map_full"
        import torch

        torch.manual_seed(0)
        torch.set_num_threads(1)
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


def demo_map(work: Path) -> Path:
    """The map of ``nr-reloc demo`` (same spec and config) under ``work/map``, rebuilt when the map code or
    config changed."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapcache import cached_map, map_build_key
    from nr_reloc.mapping import MapBuildConfig, build_map

    spec = f"synthetic:seed=0,path=map,n=80,size={SYNTHETIC_SIZE}"
    cfg = MapBuildConfig.from_yaml(ROOT / "config" / "map_demo.yaml")
    d = work / "map"
    cached_map(d, map_build_key({"spec": spec, "config": cfg}),
               lambda path: build_map(open_sequence(spec), path, cfg, progress=False))
    return d


def _seven_available() -> str | None:
    return None if (SEVEN / "camera-intrinsics.txt").exists() else f"7-Scenes data not found at {SEVEN}"


def _study_available() -> str | None:
    return None if STUDY.is_dir() else f"study room data not found at {STUDY}"


def _seven_queries(query_step: int = 4, occluder_sets: int = 3) -> dict:
    from bench_relocalization import OccludedSequence

    from nr_reloc.datasets import open_sequence

    q_idx = list(range(600, 1000, query_step))
    sets = {"7scenes_clean": open_sequence(str(SEVEN), indices=q_idx)}
    for k in range(occluder_sets):
        sets[f"7scenes_occluded_set{k}"] = OccludedSequence(open_sequence(str(SEVEN), indices=q_idx), seed_offset=k)
    return sets


def _study(fragment: int, part: str):
    from nr_reloc.datasets import open_sequence

    d = STUDY / f"fragment-{fragment}-rgbd-frames"
    sl = "0:35" if part == "map" else "35:50"
    return open_sequence(f"{d}:{sl}", intrinsics=STUDY_INTRINSICS)


def _synthetic(seed: int, path: str, n: int, sensor: str = "kinect"):
    from nr_reloc.datasets import open_sequence

    extra = "" if sensor == "ideal" else f",sensor={sensor}"
    return open_sequence(f"synthetic:seed={seed},path={path},n={n},size={SYNTHETIC_SIZE}{extra}")


def scenes(query_step: int = 4, occluder_sets: int = 3, demo_queries: int = 80) -> list[Scene]:
    """Every bench scene, in report order."""
    from bench_relocalization import seven_scenes_map_frames

    out = [Scene("7scenes", lambda: seven_scenes_map_frames(SEVEN), lambda: _seven_queries(query_step, occluder_sets),
                 ROOT / "config" / "map_cpu.yaml", _seven_available)]
    for frag in (1, 2):
        out.append(Scene(f"study_room_{frag}", lambda f=frag: _study(f, "map"),
                         lambda f=frag: {f"study_room_{f}": _study(f, "query")}, ROOT / "config" / "map_cpu.yaml",
                         _study_available))
    for seed in (1, 2):
        out.append(Scene(f"synthetic{seed}_kinect", lambda s=seed: _synthetic(s, "map", 80),
                         lambda s=seed: {f"synthetic{s}_kinect_changed_room": _synthetic(s, "query", 40)},
                         ROOT / "config" / "map_demo.yaml"))
    out.append(Scene("demo_changed_room", lambda: _synthetic(0, "map", 80, "ideal"),
                     lambda: {"demo_changed_room": _synthetic(0, "query", demo_queries, "ideal")},
                     ROOT / "config" / "map_demo.yaml"))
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
