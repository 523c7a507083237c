"""The scene model: a TSDF fused from posed RGB-D frames, its mesh and point cloud, and depth rendering.

Fusion uses Open3D's tensor ``VoxelBlockGrid`` (sparse voxel blocks with ``tsdf``, ``weight`` and
``color`` attributes). From the fused volume we extract

- a point cloud of surface points with normals and colours (``points``, ``normals``, ``colors``),
  the world points the space partition and the baseline work with;
- a triangle mesh (marching cubes), from which ``render_depth`` ray-casts depth images with
  Open3D's ``RaycastingScene`` (refinement checks, the DCRE metric).

Map directory layout of the ``scene`` section (``<map_dir>/scene/``)::

    mesh.ply      triangle mesh, binary PLY with vertex normals and colours, world frame, metres
    points.npz    points (P,3) float32, normals (P,3) float32, colors (P,3) uint8

The manifest summary (``manifest.json`` -> ``sections.scene``) records the format version, the
configuration, the source sequence (path or name) and the indices and ids of the frames fused, so
later stages (training) can reopen the mapping frames, plus counts and bounds.
"""

from __future__ import annotations

import logging
import os
import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import open3d as o3d
import open3d.core as o3c
from nr_reloc.progress import progress as progress_bar

from nr_reloc.camera import Intrinsics, pinhole_rays
from nr_reloc.config import Config, ConfigError, option
from nr_reloc.errors import NrRelocError
from nr_reloc.frame import Frame
from nr_reloc.geometry import invert
from nr_reloc.mapdir import MapDirectory, MapError

log = logging.getLogger(__name__)

SECTION = "scene"
SCENE_FORMAT_VERSION = 1
MESH_FILE = "mesh.ply"
POINTS_FILE = "points.npz"


class SceneModelError(NrRelocError, ValueError):
    """The frames given cannot make a scene model (e.g. none has valid depth and a pose)."""


@dataclass(frozen=True)
class SceneModelConfig(Config):
    """Settings of TSDF fusion (defaults suit indoor RGB-D sensors such as the Kinect of 7-Scenes)."""

    config_name = "scene"

    voxel_size_m: float = option(0.01, "TSDF voxel edge, metres: 1 cm resolves furniture edges while a room's surface "
                                 "stays at a few million points", gt=0)
    sdf_trunc_m: float = option(0.04, "truncation distance of the signed distance, metres (4 voxels): above the sensor's "
                                "depth noise, small enough that thin structures do not merge; at least one voxel", gt=0)
    depth_min_m: float = option(0.1, "depth below this is ignored (sensor near limit), metres", ge=0)
    depth_max_m: float = option(4.0, "depth beyond this is ignored, metres: Kinect-class noise grows with the square of "
                                "the distance", gt=0)
    frame_stride: int = option(2, "fuse every frame_stride-th frame: consecutive frames at 30 Hz overlap almost fully",
                               ge=1)
    block_resolution: int = option(8, "voxels per edge of one sparse block; 8 wraps the truncation band more tightly "
                                   "than Open3D's default 16 (less time and memory at equal quality)", ge=1)
    initial_block_count: int = option(1000, "initial capacity of the block hash map; it grows on demand, and every "
                                      "reserved block costs memory, so this stays modest", ge=1)
    min_weight: float = option(2.0, "extraction keeps surface voxels observed by more than this many frames (removes "
                               "one-off sensor noise)", ge=0)
    device: str = option("CPU:0", "Open3D device for fusion, e.g. CPU:0 or CUDA:0")

    def validate(self) -> None:
        if not self.depth_min_m < self.depth_max_m:
            raise ConfigError(f"need 0 <= depth_min_m < depth_max_m, got {self.depth_min_m} and {self.depth_max_m}")
        if self.sdf_trunc_m < self.voxel_size_m:
            raise ConfigError(f"sdf_trunc_m ({self.sdf_trunc_m}) must be at least one voxel ({self.voxel_size_m})")


def _frames_with_indices(frames: Iterable[Frame], stride: int) -> Iterable[tuple[int, Frame]]:
    """(position in ``frames``, frame) of every ``stride``-th frame; indexable inputs skip loading the rest."""
    if hasattr(frames, "__len__") and hasattr(frames, "__getitem__"):
        for i in range(0, len(frames), stride):  # type: ignore[arg-type]
            yield i, frames[i]  # type: ignore[index]
    else:
        for i, f in enumerate(frames):
            if i % stride == 0:
                yield i, f


def _source_of(frames: Any) -> str | None:
    for obj in (frames, getattr(frames, "base", None)):
        for attr in ("root", "path", "spec"):
            v = getattr(obj, attr, None)
            if v is not None:
                return os.fspath(v) if isinstance(v, (str, os.PathLike)) else str(v)
    return None


def _new_volume(cfg: SceneModelConfig, device: o3c.Device) -> o3d.t.geometry.VoxelBlockGrid:
    """An empty TSDF voxel block grid (tsdf, weight, colour in [0, 1]; float32) of ``cfg``'s voxel size."""
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=cfg.voxel_size_m,
        block_resolution=cfg.block_resolution,
        block_count=cfg.initial_block_count,
        device=device,
    )


def _depth_in_range(frame: Frame, cfg: SceneModelConfig) -> np.ndarray:
    """(H, W) float32 depth of a frame, metres, 0 outside [depth_min_m, depth_max_m].

    Raises:
        SceneModelError: colour and depth are not (H, W, 3) and (H, W).
    """
    depth = np.asarray(frame.depth, dtype=np.float32)
    if depth.ndim != 2 or frame.color.shape != depth.shape + (3,):
        raise SceneModelError(
            f"frame {frame.frame_id}: colour {frame.color.shape} and depth {depth.shape} do not match "
            "(expected (H, W, 3) and (H, W))"
        )
    return np.where((depth >= cfg.depth_min_m) & (depth <= cfg.depth_max_m), depth, 0.0).astype(np.float32)


def _o3d_intrinsics(intr: Intrinsics, cache: dict[Intrinsics, o3c.Tensor]) -> o3c.Tensor:
    """(3,3) float64 camera matrix of ``intr`` as Open3D's integration wants it, made once per camera
    (``cache`` keeps them, in the order first seen)."""
    if intr not in cache:
        # Open3D looks up the pixel of a projected voxel by truncating its coordinates; our
        # pixel centres sit at integer coordinates, so shifting the principal point by half a
        # pixel turns that into nearest-pixel lookup (measured: 5x smaller depth error).
        K_o3d = intr.K.copy()
        K_o3d[0, 2] += 0.5
        K_o3d[1, 2] += 0.5
        cache[intr] = o3c.Tensor(K_o3d, o3c.float64)
    return cache[intr]


def _integrate(vbg: o3d.t.geometry.VoxelBlockGrid, frame: Frame, depth: np.ndarray, K: o3c.Tensor, cfg: SceneModelConfig,
               device: o3c.Device) -> None:
    """Integrate one posed frame (depth (H, W) float32 metres, its colour (H, W, 3) uint8) into the volume."""
    # Open3D wants world-to-camera; depth and colour both float32 (colour in [0, 1]).
    trunc_mult = cfg.sdf_trunc_m / cfg.voxel_size_m
    extrinsic = o3c.Tensor(invert(np.asarray(frame.T_world_cam, dtype=np.float64)), o3c.float64)
    d_img = o3d.t.geometry.Image(o3c.Tensor(depth, device=device))
    c_img = o3d.t.geometry.Image(
        o3c.Tensor(np.ascontiguousarray(frame.color, dtype=np.float32) / np.float32(255.0), device=device)
    )
    blocks = vbg.compute_unique_block_coordinates(d_img, K, extrinsic, 1.0, cfg.depth_max_m, trunc_mult)
    vbg.integrate(blocks, d_img, c_img, K, K, extrinsic, 1.0, cfg.depth_max_m, trunc_mult)


def _surface(pcd: o3d.t.geometry.PointCloud, tmesh: o3d.t.geometry.TriangleMesh, min_weight: float,
             n_fused: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, o3d.geometry.TriangleMesh]:
    """The extracted surface as (P,3) float32 points and normals, (P,3) uint8 RGB colours and a
    legacy mesh with vertex normals.

    Raises:
        SceneModelError: the volume of ``n_fused`` frames holds no surface.
    """
    if pcd.point.positions.shape[0] == 0 or tmesh.vertex.positions.shape[0] == 0:
        raise SceneModelError(
            f"the fused volume of {n_fused} frames holds no surface with weight > {min_weight}: "
            "too few overlapping frames (lower min_weight) or depth outside the range"
        )
    points = pcd.point.positions.cpu().numpy().astype(np.float32)
    normals = pcd.point.normals.cpu().numpy().astype(np.float32)
    colors = np.clip(pcd.point.colors.cpu().numpy() * 255.0 + 0.5, 0, 255).astype(np.uint8)
    mesh = tmesh.cpu().to_legacy()
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return points, normals, colors, mesh


class SceneModel:
    """A fused scene: surface point cloud, mesh, bounds, and depth rendering.

    Attributes:
        points: (P, 3) float32 world-frame surface points, metres.
        normals: (P, 3) float32 unit normals (pointing to the observed side).
        colors: (P, 3) uint8 RGB.
        mesh: ``open3d.geometry.TriangleMesh`` in the world frame, with vertex normals and colours.
        bounds_min, bounds_max: (3,) float64 axis-aligned bounds of ``points``, metres.
        config: the SceneModelConfig used for fusion.
        info: provenance: ``source`` (sequence path or name, may be None), ``frame_indices``
            (positions in the source of the fused frames), ``frame_ids``, ``fuse_seconds``.
    """

    def __init__(
        self,
        points: np.ndarray,
        normals: np.ndarray,
        colors: np.ndarray,
        mesh: o3d.geometry.TriangleMesh,
        config: SceneModelConfig | None = None,
        info: dict[str, Any] | None = None,
    ):
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self.normals = np.ascontiguousarray(normals, dtype=np.float32)
        self.colors = np.ascontiguousarray(colors, dtype=np.uint8)
        n = len(self.points)
        if self.points.shape != (n, 3) or self.normals.shape != (n, 3) or self.colors.shape != (n, 3):
            raise SceneModelError(
                f"points, normals and colors must all be (P, 3); got {self.points.shape}, "
                f"{self.normals.shape}, {self.colors.shape}"
            )
        if n == 0:
            raise SceneModelError("a scene model needs at least one surface point")
        self.mesh = mesh
        self.config = config or SceneModelConfig()
        self.info = dict(info or {})
        self.bounds_min = self.points.min(axis=0).astype(np.float64)
        self.bounds_max = self.points.max(axis=0).astype(np.float64)
        self._raycaster: o3d.t.geometry.RaycastingScene | None = None

    # ------------------------------------------------------------------ fusion
    @classmethod
    def fuse(
        cls,
        frames: Iterable[Frame],
        config: SceneModelConfig | None = None,
        *,
        source: str | os.PathLike | None = None,
        frame_indices: Sequence[int] | None = None,
        progress: bool = True,
    ) -> "SceneModel":
        """Fuse posed RGB-D frames into a TSDF and extract the point cloud and mesh.

        Args:
            frames: a FrameSequence (indexable: only every ``config.frame_stride``-th frame is
                loaded) or any iterable of Frame. Depth (H, W) float32 metres, 0 = invalid;
                colour (H, W, 3) uint8 RGB of the same size; ``T_world_cam`` camera-to-world.
                Frames without a pose are skipped (and counted in ``info``).
            config: fusion settings (defaults: ``SceneModelConfig()``).
            source: the sequence's path or name, recorded for later stages; default: the
                ``root``/``path``/``spec`` attribute of ``frames`` (or of its ``base``) if present.
            frame_indices: for each element of ``frames``, its index in ``source``; default:
                ``frames.indices`` if present (SubSequence), else the positions in ``frames``.
            progress: report progress (a bar on a terminal, a few lines otherwise).
        Raises:
            SceneModelError: no frame had a pose and valid depth, or the volume has no surface.
        """
        cfg = config or SceneModelConfig()
        if frame_indices is None:
            frame_indices = getattr(frames, "indices", None)
        if frame_indices is not None:
            frame_indices = [int(i) for i in frame_indices]
        if source is None:
            source = _source_of(frames)
        device = o3c.Device(cfg.device)
        vbg = _new_volume(cfg, device)
        total = None
        if hasattr(frames, "__len__"):
            total = (len(frames) + cfg.frame_stride - 1) // cfg.frame_stride  # type: ignore[arg-type]
        t0 = time.perf_counter()
        fused_indices: list[int] = []
        fused_ids: list[str] = []
        n_no_pose = n_no_depth = 0
        K_cache: dict[Intrinsics, o3c.Tensor] = {}
        lenses: dict[Any, None] = {}  # distinct lens distortions removed from the fused frames, in order
        bar = progress_bar(_frames_with_indices(frames, cfg.frame_stride), total=total, desc="fusing TSDF", unit="frame",
                           enabled=progress)
        for pos, frame in bar:
            if frame.T_world_cam is None:
                n_no_pose += 1
                continue
            depth = _depth_in_range(frame, cfg)
            if not np.any(depth > 0):
                n_no_depth += 1
                continue
            lenses.setdefault(getattr(frame, "undistorted_from", None), None)
            _integrate(vbg, frame, depth, _o3d_intrinsics(frame.intrinsics, K_cache), cfg, device)
            idx = frame_indices[pos] if frame_indices is not None else pos
            fused_indices.append(int(idx))
            fused_ids.append(str(frame.frame_id))
        bar.close()
        if not fused_indices:
            raise SceneModelError(
                f"nothing to fuse: none of the frames given has both a pose and valid depth in "
                f"[{cfg.depth_min_m}, {cfg.depth_max_m}] m ({n_no_pose} without pose, {n_no_depth} without valid depth)"
            )
        pcd = vbg.extract_point_cloud(cfg.min_weight)
        tmesh = vbg.extract_triangle_mesh(cfg.min_weight)
        fuse_seconds = time.perf_counter() - t0
        points, normals, colors, mesh = _surface(pcd, tmesh, cfg.min_weight, len(fused_indices))
        info = {
            "source": None if source is None else os.fspath(source),
            "source_options": dict(getattr(frames, "open_options", None) or {}),
            "source_name": getattr(frames, "name", None),
            "frame_indices": fused_indices,
            "frame_ids": fused_ids,
            "frames_without_pose": n_no_pose,
            "frames_without_depth": n_no_depth,
            "fuse_seconds": fuse_seconds,
            # The camera of the mapping frames: relocalizing with another one is allowed (the method
            # works in metric camera coordinates) but worth a warning, so the map remembers it.
            "intrinsics": [dataclasses.asdict(k) for k in K_cache],
            # Likewise its lens: the distortion removed from the mapping images (None: they were pinhole).
            "distortions": [None if d is None else d.to_dict() for d in lenses],
        }
        log.info("fused %d frames in %.1f s: %d points, %d mesh vertices", len(fused_indices), fuse_seconds,
                 len(points), len(mesh.vertices))
        return cls(points, normals, colors, mesh, cfg, info)

    @property
    def mapping_intrinsics(self) -> list[Intrinsics]:
        """The distinct cameras of the fused mapping frames (empty for maps built before they were recorded)."""
        out = []
        for k in self.info.get("intrinsics") or []:
            try:
                out.append(Intrinsics(**k))
            except (TypeError, ValueError):
                continue  # a hand-edited manifest entry: nothing to compare against
        return out

    @property
    def mapping_distortions(self) -> list[Any]:
        """The distinct lens distortions removed from the fused mapping frames
        (:class:`nr_reloc.distortion.LensDistortion`, None for frames recorded as pinhole images);
        empty for maps built before they were recorded."""
        from nr_reloc.distortion import LensDistortion

        out: list[Any] = []
        for d in self.info.get("distortions") or []:
            try:
                out.append(None if d is None else LensDistortion.from_dict(d))
            except (KeyError, TypeError, ValueError):
                continue  # a hand-edited manifest entry: nothing to compare against
        return out

    # --------------------------------------------------------------- rendering
    @property
    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """The ray-casting acceleration structure of ``mesh``, built once on first use."""
        if self._raycaster is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(self.mesh))
            self._raycaster = scene
        return self._raycaster

    def render_depth(self, T_world_cam: np.ndarray, intrinsics: Intrinsics, pixels: np.ndarray | None = None) -> np.ndarray:
        """Depth image of the mesh seen from a camera (or its depth at some pixels).

        Args:
            T_world_cam: (4, 4) camera-to-world pose, metres.
            intrinsics: pinhole camera; sets the output size.
            pixels: (N, 2) integer pixel coordinates (u, v): cast only these rays (the values are
                those of the whole image at these pixels).
        Returns:
            (H, W) float32 z-depth in metres along the optical axis, 0 where no surface is hit;
            (N,) with ``pixels``.
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite (4, 4) matrix, got shape {T.shape}")
        rays = pinhole_rays(T, intrinsics, pixels)
        t_hit = self.raycasting_scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
        return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)

    # ----------------------------------------------------------------- storage
    def summary(self) -> dict[str, Any]:
        """The JSON-able manifest entry of this model."""
        return {
            "format_version": SCENE_FORMAT_VERSION,
            "files": {"mesh": MESH_FILE, "points": POINTS_FILE},
            "config": self.config.to_dict(),
            "source": self.info.get("source"),
            "source_name": self.info.get("source_name"),
            "source_options": dict(self.info.get("source_options") or {}),
            "frame_indices": list(self.info.get("frame_indices", [])),
            "frame_ids": list(self.info.get("frame_ids", [])),
            "n_frames_fused": len(self.info.get("frame_indices", [])),
            "intrinsics": list(self.info.get("intrinsics", [])),
            "distortions": list(self.info.get("distortions") or []),
            "fuse_seconds": self.info.get("fuse_seconds"),
            "n_points": int(len(self.points)),
            "n_mesh_vertices": int(len(self.mesh.vertices)),
            "n_mesh_triangles": int(len(self.mesh.triangles)),
            "bounds_min": self.bounds_min.tolist(),
            "bounds_max": self.bounds_max.tolist(),
        }

    def save(self, map_dir: MapDirectory) -> None:
        """Write ``<map_dir>/scene/{mesh.ply,points.npz}`` and the ``scene`` manifest section."""
        d = map_dir.section_dir(SECTION, create=True)
        np.savez(d / POINTS_FILE, points=self.points, normals=self.normals, colors=self.colors)
        mesh_path = d / MESH_FILE
        if not o3d.io.write_triangle_mesh(str(mesh_path), self.mesh, write_ascii=False, compressed=False):
            raise MapError(f"could not write the scene mesh to {mesh_path}")
        map_dir.set_section(SECTION, self.summary())

    @classmethod
    def load(cls, map_dir: MapDirectory | str | os.PathLike) -> "SceneModel":
        """Read the scene section of a map directory.

        Raises:
            MapError: the section or its files are missing, corrupt or of another format version.
        """
        if not isinstance(map_dir, MapDirectory):
            map_dir = MapDirectory(map_dir)
        summary = map_dir.section(SECTION)
        version = summary.get("format_version")
        if version != SCENE_FORMAT_VERSION:
            raise MapError(
                f"{map_dir.path}: scene section has format_version {version!r}; this nr_reloc reads {SCENE_FORMAT_VERSION}"
            )
        d = map_dir.section_dir(SECTION)
        files = summary.get("files", {})
        points_path = d / files.get("points", POINTS_FILE)
        mesh_path = d / files.get("mesh", MESH_FILE)
        for p in (points_path, mesh_path):
            if not p.is_file():
                raise MapError(f"scene file {p} is missing (rebuild the scene model of {map_dir.path})")
        try:
            with np.load(points_path, allow_pickle=False) as z:
                points, normals, colors = z["points"], z["normals"], z["colors"]
        except Exception as e:  # numpy raises many kinds for a corrupt archive
            raise MapError(f"scene file {points_path} is corrupt or not a scene point archive: {e}") from None
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(normals))):
            raise MapError(f"scene file {points_path}: points or normals hold non-finite values")
        mesh = o3d.io.read_triangle_mesh(str(mesh_path))
        if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
            raise MapError(f"scene mesh {mesh_path} is empty or unreadable")
        if not mesh.has_vertex_normals():
            mesh.compute_vertex_normals()
        try:
            cfg = SceneModelConfig.from_dict(summary.get("config"), where=f"{map_dir.path}/manifest.json: scene.config")
        except NrRelocError as e:
            raise MapError(str(e)) from None
        info = {k: summary.get(k) for k in ("source", "source_name", "source_options", "frame_indices", "frame_ids",
                                           "fuse_seconds", "intrinsics", "distortions")}
        try:
            return cls(points, normals, colors, mesh, cfg, info)
        except SceneModelError as e:
            raise MapError(f"scene file {points_path}: {e}") from None


__all__ = ["SceneModel", "SceneModelConfig", "SceneModelError"]
