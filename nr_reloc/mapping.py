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
:meth:`nr_reloc.pipeline.Relocalizer.from_map_dir` loads.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nr_reloc.confidence import MapConsistency
from nr_reloc.configtools import ConfigError, config_from_dict, config_from_yaml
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
class MapBuildConfig:
    """Settings of every map-building stage (``config/map_cpu.yaml`` documents the shipped values).

    Attributes:
        scene: TSDF fusion settings.
        tree: shape of the space partition.
        preset: routing network sizes, ``"cpu"`` (trains on two CPU cores in under 30 minutes) or
            ``"paper"`` (the paper's sizes, for a GPU).
        network: overrides of the preset's :class:`nr_reloc.routing.RoutingNetworkConfig` fields.
        training: overrides of the preset's default :class:`nr_reloc.training.TrainingConfig` fields.
        leaves: mean shift and Gaussian fitting per leaf, and which mapping pixels feed it.
        consistency: which mapping frames are held out of fusion to measure the map's consistency.
        forest_trees: trees of the neural forest (paper appendix A): tree ``t`` of ``n`` partitions the
            scene in a root box turned by ``90 * t / n`` degrees (:mod:`nr_reloc.forest`), with routing
            networks and leaf modes of its own. 1 (default): one tree, as the paper's main results; more
            trees multiply training and routing time (``bench/bench_neural_tree.py --part forest``).
    """

    scene: SceneModelConfig = field(default_factory=SceneModelConfig)
    tree: TreeConfig = field(default_factory=TreeConfig)
    preset: str = "cpu"
    network: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    leaves: LeafModesConfig = field(default_factory=LeafModesConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)

    forest_trees: int = 1

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every section now (call again after changing fields).

        The network and training overrides become their dataclasses only at the routing stage, after
        minutes of fusion and partitioning: a typo there must fail before any work.
        Raises:
            ConfigError: naming the bad key.
        """
        for name in ("network", "training"):
            if not isinstance(getattr(self, name), dict):
                raise ConfigError(f"'{name}' must be a mapping of options, got {getattr(self, name)!r}")
        self.network_config()
        self.training_config()
        if isinstance(self.forest_trees, bool) or not isinstance(self.forest_trees, int) or self.forest_trees < 1:
            raise ConfigError(f"forest_trees must be an integer >= 1, got {self.forest_trees!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, where: str = "map config") -> "MapBuildConfig":
        return config_from_dict(cls, data, where)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> "MapBuildConfig":
        return config_from_yaml(cls, path, "map config")

    def network_config(self):
        from nr_reloc.routing import RoutingNetworkConfig, preset

        base = preset(self.preset).to_dict()
        base.update(self.network)
        return RoutingNetworkConfig.from_dict(base)

    def training_config(self):
        from nr_reloc.training import DEFAULT_TRAINING, TrainingConfig

        base = dict(DEFAULT_TRAINING.get(self.preset, {}))
        base.update(self.training)
        return TrainingConfig.from_dict(base)


@dataclass
class MapBuildReport:
    """Seconds per stage (skipped stages absent) and a few sizes of the map built."""

    seconds: dict[str, float] = field(default_factory=dict)
    scene_points: int = 0
    tree_nodes: int = 0
    leaves_with_modes: int = 0
    modes: int = 0
    consistency: MapConsistency | None = None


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
        _tree_stages(frames, tmd, scene, tree_config, config, stages, resume, progress, report,
                     f" (tree {t + 1}/{n_trees})" if n_trees > 1 else "", leaf_points, change_schedule)
    if "tree" in stages:
        stale = md.path / "forest"
        for old in sorted(stale.glob("tree_*")) if stale.is_dir() else []:
            if int(old.name.split("_")[1]) >= n_trees:
                shutil.rmtree(old)
        md.set_section(FOREST, {"n_trees": n_trees, "trees": [tree_subdir(t) for t in range(1, n_trees)],
                                "root_yaw_deg": [config.tree.root_yaw_deg + y for y in yaws]})
    return report


def _tree_stages(frames: FrameSequence, md: MapDirectory, scene: SceneModel, tree_config: TreeConfig,
                 config: MapBuildConfig, stages: tuple[str, ...], resume: bool, progress: bool,
                 report: MapBuildReport, which: str, leaf_points: np.ndarray | None,
                 change_schedule: bool = False) -> None:
    """Stages 2-4 (partition, routing networks, leaf modes) of one tree into ``md``; seconds and sizes
    add up over the trees of a forest."""
    from nr_reloc.training import train_tree

    def add(stage: str, seconds: float) -> None:
        report.seconds[stage] = report.seconds.get(stage, 0.0) + seconds

    t = time.perf_counter()
    if "tree" in stages:
        log.info("stage 2/4%s: space partition over %d scene points", which, len(scene.points))
        tree = SpacePartitionTree.build(scene.points, tree_config)
        tree.save(md)
        add("tree", time.perf_counter() - t)
    else:
        tree = SpacePartitionTree.load(md)
    report.tree_nodes += tree.n_nodes
    log.info("partition%s: %s", which, tree.summary())

    if "routing" in stages:
        t = time.perf_counter()
        log.info("stage 3/4%s: training the routing networks (preset %s)", which, config.preset)
        train_tree(frames, tree, md, config.network_config(), config.training_config(), preset_name=config.preset,
                   resume=resume, progress=progress, change_schedule=change_schedule, scene_points=scene.points)
        add("routing", time.perf_counter() - t)

    if "leaves" in stages:
        t = time.perf_counter()
        log.info("stage 4/4%s: leaf modes from %d mapping points", which, len(leaf_points))
        leaves = LeafModes.fit_tree(leaf_points, tree, config.leaves, progress=progress)
        leaves.save(md)
        add("leaves", time.perf_counter() - t)
        report.modes += leaves.n_modes
        report.leaves_with_modes += int(np.count_nonzero(leaves.modes_per_leaf_count > 0))


def config_to_dict(config: MapBuildConfig) -> dict[str, Any]:
    """Plain-dict form of a config (for reports and manifests)."""
    return dataclasses.asdict(config)
