"""Write small scenes in the exact RIO-10 layout, for tests and examples (no RIO-10 images needed).

:func:`write_rio10_scene` writes ``<root>/seqNN/seqNN_MM/frame-XXXXXX.{color.jpg,depth.png,
rendered.depth.png,pose.txt}``, ``<root>/intrinsics.txt`` and ``<root>/metadata.json`` (see
:mod:`nr_reloc.datasets.rio10`). Frames come from the caller (e.g. the synthetic room renderer) or,
generated: ``content="box"`` (default, fast, no Open3D) renders :func:`box_room_frames`, a textured
box-shaped room rendered analytically along a smooth seeded trajectory, so depth of different
frames is geometrically consistent; ``content="synthetic"`` renders the procedural furnished room of
:mod:`nr_reloc.datasets.synthetic`: the mapped room in the train sequence ``_01`` and the changed
room (moved/removed/added objects, a person) in the val and test sequences, as in RIO-10.

Conventions copied from RIO-10: portrait images (540x960 at ``scale=1``; tests use a smaller
``scale``), uint16 millimetre depth, camera-to-world pose files, ``INF`` pose files for frames
without ground truth, and test sequences (``_03`` on) without pose files.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from nr_reloc.camera import Intrinsics
from nr_reloc.datasets.imageio import metres_to_depth_raw, write_color, write_depth_raw, write_pose_matrix
from nr_reloc.frame import Frame
from nr_reloc.geometry import se3_exp

#: RIO-10 seq01_01 intrinsics for the full 540x960 portrait image.
RIO10_FULL_INTRINSICS = Intrinsics(756.026, 756.832, 270.419, 492.889, 540, 960)
ROOM_MIN = np.array([-2.0, -1.5, -2.5])
ROOM_MAX = np.array([2.0, 1.2, 3.0])


def rio10_intrinsics(scale: float = 1.0) -> Intrinsics:
    """RIO-10-like portrait intrinsics, scaled (``scale=0.2`` gives 108x192)."""
    return RIO10_FULL_INTRINSICS if scale == 1.0 else RIO10_FULL_INTRINSICS.scaled(scale)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (x right, y down, z forward) at ``eye`` looking at ``target``, world up = -y."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, -1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def render_box_room(T_world_cam: np.ndarray, intr: Intrinsics, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Render the inside of the textured box room: (H, W, 3) uint8 RGB and (H, W) float32 depth (m)."""
    h, w = intr.height, intr.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    d = d_cam @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d > 0, (ROOM_MAX - o) / d, np.where(d < 0, (ROOM_MIN - o) / d, np.inf))
    axis = np.argmin(t_axes, axis=-1)
    t = np.take_along_axis(t_axes, axis[..., None], -1)[..., 0]  # z_cam = 1, so t is the depth
    hit = o + t[..., None] * d
    # Checkerboard of 0.25 m cells, one hue per wall, plus a seeded per-cell tint: textured enough for
    # feature matching and distinct per wall.
    rng = np.random.default_rng(seed)
    palette = rng.integers(40, 216, size=(6, 3)).astype(np.float64)
    tint = rng.integers(-35, 36, size=(64, 3)).astype(np.float64)
    cells = np.floor(hit / 0.25).astype(np.int64)
    checker = (cells.sum(-1) & 1).astype(np.float64)
    wall = axis * 2 + (np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0)
    cell_hash = (cells[..., 0] * 73856093 ^ cells[..., 1] * 19349663 ^ cells[..., 2] * 83492791) & 63
    rgb = palette[wall] * (0.65 + 0.35 * checker[..., None]) + tint[cell_hash]
    return np.clip(rgb, 0, 255).astype(np.uint8), t.astype(np.float32)


def box_room_frames(n_frames: int, intr: Intrinsics, seed: int = 0, name: str = "frame") -> list[Frame]:
    """``n_frames`` frames of the box room along a smooth seeded trajectory (30 Hz timestamps)."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi)
    frames = []
    for i in range(n_frames):
        a = phase + 0.04 * i
        eye = np.array([0.6 * np.cos(a), -0.1 + 0.1 * np.sin(2 * a), 0.5 * np.sin(a)])
        target = eye + np.array([np.sin(a + 0.5), 0.15, np.cos(a + 0.5)])
        T = _look_at(eye, target) @ se3_exp(np.r_[0, 0, 0, 0, 0, 0.05 * np.sin(a)])
        color, depth = render_box_room(T, intr, seed)
        frames.append(Frame(color, depth, intr, T, f"{name}-{i:06d}", i / 30.0))
    return frames


def synthetic_room_frames(names: Sequence[str], n_frames: int, intr: Intrinsics, seed: int = 0) -> dict[str, list[Frame]]:
    """Frames of the synthetic furnished room: the first name gets the mapped room along the mapping
    loop, the others the changed room along the query loop (each test sequence starting further on)."""
    from nr_reloc.datasets.synthetic import SyntheticRoom

    room = SyntheticRoom(seed)
    out = {}
    for k, nm in enumerate(names):
        changed = k > 0
        poses = room.trajectory(n_frames, query=changed)
        poses = np.roll(poses, -(k - 1) * max(1, n_frames // 4), axis=0) if k > 1 else poses
        out[nm] = [room.render_frame(T, intr, changed, frame_id=f"{nm}/frame-{i:06d}", timestamp=i / 30.0) for i, T in enumerate(poses)]
    return out


def write_rio10_sequence(
    seq_dir: str | os.PathLike,
    frames: Iterable[Frame],
    write_poses: bool = True,
    inf_pose_frames: Sequence[int] = (),
    rendered_depth: Sequence[np.ndarray] | None = None,
    jpeg_quality: int = 95,
) -> Path:
    """Write frames as ``frame-XXXXXX.*`` files of one RIO-10 sequence directory.

    Args:
        frames: colour/depth/pose to write (depth rounded to mm; poses written as given).
        write_poses: False for a test sequence (no pose files at all).
        inf_pose_frames: positions whose pose file holds INF (no valid ground truth).
        rendered_depth: per-frame (H, W) metres for ``rendered.depth.png``; the sensor depth when None.
    """
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    inf = set(int(i) for i in inf_pose_frames)
    for i, f in enumerate(frames):
        stem = seq_dir / f"frame-{i:06d}"
        write_color(f"{stem}.color.jpg", f.color, jpeg_quality)
        write_depth_raw(f"{stem}.depth.png", metres_to_depth_raw(f.depth))
        rd = f.depth if rendered_depth is None else rendered_depth[i]
        write_depth_raw(f"{stem}.rendered.depth.png", metres_to_depth_raw(rd))
        if write_poses:
            write_pose_matrix(f"{stem}.pose.txt", None if i in inf else f.T_world_cam)
    return seq_dir


def write_rio10_scene(
    root: str | os.PathLike,
    scene: int = 1,
    n_frames: int = 6,
    scale: float = 0.2,
    n_test_sequences: int = 1,
    inf_pose_frames: Sequence[int] = (2,),
    frames: Mapping[str, Sequence[Frame]] | None = None,
    seed: int = 0,
    content: str = "box",
) -> Path:
    """Write one RIO-10-layout scene: ``seqNN_01`` (train), ``seqNN_02`` (val), ``seqNN_03``... (test).

    Args:
        root: dataset root (created); an existing intrinsics.txt / metadata.json there is extended.
        scene: scene number NN.
        n_frames: frames per generated sequence.
        scale: image scale relative to RIO-10's 540x960 portrait (0.2 -> 108x192).
        n_test_sequences: how many test sequences (written without pose files).
        inf_pose_frames: positions whose pose file holds INF in the train and val sequences.
        frames: optional ``{"seqNN_MM": frames}`` to write instead of the generated box room; its
            keys then define the sequences (``_01`` train, ``_02`` val, others test).
        seed: seed of the generated trajectories and textures (or of the synthetic room).
        content: ``"box"`` or ``"synthetic"`` (see the module docstring); ignored with ``frames``.
    Returns:
        ``root``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    sname = f"seq{scene:02d}"
    if frames is None:
        intr = rio10_intrinsics(scale)
        names = [f"{sname}_{m:02d}" for m in range(1, 3 + n_test_sequences)]
        if content == "box":
            frames = {nm: box_room_frames(n_frames, intr, seed=seed * 1000 + k) for k, nm in enumerate(names)}
        elif content == "synthetic":
            frames = synthetic_room_frames(names, n_frames, intr, seed)
        else:
            raise ValueError(f"content must be 'box' or 'synthetic', got {content!r}")
    names = sorted(frames)
    for nm in names:
        is_test = not nm.endswith(("_01", "_02"))
        write_rio10_sequence(root / sname / nm, frames[nm], write_poses=not is_test, inf_pose_frames=() if is_test else inf_pose_frames)

    intr_file = root / "intrinsics.txt"
    table = {}
    if intr_file.exists():
        for line in intr_file.read_text().splitlines():
            if line.split():
                table[line.split()[0]] = line.strip()
    for nm in names:
        k = frames[nm][0].intrinsics
        table[nm] = f"{nm} {k.fx:.6f} {k.fy:.6f} {k.cx:.6f} {k.cy:.6f}"
    intr_file.write_text("\n".join(table[k] for k in sorted(table)) + "\n")

    meta_file = root / "metadata.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else []
    meta = [m for m in meta if not str(m.get("train", "")).startswith(sname + "_")]
    meta.append({"train": f"{sname}_01", "val": f"{sname}_02", "test": [n for n in names if not n.endswith(("_01", "_02"))]})
    meta.sort(key=lambda m: m["train"])
    meta_file.write_text(json.dumps(meta, indent=2) + "\n")
    return root
