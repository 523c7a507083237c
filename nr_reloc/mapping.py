"""Build a relocalization map from a posed RGB-D mapping sequence, stage by stage.

One function wires the stages that each module implements:

1. scene model: TSDF fusion, mesh and point cloud (:mod:`nr_reloc.scene`), then the map's
   consistency with its recorded poses on held-out mapping frames, each checked against a model
   fused without its stretch of the sequence (:mod:`nr_reloc.consistency`, stage ``consistency``);
2. space partition over the scene points (:mod:`nr_reloc.partition`);
3. routing networks, one per level (:mod:`nr_reloc.training`);
4. leaf modes: mean shift + Gaussians over the mapping frames' world points in every leaf, as the
   authors' code does (every ``leaves.frame_stride``-th frame, every ``leaves.pixel_stride``-th pixel;
   :mod:`nr_reloc.leaves`).

Everything lands in one map directory (:mod:`nr_reloc.mapdir`), which
:meth:`nr_reloc.pipeline.Relocalizer.from_map_dir` loads. :func:`build_map` runs any of the stages;
:func:`train_map` (``nr-reloc train``) runs stages 2-3 alone on an existing map, or on a new one started
from its mapping frames, with the training settings its checkpoints record.

Under ``torchrun`` every process runs the same stages; only the first (``RANK`` 0) writes the partition
and the checkpoints (:func:`is_main_process`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from nr_reloc.confidence import MapConsistency
from nr_reloc.config import Config, ConfigError, option
from nr_reloc import consistency as consistency_stage
from nr_reloc.consistency import ConsistencyConfig
from nr_reloc.frame import FrameSequence, SubSequence
from nr_reloc.leaves import LeafModes, LeafModesConfig, collect_leaf_points
from nr_reloc.mapdir import MapDirectory, MapError
from nr_reloc.partition import SpacePartitionTree, TreeConfig
from nr_reloc.scene import SceneModel, SceneModelConfig, _source_of

log = logging.getLogger("nr_reloc.mapping")

STAGES = ("scene", "consistency", "tree", "routing", "leaves")


@dataclass
class MapBuildConfig(Config):
    """Settings of every map-building stage (``config/map_cpu.yaml`` documents the shipped values)."""

    config_name = "map config"

    scene: SceneModelConfig = option(description="TSDF fusion settings", default_factory=SceneModelConfig)
    tree: TreeConfig = option(description="shape of the space partition", default_factory=TreeConfig)
    preset: str = option("cpu", "routing network sizes: cpu (trains on two CPU cores) or paper (the paper's sizes, for "
                         "a GPU)")
    network: dict = option(description="overrides of the preset's nr_reloc.routing.RoutingNetworkConfig fields",
                           default_factory=dict)
    training: dict = option(description="overrides of the preset's default nr_reloc.training.TrainingConfig fields",
                            default_factory=dict)
    leaves: LeafModesConfig = option(description="mean shift and Gaussian fitting per leaf, and which mapping pixels "
                                     "feed it", default_factory=LeafModesConfig)
    consistency: ConsistencyConfig = option(description="which mapping frames are held out of fusion to measure the "
                                            "map's consistency", default_factory=ConsistencyConfig)

    forest_trees: int = option(1, "trees of the neural forest (paper appendix A): tree t of n partitions the scene in a "
                               "root box turned by 90 * t / n degrees, with routing networks and leaf modes of its own; "
                               "1: one tree, as the paper's main results; more multiply training and routing time", ge=1)

    def validate(self) -> None:
        """Check the network and training overrides now (call again after changing them).

        They become their dataclasses only at the routing stage, after minutes of fusion and
        partitioning: a typo there must fail before any work.
        Raises:
            ConfigError: naming the bad key.
        """
        self.network_config()
        self.training_config()

    def network_config(self):
        from nr_reloc.routing import RoutingNetworkConfig, preset

        base = preset(self.preset).to_dict()
        base.update(self.network)
        return RoutingNetworkConfig.from_dict(base, "network")

    def training_config(self):
        from nr_reloc.training import DEFAULT_TRAINING, TrainingConfig

        base = dict(DEFAULT_TRAINING.get(self.preset, {}))
        base.update(self.training)
        return TrainingConfig.from_dict(base, "training")


@dataclass
class MapBuildReport:
    """Seconds per stage (skipped stages absent) and a few sizes of the map built."""

    seconds: dict[str, float] = field(default_factory=dict)
    scene_points: int = 0
    tree_nodes: int = 0
    leaves_with_modes: int = 0
    modes: int = 0
    consistency: MapConsistency | None = None
    levels: list = field(default_factory=list)  # LevelResult of every routing level trained (all trees)

    def summary_dict(self, map_dir: str | os.PathLike, seconds_total: float) -> dict[str, Any]:
        """JSON-able summary (what ``nr-reloc map`` prints): seconds rounded to 0.1, sizes, and the
        consistency figures without their per-frame arrays (those stay in the map's manifest)."""
        summary = {"map_dir": str(map_dir), "seconds_total": round(seconds_total, 1),
                   "seconds": {k: round(v, 1) for k, v in self.seconds.items()}, "scene_points": self.scene_points,
                   "tree_nodes": self.tree_nodes, "leaves_with_modes": self.leaves_with_modes, "modes": self.modes}
        if self.consistency is not None:
            summary["consistency"] = {k: v for k, v in self.consistency.to_dict().items()
                                      if k not in ("shifts", "map_camera_centres_m", "map_camera_axes")}
        return summary


def is_main_process() -> bool:
    """False in the processes ``torchrun`` starts besides the first (``RANK`` > 0): they train their
    share of every batch but write nothing to the map and print nothing."""
    return int(os.environ.get("RANK", "0")) == 0


def build_map(frames: FrameSequence, map_dir: str | os.PathLike | MapDirectory, config: MapBuildConfig | None = None,
              *, source: str | None = None, stages: tuple[str, ...] = STAGES, resume: bool = False,
              progress: bool = True, change_schedule: bool = False) -> MapBuildReport:
    """Build (or rebuild ``stages`` of) a map from posed mapping frames.

    Args:
        frames: mapping frames with ``T_world_cam`` (frames without a pose are skipped by every stage).
        map_dir: output map directory (created if missing).
        config: stage settings; defaults to :class:`MapBuildConfig`.
        source: how to reopen ``frames`` later (a sequence path or ``synthetic:`` spec), recorded in the
            map so ``nr-reloc train`` can retrain without being told the sequence again.
        stages: which stages to run; a later stage loads what earlier ones left in the map.
        resume: continue training from the checkpoints in the map instead of starting over.
        change_schedule: with ``resume``, accept another training schedule than the checkpoints record.
    Raises:
        MapError / ConfigError / DatasetError: for unusable input, with the reason.
    """
    config = config or MapBuildConfig()
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ConfigError(f"unknown map stage(s) {sorted(unknown)}; stages are {list(STAGES)}")
    md = map_dir if isinstance(map_dir, MapDirectory) else MapDirectory(map_dir, create=True)
    if len(frames) == 0:
        raise MapError("the mapping sequence is empty")
    report = MapBuildReport()

    t = time.perf_counter()
    held_out = consistency_stage.held_out_positions(len(frames), config.scene.frame_stride, config.consistency)
    if "scene" in stages:
        log.info("stage 1/4: fusing %d frames into the scene model", len(frames))
        keep = consistency_stage.fused_positions(len(frames), config.scene.frame_stride, held_out, config.consistency)
        fuse_frames = frames if keep is None else SubSequence(frames, keep, getattr(frames, "name", None))
        indices = None if keep is None else [list(getattr(frames, "indices", range(len(frames))))[k] for k in keep]
        scene = SceneModel.fuse(fuse_frames, config.scene, source=source if source is not None else _source_of(frames),
                                frame_indices=indices, progress=progress)
        scene.save(md)
        report.seconds["scene"] = time.perf_counter() - t
    else:
        scene = SceneModel.load(md)
    report.scene_points = len(scene.points)
    if "consistency" in stages and held_out:
        t = time.perf_counter()
        report.consistency = consistency_stage.run(frames, held_out, scene, md, config.consistency, config.scene, progress)
        report.seconds["consistency"] = time.perf_counter() - t

    if not set(stages) & {"tree", "routing", "leaves"}:
        return report
    from nr_reloc.forest import SECTION as FOREST, forest_yaws_deg, tree_subdir

    n_trees = int(config.forest_trees)
    yaws = forest_yaws_deg(n_trees)
    leaf_points = collect_leaf_points(frames, config.leaves) if "leaves" in stages else None
    for t in range(n_trees):
        tmd = md if t == 0 else MapDirectory(md.path / tree_subdir(t), create=True)
        tree_config = dataclasses.replace(config.tree, root_yaw_deg=config.tree.root_yaw_deg + yaws[t])
        _tree_stages(frames, tmd, scene.points, tree_config, config, stages, resume, progress, report,
                     f" (tree {t + 1}/{n_trees})" if n_trees > 1 else "", leaf_points, change_schedule,
                     scene_points=scene.points)
    if "tree" in stages:
        stale = md.path / "forest"
        for old in sorted(stale.glob("tree_*")) if stale.is_dir() else []:
            if int(old.name.split("_")[1]) >= n_trees:
                shutil.rmtree(old)
        md.set_section(FOREST, {"n_trees": n_trees, "trees": [tree_subdir(t) for t in range(1, n_trees)],
                                "root_yaw_deg": [config.tree.root_yaw_deg + y for y in yaws]})
    return report


def build_map_dir(frames: FrameSequence, out: str | os.PathLike, config: MapBuildConfig | None = None, *,
                  stages: tuple[str, ...] | None = None, resume: bool = False, change_schedule: bool = False,
                  progress: bool = True) -> MapBuildReport:
    """:func:`build_map` into ``out`` such that a failure (or a signal) midway leaves an existing map as it
    was: a full build (``stages`` None, no ``resume``) goes to a hidden sibling that replaces ``out`` only
    once complete (:func:`nr_reloc.fsutil.staged_directory`); ``stages`` given or ``resume`` update ``out``
    in place. Whether an existing ``out`` may be replaced is the caller's to check first."""
    from nr_reloc.fsutil import staged_directory

    out = Path(out)
    if stages is not None or resume:
        return build_map(frames, out, config, stages=tuple(stages or STAGES), resume=resume, progress=progress,
                         change_schedule=change_schedule)
    out.parent.mkdir(parents=True, exist_ok=True)  # e.g. maps/ on a fresh checkout
    with staged_directory(out) as tmp:
        return build_map(frames, tmp, config, stages=STAGES, progress=progress)


def _tree_stages(frames: FrameSequence, md: MapDirectory, points: np.ndarray | None, tree_config: TreeConfig,
                 config: MapBuildConfig, stages: tuple[str, ...], resume: bool, progress: bool,
                 report: MapBuildReport, which: str, leaf_points: np.ndarray | None,
                 change_schedule: bool = False, scene_points: np.ndarray | None = None) -> None:
    """Stages 2-4 (partition, routing networks, leaf modes) of one tree into ``md``; seconds, sizes and
    level results add up over the trees of a forest.

    ``points`` ((P,3) world points, metres) are what the partition is built over (needed with the
    ``tree`` stage only); ``scene_points`` are the scene model's, which the revealed training copies need
    (None for a map without a scene model).
    """
    from nr_reloc.training import train_tree

    def add(stage: str, seconds: float) -> None:
        report.seconds[stage] = report.seconds.get(stage, 0.0) + seconds

    t = time.perf_counter()
    if "tree" in stages:
        log.info("stage 2/4%s: space partition over %d scene points", which, len(points))
        tree = SpacePartitionTree.build(points, tree_config)
        if is_main_process():  # every process builds the same tree; one writes it
            tree.save(md)
        add("tree", time.perf_counter() - t)
    else:
        tree = SpacePartitionTree.load(md)
    report.tree_nodes += tree.n_nodes
    log.info("partition%s: %s", which, tree.summary())

    if "routing" in stages:
        t = time.perf_counter()
        log.info("stage 3/4%s: training the routing networks (preset %s)", which, config.preset)
        report.levels += train_tree(frames, tree, md, config.network_config(), config.training_config(),
                                    preset_name=config.preset, resume=resume, progress=progress,
                                    change_schedule=change_schedule, scene_points=scene_points)
        add("routing", time.perf_counter() - t)

    if "leaves" in stages:
        t = time.perf_counter()
        log.info("stage 4/4%s: leaf modes from %d mapping points", which, len(leaf_points))
        leaves = LeafModes.fit_tree(leaf_points, tree, config.leaves, progress=progress)
        leaves.save(md)
        add("leaves", time.perf_counter() - t)
        report.modes += leaves.n_modes
        report.leaves_with_modes += int(np.count_nonzero(leaves.modes_per_leaf_count > 0))


# ---------------------------------------------------------------------- retraining (nr-reloc train)
def open_training_map(path: str | os.PathLike, new: bool) -> MapDirectory:
    """The map :func:`train_map` trains: an existing map directory, or (only if ``new``, i.e. the mapping
    frames are given) a new one at a path that does not exist yet. A folder that is not a map is never
    written into.

    Raises:
        MapError: otherwise, before anything is created.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir() or not (p / "manifest.json").is_file():
            raise MapError(f"{p} is not an nr_reloc map directory (no manifest.json); refusing to write into it")
        return MapDirectory(p)
    if not new:
        raise MapError(f"map directory {p} does not exist: build it with 'nr-reloc map', or give the mapping "
                       "frames with --sequence to start a new map there")
    if not p.parent.is_dir():
        raise MapError(f"cannot create the map {p}: {p.parent} does not exist")
    return MapDirectory(p, create=True)


def mapping_frames(md: MapDirectory, sequence: str | None = None, options: dict | None = None) -> FrameSequence:
    """The mapping sequence of a map: ``sequence`` if given (opened with the
    :func:`nr_reloc.datasets.open_sequence` keywords ``options``), else the scene section's ``source``
    over the range of its recorded ``frame_indices`` (a strided fusion subset is expanded to every frame
    of its range), reopened with the options the map was built with.

    Raises:
        MapError: no ``sequence`` and the map records none.
    """
    from nr_reloc.datasets import open_sequence

    if sequence:
        return open_sequence(sequence, **(options or {}))
    if not md.has_section("scene"):
        raise MapError(f"map {md.path} has no scene section: give the mapping frames with --sequence")
    sec = md.section("scene")
    src = sec.get("source")
    if not src:
        raise MapError(f"the scene section of {md.path} does not record its source sequence: give --sequence")
    idx = [int(i) for i in sec.get("frame_indices") or []]
    if len(idx) >= 2 and len(set(np.diff(idx))) == 1 and idx[1] > idx[0]:
        idx = list(range(idx[0], idx[-1] + 1))
    # Reopened as the map was built (--intrinsics, --depth-scale, bag topics given to `nr-reloc map`).
    return open_sequence(src, indices=idx or None, **(sec.get("source_options") or {}))


def frame_points(frames: FrameSequence, stride: int = 8, frame_step: int = 10) -> np.ndarray:
    """(P,3) world points, metres, of every ``frame_step``-th posed frame's depth at every ``stride``-th
    pixel: what a map without a scene model is partitioned over.

    Raises:
        MapError: no frame has a pose.
    """
    from nr_reloc.camera import backproject
    from nr_reloc.geometry import transform_points

    pts = []
    for i in range(0, len(frames), frame_step):
        f = frames[i]
        if f.T_world_cam is None:
            continue
        p = backproject(f.depth[::stride, ::stride], f.intrinsics.scaled(1.0 / stride))
        p = p[p[..., 2] > 0]
        pts.append(transform_points(f.T_world_cam, p.astype(np.float64)))
    if not pts:
        raise MapError("no mapping frame with a pose: cannot build the space partition")
    return np.concatenate(pts)


def training_build_config(md: MapDirectory, preset: str | None = None, training: dict[str, Any] | None = None,
                          resume: bool = False) -> MapBuildConfig:
    """The map-build settings :func:`train_map` trains with: on ``resume`` (of a map with a partition and
    checkpoints) the preset, network and training settings the first checkpoint records, else the
    ``preset``'s (default ``"cpu"``); ``training`` (:class:`nr_reloc.training.TrainingConfig` fields) on
    top. ``preset`` given on ``resume`` replaces the recorded network by the preset's.

    Raises:
        ConfigError: a bad training or network setting.
    """
    from nr_reloc.routing import PRESETS
    from nr_reloc.training import recorded_training

    recorded = recorded_training(md) if resume and md.has_section("tree") else None
    if recorded is None:
        return MapBuildConfig(preset=preset or "cpu", training=dict(training or {}))
    tcfg, preset_name, net = recorded
    tcfg.update(training or {})
    if preset:
        return MapBuildConfig(preset=preset, training=tcfg)
    # The recorded settings are complete, so they replace the preset's defaults whole; a network trained
    # outside a preset ("custom") keeps its recorded sizes on the cpu preset's base.
    return MapBuildConfig(preset=preset_name if preset_name in PRESETS else "cpu", network=net, training=tcfg)


def train_map(map_dir: str | os.PathLike, sequence: str | None = None, *, sequence_options: dict | None = None,
              preset: str | None = None, training: dict[str, Any] | None = None, tree: dict[str, Any] | None = None,
              rebuild_tree: bool = False, resume: bool = False, change_schedule: bool = False,
              progress: bool = True) -> MapBuildReport:
    """Stages 2-3 of :func:`build_map` alone: the space partition (kept when the map has one, unless
    ``rebuild_tree`` or ``tree`` options are given) and the routing networks of a one-tree map.

    Args:
        map_dir: an existing map, or a path to start a new one at (only with ``sequence``).
        sequence: the mapping frames (``PATH[:start:stop:step]``); default: the ones the map's scene
            section records (:func:`mapping_frames`). ``sequence_options``: its open_sequence keywords.
        preset: routing network sizes (default ``"cpu"``; on ``resume`` the recorded one).
        training: :class:`nr_reloc.training.TrainingConfig` fields over the preset's (or recorded) ones.
        tree: :class:`nr_reloc.partition.TreeConfig` fields of a new partition; with the ``"paper"``
            preset it has 5 levels unless ``levels`` is given (the paper's 5-level 16-way tree).
        resume, change_schedule: as in :func:`build_map`; ``resume`` continues with the settings and
            schedule the checkpoints record (:func:`training_build_config`).
    The partition is built over the scene model's points, or over back-projected mapping frames
    (:func:`frame_points`) on a map without one.

    Raises:
        MapError: a folder that is not a map, no mapping frames, a neural forest (its trees would be
            trained apart), ``resume`` with a new partition, or checkpoints that cannot be resumed.
        ConfigError / DatasetError: bad settings or an unreadable sequence, before the map is created.
    """
    from nr_reloc.forest import SECTION as FOREST, tree_dirs

    frames = None
    if sequence:
        from nr_reloc.datasets import open_sequence

        frames = open_sequence(sequence, **(sequence_options or {}))  # a bad sequence is refused before the map is created
    md = open_training_map(map_dir, new=frames is not None)
    if md.has_section(FOREST) and len(tree_dirs(md)) > 1:
        # Training the first tree alone would leave a forest whose trees were trained differently
        # (and whose leaves no longer match a rebuilt first tree).
        raise MapError(f"{md.path} is a neural forest of {len(tree_dirs(md))} trees; 'nr-reloc train' trains one tree. "
                       f"Rebuild the forest with 'nr-reloc map <sequence> {md.path} --stages tree routing leaves'")
    if frames is None:
        frames = mapping_frames(md)
    if len(frames) == 0:
        raise MapError("the mapping sequence is empty")
    config = training_build_config(md, preset, training, resume)

    tree_opts = dict(tree or {})
    stages: tuple[str, ...] = ("routing",)
    points = scene_points = None
    if rebuild_tree or tree_opts or not md.has_section("tree"):
        if config.preset == "paper":
            tree_opts.setdefault("levels", 5)
        if resume and md.has_section("routing"):
            raise MapError("--resume with a new partition would mix trees: drop --resume or --rebuild-tree")
        config.tree = TreeConfig.from_dict(tree_opts)
        stages = ("tree", "routing")
    if md.has_section("scene") and ("tree" in stages or config.training_config().revealed_copies):
        scene_points = SceneModel.load(md).points
    if "tree" in stages:
        points = scene_points if scene_points is not None else frame_points(frames)
    report = MapBuildReport()
    _tree_stages(frames, md, points, config.tree, config, stages, resume, progress, report, "", None,
                 change_schedule, scene_points=scene_points)
    return report

