"""The map's consistency with its own recorded poses, measured on held-out mapping frames.

Every ``frame_step``-th mapping frame is held out (:func:`held_out_positions`) and refined from its
recorded pose, exactly as a query would be (:class:`nr_reloc.refine.PoseRefiner`
with the relocalizer's default settings), against a scene model that leaves out the stretch of the
sequence around it: the camera path is cut into blocks of ``block_path_m`` of motion, dealt
round-robin to ``folds`` folds, and the held-out frames of each fold are refined against a model fused from the
blocks of the other folds (so the map itself keeps every frame it would fuse anyway: holding frames
out of the map's own fusion changes the map that queries are relocalized against). With one fold the
frames are checked against the map's own model and are kept out of its fusion instead. A frame right
next to fused frames agrees with the model almost by construction, far better than queries do; a
query comes back to the scene from elsewhere, and so does a frame checked against the rest of the
sequence. The shifts of the camera centre and
orientation show how far the map may be off the poses it was built from: tracking drift between
passes, a blurred model where they overlap, depth bias.

The shifts grow with how far a frame is from the cameras its model was fused from (bench/README.md,
*Pose confidence*, gives the growth on 7-Scenes), and so do a query's errors (its reference poses drift the farther it strays from where the map was
recorded). A second design with longer blocks (``far_block_path_m``) puts held-out frames farther
from the fused cameras; every shift is stored with that distance, and the spread is modelled as a
function of it (:class:`nr_reloc.confidence.MapConsistency`). The distance is a view distance
(:func:`nr_reloc.confidence.view_distance`): centre distance plus the median observed depth times
the angle between the optical axes, since a camera turned on the spot sees other surfaces as
surely as one that moved. The map's own cameras (centres and axes) are stored beside it, so a
query's map term is taken at its view distance from them.
Their spread is stored in the manifest's ``consistency`` section and is the map term of every
reported pose covariance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from nr_reloc.confidence import MapConsistency, pose_error_vectors, view_distance
from nr_reloc.config import Config, option
from nr_reloc.frame import FrameSequence

log = logging.getLogger("nr_reloc.consistency")


@dataclass
class ConsistencyConfig(Config):
    """Which mapping frames are held out to measure the map's consistency, and when one counts as
    disagreeing. Blocks are measured in camera motion, not frames, so the frame rate does not matter."""

    config_name = "consistency"

    frame_step: int = option(10, "one held-out frame every this-many mapping frames (0 = no consistency estimate: the "
                             "relocalizer uses the fixed covariance floor); where fusion skips frames they are chosen "
                             "among the skipped ones", ge=0)
    max_frames: int = option(60, "at most this many held-out frames, spread evenly over the sequence", ge=1)
    folds: int = option(4, "held-out frames of one fold are refined against a model fused from the other folds' blocks "
                        "(one fusion per fold); 1 = against the map's own model (optimistic: neighbours are fused)", ge=1)
    block_path_m: float = option(0.5, "length of the blocks dealt to the folds, metres of camera motion (centre travel "
                                 "plus rotation in radians x 1 m); long enough that a held-out frame's nearest fused views "
                                 "are some way off, short enough that the other folds still see what it sees "
                                 "(0 = one contiguous block per fold)", ge=0)
    far_block_path_m: float = option(2.0, "a second design with blocks this long, so that shifts are measured up to the "
                                     "distances queries come from; its shifts are pooled with the first's (0 = none)", ge=0)
    contiguous_design: bool = option(True, "also hold the same frames out as one contiguous stretch of the path per fold; the "
                                     "map term is the larger of the two per axis: queries recorded on another stretch of the "
                                     "trajectory (later, or from the other end) are off the map by the drift of the recorded "
                                     "poses between stretches, which blocks whose neighbours are fused see only in part "
                                     "(no effect with block_path_m 0 or one fold)")
    min_frames: int = option(5, "with fewer accepted held-out frames nothing is stored and the relocalizer uses the fixed "
                             "floor; a sequence too short for twice this many at frame_step is held out more densely", ge=1)
    warn_distance_m: float = option(0.05, "a held-out frame that refinement moves farther than this from its recorded "
                                    "pose (metres) is named in a warning and in disagreeing", gt=0)
    warn_angle_deg: float = option(5.0, "likewise for the rotation, degrees", gt=0)


def held_out_positions(n_frames: int, fuse_stride: int, config: ConsistencyConfig) -> list[int]:
    """Positions (0..n_frames-1) of the held-out frames: every ``frame_step``-th, starting half a
    step in, at most ``max_frames`` (evenly thinned).

    With ``fuse_stride`` > 1 they are placed on frames fusion skips anyway (``p % fuse_stride != 0``),
    so the scene model is unchanged; with 1 and one fold they are removed from fusion (:func:`fused_positions`).
    A sequence for which ``frame_step`` would leave fewer than ``2 * min_frames`` positions (a
    35-frame recording: 3) takes every ``n_frames / (2 * min_frames)``-th frame instead, so that a
    short map still measures its map term rather than falling back to the fixed floor.
    """
    step = config.frame_step
    if step <= 0 or n_frames < 2:
        return []
    if n_frames // step < 2 * config.min_frames:
        step = max(1, min(step, n_frames // (2 * config.min_frames)))
    offset = step // 2
    if fuse_stride > 1 and offset % fuse_stride == 0:
        offset += 1
    pos = list(range(offset, n_frames, step))
    if fuse_stride > 1 and step % fuse_stride != 0:
        pos = [p for p in pos if p % fuse_stride != 0]
    if len(pos) > config.max_frames:
        pos = [pos[int(i)] for i in np.linspace(0, len(pos) - 1, config.max_frames).round()]
    return pos


def fused_positions(n_frames: int, fuse_stride: int, held_out: list[int], config: ConsistencyConfig) -> list[int] | None:
    """Positions to hand to the map's fusion, or None for all: the held-out frames are removed only
    when they are checked against the map's own model (one fold) and fusion would use them."""
    if config.folds > 1 or not any(p % fuse_stride == 0 for p in held_out):
        return None
    skip = set(held_out)
    # Fusion keeps its stride over what remains; every position given is one it may fuse.
    return [p for p in range(n_frames) if p not in skip]


def estimate(frames: FrameSequence, groups: list[tuple[list[int], object, np.ndarray]], config: ConsistencyConfig,
             refine_config=None, progress: bool = False, skip_ids: set[str] | frozenset = frozenset(),
             map_cameras: np.ndarray | None = None) -> MapConsistency:
    """Refine each held-out frame from its recorded pose against its group's scene model and summarize the shifts.

    Args:
        frames: the mapping sequence.
        groups: (positions into ``frames``, scene model to refine them against, (K,4,4)
            T_world_cam of the frames that model was fused from) triples; a scene model has
            ``points``, ``normals``, ``render_depth``, ``colors`` (SceneModel). A position may
            appear in several groups (designs); each refinement is one shift.
        refine_config: :class:`nr_reloc.refine.PoseRefinerConfig` (default: the relocalizer's).
        skip_ids: frame ids to leave out (frames the scene model fused: they would agree trivially).
        map_cameras: (M,4,4) T_world_cam of the map's own fused frames, stored with the estimate
            so that a query's map term is taken at its view distance from them.
    Raises:
        ValueError: no held-out frame could be refined successfully.
    """
    from tqdm import tqdm

    from nr_reloc.refine import PoseRefiner

    ids, shifts, rots, starts, cams, depths, covs, rejected = [], [], [], [], [], [], [], []
    tried: set[str] = set()
    jobs = [(p, scene, cameras) for positions, scene, cameras in groups for p in positions]
    refiner, refiner_of = None, None
    for p, scene, cameras in tqdm(jobs, desc="consistency", unit="frame", disable=None if progress else True):
        if refiner_of is not scene:
            refiner, refiner_of = PoseRefiner.from_scene(scene, refine_config), scene
        f = frames[p]
        if f.T_world_cam is None or str(f.frame_id) in skip_ids:
            continue
        tried.add(str(f.frame_id))
        T0 = np.asarray(f.T_world_cam, np.float64)
        res = refiner.refine(f.depth, f.intrinsics, T0, color=f.color)
        if not res.success:
            rejected.append(str(f.frame_id))
            log.info("held-out frame %s: refinement from its recorded pose rejected: %s", f.frame_id, res.reason)
            continue
        dt, dw = pose_error_vectors(res.T_world_cam, T0)
        ids.append(str(f.frame_id))
        shifts.append(dt)
        rots.append(dw)
        starts.append(T0)
        cams.append(cameras)
        valid = f.depth[np.isfinite(f.depth) & (f.depth > 0)]
        if valid.size:
            depths.append(float(np.median(valid)))
        covs.append(res.covariance)
    # A turn of one radian counts for as much as a move by the depth the frames typically see.
    view_depth = float(np.median(depths)) if depths else 0.0
    dists = [view_distance(T0[:3, 3], T0[:3, 2], c[:, :3, 3], c[:, :3, 2], view_depth) for T0, c in zip(starts, cams)]
    return MapConsistency.from_shifts(ids, np.array(shifts).reshape(-1, 3), np.array(rots).reshape(-1, 3), len(tried),
                                      sorted(set(rejected) - set(ids)), config.warn_distance_m, config.warn_angle_deg,
                                      distances_m=np.array(dists), map_cameras=map_cameras,
                                      frame_covariances=np.array(covs).reshape(-1, 6, 6), view_depth_m=view_depth)


def warn_disagreeing(c: MapConsistency, config: ConsistencyConfig, limit: int = 20) -> None:
    """Log one warning naming the held-out frames that disagree with the map."""
    if not c.disagreeing:
        return
    names = ", ".join(c.disagreeing[:limit]) + (f" and {len(c.disagreeing) - limit} more" if len(c.disagreeing) > limit else "")
    log.warning("%d of %d held-out mapping frames disagree with the map (refinement from the recorded pose moves them more than "
                "%.0f cm or %.1f deg): %s", len(c.disagreeing), c.n_tried, 100 * config.warn_distance_m, config.warn_angle_deg, names)


SECTION = "consistency"


def recorded_poses(frames: FrameSequence) -> tuple[np.ndarray, list[str]]:
    """(N,4,4) recorded camera-to-world poses of a sequence (NaN where a frame has none) and its frame ids."""
    poses = np.full((len(frames), 4, 4), np.nan)
    ids = []
    for i in range(len(frames)):
        f = frames[i]
        ids.append(str(f.frame_id))
        if f.T_world_cam is not None:
            poses[i] = np.asarray(f.T_world_cam, np.float64)
    return poses, ids


def path_blocks(poses: np.ndarray, block_path_m: float) -> np.ndarray:
    """(N,) block index of every frame of (N,4,4) poses: the camera path cut every ``block_path_m``
    of motion (centre travel in metres plus rotation in radians times 1 m; frames without a pose
    (NaN) add none)."""
    from nr_reloc.geometry import rotation_error_deg

    steps = np.zeros(len(poses))
    prev = None
    for i, T in enumerate(poses):
        if not np.all(np.isfinite(T)):
            continue
        if prev is not None:
            steps[i] = np.linalg.norm(T[:3, 3] - prev[:3, 3]) + np.radians(rotation_error_deg(T, prev))
        prev = T
    return np.floor(np.cumsum(steps) / block_path_m).astype(np.int64)


def _cameras(poses: np.ndarray, positions) -> np.ndarray:
    """(K,4,4) the finite poses among ``poses[positions]``."""
    c = poses[list(positions)].reshape(-1, 4, 4)
    return c[np.all(np.isfinite(c), axis=(1, 2))]


def fold_groups(frames: FrameSequence, positions: list[int], scene, scene_config, config: ConsistencyConfig,
                poses: np.ndarray, ids: list[str], progress: bool = False,
                designs: list[float] | None = None) -> list[tuple[list[int], object, np.ndarray]]:
    """(held-out positions of a fold, model fused from the other folds' blocks, poses (K,4,4) of
    the frames fusion used) for each of ``config.folds`` folds, for the blocks of
    ``block_path_m`` and, when set, of ``far_block_path_m`` (or of the block lengths ``designs``,
    metres; 0 = one contiguous stretch per fold); one fold: the map's own ``scene``.
    Folds whose complement cannot be fused (no frame with pose and depth) are skipped.

    Args:
        poses, ids: :func:`recorded_poses` of ``frames``.
    """
    from nr_reloc.frame import SubSequence
    from nr_reloc.scene import SceneModel, SceneModelError

    if config.folds <= 1:
        fused = set(scene.info.get("frame_ids") or [])
        return [(list(positions), scene, _cameras(poses, [i for i, f in enumerate(ids) if f in fused]))]
    n = len(frames)
    held = set(positions)
    stride = max(1, int(getattr(scene_config, "frame_stride", 1)))
    if designs is None:
        designs = [config.block_path_m] + ([config.far_block_path_m] if config.far_block_path_m > 0 else [])
    groups = []
    for block in designs:
        if block > 0:
            fold_of = (path_blocks(poses, block) % config.folds).astype(int)
        else:
            fold_of = (np.arange(n) // -(-n // config.folds)) % config.folds
        for k in range(config.folds):
            part = [p for p in positions if fold_of[p] == k]
            rest = [i for i in range(n) if fold_of[i] != k and i not in held]
            if not part or not rest:
                continue
            try:
                model = SceneModel.fuse(SubSequence(frames, rest), scene_config, progress=progress)
            except SceneModelError as e:
                log.warning("consistency: no model of the frames outside fold %d (%s); its held-out frames are skipped", k, e)
                continue
            # Fusion takes every stride-th frame of what it is given.
            groups.append((part, model, _cameras(poses, rest[::stride])))
    return groups


def run(frames: FrameSequence, positions: list[int], scene, map_dir, config: ConsistencyConfig, scene_config=None,
        progress: bool = False) -> MapConsistency | None:
    """The map-build stage: estimate on the held-out frames fusion did not use, warn, store in
    ``map_dir``'s manifest. Returns None (and stores nothing) when fewer than ``min_frames`` held-out
    frames could be refined."""
    # Checked against the map's own model, a frame it fused would agree trivially.
    fused_ids = set(scene.info.get("frame_ids") or [])
    skip = fused_ids if config.folds <= 1 else set()
    log.info("consistency: refining %d held-out mapping frames from their recorded poses (%d folds)", len(positions), config.folds)
    poses, ids = recorded_poses(frames)
    map_cameras = _cameras(poses, [i for i, f in enumerate(ids) if f in fused_ids])
    groups = fold_groups(frames, positions, scene, scene_config if scene_config is not None else scene.config, config, poses, ids,
                         progress)
    try:
        c = estimate(frames, groups, config, progress=progress, skip_ids=skip, map_cameras=map_cameras)
    except ValueError:
        c = None
    if c is not None and config.contiguous_design and config.folds > 1 and config.block_path_m > 0:
        log.info("consistency: the same frames held out as %d contiguous stretches of the path", config.folds)
        stretch = fold_groups(frames, positions, scene, scene_config if scene_config is not None else scene.config, config,
                              poses, ids, progress, designs=[0.0])
        try:
            s = estimate(frames, stretch, config, progress=progress, map_cameras=map_cameras)
        except ValueError:
            s = None
        if s is not None and s.n_frames >= config.min_frames:
            c = c.with_stretch(s)
        else:
            # The other stretches do not see what one sees (a path that never comes back): the
            # few frames that do refine say nothing of a query from another stretch.
            log.warning("consistency: only %d held-out frames refined against the other contiguous stretches of the path "
                        "(< consistency.min_frames = %d); the map term is the blocks' alone", 0 if s is None else s.n_frames,
                        config.min_frames)
    if c is None or c.n_frames < config.min_frames:
        log.warning("only %d held-out mapping frames could be refined against the scene model (< consistency.min_frames = %d): "
                    "no consistency estimate stored, the relocalizer will use the fixed covariance floor",
                    0 if c is None else c.n_frames, config.min_frames)
        return None
    if c.n_tried < len(positions):
        log.warning("%d of %d held-out frames have no pose or were fused into this scene model (built with another frame "
                    "selection); they are left out of the consistency estimate", len(positions) - c.n_tried, len(positions))
    log.info("%s", c.summary_line())
    warn_disagreeing(c, config)
    map_dir.set_section(SECTION, c.to_dict())
    return c
