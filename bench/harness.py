"""What every bench of this directory shares: where the data is, the standard map / query splits,
map building through the map cache, the query loop, and the provenance of the results.

- Data: ``../shared/data`` beside the repository (``SHARED``), read-only; the 7-Scenes redkitchen
  sequence (``SEVEN``) and the study room fragments (``STUDY``), see that directory's README.
- Splits: :data:`SEVEN_SCENES_SPLIT` (map frames 0-599, queries 600-999, the split of every reported
  7-Scenes figure) and :data:`STUDY_ROOM_SPLIT` (per fragment: map 0-34, queries 35-49, in sequence
  order). Frame indices are on-disk positions in the sequence.
- Map building: :func:`build_variant_maps` builds the scene model once and one tree + routing +
  leaves per variant, each cached under the bench's work folder by a key of the map stages' code and
  settings (:func:`nr_reloc.mapcache.map_build_key`), so a map is reused only while it is still the
  one the code of the day would build; :func:`build_maps` is the 7-Scenes case, :func:`demo_map` the
  map of ``nr-reloc demo``, :func:`load_or_fuse_scene` a scene model alone.
- Query loop: :func:`relocalize_rows` (one row per relocalized frame, made by the caller) and
  :func:`run_eval` (the RIO-10 metrics of :func:`nr_reloc.evaluation.evaluate`, one summary row).
- Provenance: :class:`BenchRun` (from ``bench/common.py``, which ``bench/stale.py`` leaves out of
  a result's code as it changes no figure): the commit, the refusal to write ``bench/results`` from
  a tree that differs from it unless ``--allow-dirty`` is given, and the machine's state, written
  into every results JSON and Markdown file.

Benches import it as ``bench.harness`` (the repository root on ``sys.path``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from bench.common import ALLOW_DIRTY_FLAG, BenchRun, DirtyTreeError  # noqa: F401  (the provenance, re-exported)

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
RESULTS = BENCH / "results"
#: built maps, per-run reports and other intermediate files of the benches (a cache: may be deleted)
WORK = BENCH / "work"
CONFIG = ROOT / "config"

SHARED = ROOT.parent / "shared" / "data"
SEVEN = SHARED / "7scenes_redkitchen_seq01"
STUDY = SHARED / "study_room"
#: the study room sensor's intrinsics (fx, fy, cx, cy) in pixels; the loader's default is 7-Scenes'
STUDY_INTRINSICS = (570.342205, 570.342205, 320.0, 240.0)
#: the image size of the synthetic rooms the benches use (the demo's)
SYNTHETIC_SIZE = "320x240"

#: the 7-Scenes figures' metric row (the keys of an evaluation summary :func:`run_eval` keeps)
KEYS = ("pose_5cm5deg", "dcre_005", "dcre_015", "outlier_05", "na", "score", "median_translation_m", "median_rotation_deg")


@dataclass(frozen=True)
class Split:
    """A map / query split of one sequence in time: ``map_frames`` build the map, ``query_frames`` are
    relocalized in it (frame positions in the sequence, stop exclusive)."""

    name: str
    map_frames: range
    query_frames: range

    def queries(self, step: int = 1) -> list[int]:
        """Every ``step``-th query frame, from the first."""
        return list(self.query_frames[::step])

    @property
    def map_text(self) -> str:
        """The mapping frames as the results write them, e.g. ``0-599``."""
        return f"{self.map_frames.start}-{self.map_frames.stop - 1}"

    @property
    def query_text(self) -> str:
        """The query frames as the results write them, e.g. ``600-999``."""
        return f"{self.query_frames.start}-{self.query_frames.stop - 1}"


SEVEN_SCENES_SPLIT = Split("7scenes", range(0, 600), range(600, 1000))
STUDY_ROOM_SPLIT = Split("study_room", range(0, 35), range(35, 50))
#: the same 7-Scenes sequence split the other way (map on its last 600 frames, queries from its first
#: 400): only to check that the covariance calibration holds on a split it was not fitted on; every
#: accuracy figure of 7-Scenes uses SEVEN_SCENES_SPLIT
SEVEN_SCENES_REVERSED_SPLIT = Split("7scenes_reversed", range(400, 1000), range(0, 400))


def seven_scenes_available(data: Path = SEVEN) -> str | None:
    """None when the 7-Scenes sequence is at ``data``, else why not."""
    return None if (Path(data) / "camera-intrinsics.txt").exists() else f"7-Scenes data not found at {data}"


def require_seven_scenes(data: Path = SEVEN) -> None:
    """Exit with a message when the 7-Scenes sequence is not at ``data``."""
    why = seven_scenes_available(data)
    if why:
        raise SystemExit(why)


def seed_torch(threads: int = 1) -> None:
    """Seed torch and set its threads, as every accuracy bench runs (one thread, as the CLI and the node
    default to: much faster when the cores are shared)."""
    import torch

    torch.manual_seed(0)
    torch.set_num_threads(threads)


def seven_scenes_frames(indices, data: Path = SEVEN):
    """The frames ``indices`` of the 7-Scenes sequence at ``data`` (a FrameSequence)."""
    from nr_reloc.datasets import open_sequence

    return open_sequence(str(data), indices=list(indices))


def seven_scenes_map_sequence(data: Path = SEVEN):
    """The mapping frames of :data:`SEVEN_SCENES_SPLIT` (a FrameSequence)."""
    return seven_scenes_frames(SEVEN_SCENES_SPLIT.map_frames, data)


def seven_scenes_queries(data: Path = SEVEN, step: int = 1):
    """Every ``step``-th query frame of :data:`SEVEN_SCENES_SPLIT` (a FrameSequence)."""
    return seven_scenes_frames(SEVEN_SCENES_SPLIT.queries(step), data)


def read_result(name: str) -> dict:
    """``bench/results/<name>.json`` as written by ``bench/bench_<name>.py``; exits with a message
    naming that bench when it has not been run."""
    src = RESULTS / f"{name}.json"
    if not src.exists():
        raise SystemExit(f"{src} is missing: run bench/bench_{name}.py first")
    return json.loads(src.read_text())


def seven_scenes_map_frames(data: Path = SEVEN):
    """The mapping frames 0-599 of the 7-Scenes sequence at ``data`` (exits with a message when it is
    absent), with torch seeded and on one thread as every accuracy bench runs it."""
    require_seven_scenes(data)
    seed_torch(1)
    return seven_scenes_map_sequence(data)


def study_room_sequence(fragment: int, part: str):
    """The ``map`` or ``query`` frames of study room fragment 1 or 2 (:data:`STUDY_ROOM_SPLIT`)."""
    from nr_reloc.datasets import open_sequence

    r = STUDY_ROOM_SPLIT.map_frames if part == "map" else STUDY_ROOM_SPLIT.query_frames
    return open_sequence(f"{STUDY / f'fragment-{fragment}-rgbd-frames'}:{r.start}:{r.stop}", intrinsics=STUDY_INTRINSICS)


def synthetic_sequence(seed: int, path: str, n: int, sensor: str = "ideal", size: str = SYNTHETIC_SIZE):
    """``n`` frames of the synthetic room ``seed`` along ``path`` (``map`` or ``query``, the changed room),
    seen by ``sensor`` (``ideal``: exact frames)."""
    from nr_reloc.datasets import open_sequence

    extra = "" if sensor == "ideal" else f",sensor={sensor}"
    return open_sequence(f"synthetic:seed={seed},path={path},n={n},size={size}{extra}")


class OccludedSequence:
    """Query frames with pasted occluders; deterministic per frame (seed = on-disk frame index, plus
    ``seed_offset`` x 100003 for further independent occluder sets)."""

    def __init__(self, base, coverage=(0.2, 0.4), seed_offset: int = 0):
        self.base, self.coverage, self.seed_offset = base, coverage, int(seed_offset)
        self.name = base.name + "+occluders" + (f"{self.seed_offset}" if self.seed_offset else "")
        self.indices = list(getattr(base, "indices", range(len(base))))
        self.coverages: dict[str, float] = {}

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        from nr_reloc.datasets.occluders import paste_occluders

        f = self.base[i]
        occ = paste_occluders(f, np.random.default_rng(self.indices[i] + 100003 * self.seed_offset), self.coverage)
        valid = f.depth > 0
        self.coverages[f.frame_id] = float(np.count_nonzero(occ.changed_mask & valid) / max(1, np.count_nonzero(valid)))
        return occ

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


# ------------------------------------------------------------------------------------ map building


def apply_map_overrides(cfg, overrides: dict):
    """``cfg`` (a MapBuildConfig) with a variant's overrides: ``levels`` and ``root_box`` of the tree,
    ``training`` options and ``network`` sizes over the preset's."""
    if "levels" in overrides:
        cfg.tree.levels = overrides["levels"]
    if "root_box" in overrides:
        cfg.tree.root_box = overrides["root_box"]
    cfg.training.update(overrides.get("training", {}))
    cfg.network.update(overrides.get("network", {}))
    return cfg


def build_variant_maps(work: Path, map_frames, config: Callable[[], object], source_key, variants: dict[str, dict],
                       progress: bool = False, source: str | None = None, label: str = "map") -> dict[str, dict]:
    """Build the scene model once (``work/scene_only``), then one tree + routing + leaves per variant
    (``work/map_<name>``, overrides as :func:`apply_map_overrides` takes them over a fresh ``config()``).

    A map of an earlier run is reused only when the code of the map stages and its settings are the ones
    it was built with (``source_key`` names the mapping frames in the key); otherwise it is built again.
    ``source`` goes to :func:`nr_reloc.mapping.build_map` as the maps' recorded source. Returns per variant
    its ``build.json`` (stage seconds, tree nodes, modes) with ``build_key`` and ``reused_from_earlier_run``,
    and ``scene_seconds`` when the scene model was built.
    """
    from nr_reloc.mapcache import MAP_STAGE_CODE_WITHOUT_CONSISTENCY as CODE
    from nr_reloc.mapcache import cached_map, map_build_key, map_settings
    from nr_reloc.mapping import build_map

    kw = {} if source is None else {"source": source}
    base_cfg = config()
    scene_key = map_build_key({"source": source_key, "scene": base_cfg.scene.to_dict()}, code=CODE)
    scene_dir = work / "scene_only"
    info = {}
    t = time.perf_counter()
    if not cached_map(scene_dir, scene_key, lambda d: build_map(map_frames, d, base_cfg, stages=("scene",),
                                                                progress=progress, **kw)):
        info["scene_seconds"] = time.perf_counter() - t
    for name, overrides in variants.items():
        cfg = apply_map_overrides(config(), overrides)
        d = work / f"map_{name}"

        def build(path: Path, cfg=cfg, name=name) -> None:
            t = time.perf_counter()
            rep = build_map(map_frames, path, cfg, stages=("tree", "routing", "leaves"), progress=progress, **kw)
            built = {"seconds": rep.seconds, "total_seconds": time.perf_counter() - t, "tree_nodes": rep.tree_nodes,
                     "modes": rep.modes, "leaves_with_modes": rep.leaves_with_modes}
            (path / "build.json").write_text(json.dumps(built))
            print(f"{label} {name}: {built}", flush=True)

        key = map_build_key({"scene": scene_key, "config": map_settings(cfg, consistency=False)}, code=CODE)
        reused = cached_map(d, key, build, seed_from=scene_dir)
        info[name] = {**json.loads((d / "build.json").read_text()), "build_key": key, "reused_from_earlier_run": reused}
    return info


def build_maps(work: Path, data: Path, map_frames, variants: dict[str, dict], progress: bool) -> dict[str, dict]:
    """The 7-Scenes maps of ``config/map_cpu.yaml``, one per variant (see :func:`build_variant_maps`);
    ``work/map_full`` (no overrides) is the map every 7-Scenes figure uses."""
    from nr_reloc.mapping import MapBuildConfig

    source = {"data": Path(data).name, "frames": list(getattr(map_frames, "indices", range(len(map_frames))))}
    return build_variant_maps(work, map_frames, lambda: MapBuildConfig.from_yaml(CONFIG / "map_cpu.yaml"), source,
                              variants, progress)


def seven_scenes_map(data: Path = SEVEN, work: Path = WORK / "reloc_7scenes") -> Path:
    """The 7-Scenes map every 7-Scenes figure uses (``work/map_full``), built or reused; exits with a
    message when the data is absent."""
    require_seven_scenes(data)
    work.mkdir(parents=True, exist_ok=True)
    build_maps(work, data, seven_scenes_map_sequence(data), {"full": {}}, False)
    return work / "map_full"


def demo_map(work: Path) -> Path:
    """The map of ``nr-reloc demo`` (same spec and config) under ``work/map``, rebuilt when the map code or
    config changed."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapcache import cached_map, map_build_key
    from nr_reloc.mapping import MapBuildConfig, build_map

    spec = f"synthetic:seed=0,path=map,n=80,size={SYNTHETIC_SIZE}"
    cfg = MapBuildConfig.from_yaml(CONFIG / "map_demo.yaml")
    d = work / "map"
    cached_map(d, map_build_key({"spec": spec, "config": cfg}),
               lambda path: build_map(open_sequence(spec), path, cfg, progress=False))
    return d


def load_or_fuse_scene(map_dir: Path, data: Path, n_map: int):
    """The scene model of ``map_dir`` (checked to fuse only frames of the map split 0..``n_map``-1), or,
    where it has none, the scene model (``nr_reloc.scene`` defaults) of those frames of ``data``, fused and
    saved there. Returns (SceneModel, its map-directory section)."""
    from nr_reloc.datasets import open_sequence
    from nr_reloc.mapdir import MapDirectory
    from nr_reloc.scene import SceneModel

    if (map_dir / "manifest.json").exists() and MapDirectory(map_dir).has_section("scene"):
        md = MapDirectory(map_dir)
        sec = md.section("scene")
        idx = sec.get("frame_indices") or []
        if idx and (min(idx) < 0 or max(idx) >= n_map):
            raise SystemExit(f"{map_dir}: its scene model fuses frames {min(idx)}-{max(idx)}, not the map split 0-{n_map - 1}")
        t0 = time.perf_counter()
        scene = SceneModel.load(md)
        print(f"loaded scene model of {map_dir} ({len(scene.points)} points) in {time.perf_counter() - t0:.1f} s")
        return scene, sec
    frames = open_sequence(str(data), indices=range(n_map))
    t0 = time.perf_counter()
    scene = SceneModel.fuse(frames, source=str(data))
    print(f"fused scene model of frames 0-{n_map - 1}: {len(scene.points)} points in {time.perf_counter() - t0:.1f} s")
    md = MapDirectory(map_dir, create=True)
    scene.save(md)
    return scene, md.section("scene")


# --------------------------------------------------------------------------------------- query loop


def relocalize_rows(reloc, frames, row: Callable[[object, object], dict | None]) -> list[dict]:
    """Relocalize each of ``frames`` (a sequence or list of Frames) with ``reloc`` (anything with
    ``relocalize(frame)``) and collect ``row(frame, result)`` for each (a None row is left out)."""
    rows = []
    for i in range(len(frames)):
        f = frames[i]
        r = row(f, reloc.relocalize(f))
        if r is not None:
            rows.append(r)
    return rows


def run_eval(method, queries, scene, out_dir: Path, name: str, progress: bool) -> dict:
    """Score ``method`` on ``queries`` with the RIO-10 metrics (DCRE from ``scene``'s rendered depth at the
    recorded pose; per-frame report under ``out_dir``); returns the summary row :data:`KEYS` plus median
    stage times, frame count and wall time, and prints it."""
    from nr_reloc.evaluation.report import evaluate
    from nr_reloc.evaluation.writer import write_report

    t = time.perf_counter()
    rep = evaluate(method, queries, render_depth=scene.render_depth, progress=progress, method=name)
    write_report(rep, out_dir)
    s = rep.summary_dict()
    row = {"name": name, **{k: s.get(k) for k in KEYS}, "median_ms": s["median_ms"], "n_frames": s["n_frames"],
           "wall_seconds": round(time.perf_counter() - t, 1)}
    print(f"{name}: " + ", ".join(f"{k}={row[k]:.3f}" for k in KEYS[:6] if row[k] is not None)
          + f", total {row['median_ms'].get('total', float('nan')):.0f} ms", flush=True)
    return row
