"""Textured primitive objects and their exact ray casting: what the synthetic room and the pasted
occluders are made of.

An object (:class:`RoomObject`) is a few primitives (:class:`Part`: boxes, cylinders, ellipsoids) in
object coordinates, placed by a rigid pose, with one procedural :class:`Texture` (checker, stripes,
bricks, rings, waves, marble) evaluated at the ray hit point *in object coordinates*, so a surface
point has the same colour from every view. :class:`RayScene` casts rays against a set of objects
with Open3D's ``RaycastingScene`` (vectorized over rays) and returns depth, shaded colour and which
object each ray hit.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import open3d as o3d
import open3d.core as o3c

from nr_reloc.geometry import invert

_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


# ----------------------------------------------------------------------------------------- textures
TEXTURE_KINDS = ("checker", "stripes", "bricks", "rings", "waves", "marble")


@dataclass(frozen=True)
class Texture:
    """A two-colour procedural pattern in object coordinates.

    Attributes:
        kind: one of TEXTURE_KINDS.
        color_a, color_b: RGB in [0, 255].
        scale_m: pattern period in metres.
        axis: coordinate axis (0, 1, 2) stripes run across / rings run around.
        phase: (3,) offsets in metres, so patterns do not line up with object faces.
    """

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale_m: float
    axis: int = 0
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def blend(self, p: np.ndarray) -> np.ndarray:
        """Mixing weight in [0, 1] of ``color_b`` at object-frame points ``p`` (N, 3) metres."""
        q = (np.asarray(p, np.float32) + np.asarray(self.phase, np.float32)) * np.float32(1.0 / self.scale_m)
        if self.kind == "checker":
            return (np.floor(q).sum(axis=1) % 2).astype(np.float32)
        if self.kind == "stripes":
            return (np.floor(q[:, self.axis]) % 2).astype(np.float32)
        if self.kind == "bricks":
            row = np.floor(q[:, 2] * 2.0)
            shift = (row % 2) * 0.5
            along = q[:, 0] + q[:, 1] + shift
            mortar = (np.abs(q[:, 2] * 2.0 - np.round(q[:, 2] * 2.0)) < 0.08) | (np.abs(along - np.round(along)) < 0.04)
            return mortar.astype(np.float32)
        if self.kind == "rings":
            a, b = [i for i in range(3) if i != self.axis]
            r = np.hypot(q[:, a], q[:, b]) + 0.3 * q[:, self.axis]
            return (0.5 + 0.5 * np.sin(2 * np.pi * r)).astype(np.float32)
        if self.kind == "waves":
            s = np.sin(2 * np.pi * q[:, 0]) + np.sin(2 * np.pi * q[:, 1] + 1.3) + np.sin(2 * np.pi * q[:, 2] + 2.1)
            return (0.5 + s / 6.0).astype(np.float32)
        if self.kind == "marble":
            t = q.sum(axis=1) + 1.5 * np.sin(2 * np.pi * 0.7 * q[:, self.axis])
            return (0.5 + 0.5 * np.sin(2 * np.pi * t)).astype(np.float32)
        raise ValueError(f"unknown texture kind {self.kind!r}; expected one of {TEXTURE_KINDS}")

    def colors(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) float32 RGB in [0, 255] at object-frame points ``p`` (N, 3)."""
        t = self.blend(p)[:, None]
        return (1.0 - t) * np.asarray(self.color_a, np.float32) + t * np.asarray(self.color_b, np.float32)


def random_texture(rng: np.random.Generator, kinds: Sequence[str] = TEXTURE_KINDS, scale: tuple[float, float] = (0.05, 0.25),
                   saturation: tuple[float, float] = (0.35, 0.95), value: tuple[float, float] = (0.35, 0.95)) -> Texture:
    """A texture with a random hue pair, pattern kind and period."""
    h = rng.uniform()
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    a = np.array(colorsys.hsv_to_rgb(h, s, v)) * 255
    h2 = (h + rng.uniform(0.08, 0.5)) % 1.0
    v2 = np.clip(v + rng.choice([-1, 1]) * rng.uniform(0.2, 0.45), 0.1, 1.0)
    b = np.array(colorsys.hsv_to_rgb(h2, rng.uniform(*saturation), v2)) * 255
    return Texture(
        kind=str(rng.choice(list(kinds))),
        color_a=tuple(float(x) for x in a),
        color_b=tuple(float(x) for x in b),
        scale_m=float(rng.uniform(*scale)),
        axis=int(rng.integers(3)),
        phase=tuple(float(x) for x in rng.uniform(0, 1, 3)),
    )


# --------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Part:
    """One primitive of an object, in object coordinates.

    Attributes:
        shape: ``"box"`` (full extents ``size``), ``"cylinder"`` (diameter size[0], axis z,
            height size[2]) or ``"ellipsoid"`` (diameters ``size``).
        size: (3,) metres.
        center: (3,) metres, centre of the primitive in the object frame.
    """

    shape: str
    size: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def mesh(self) -> o3d.geometry.TriangleMesh:
        sx, sy, sz = self.size
        if self.shape == "box":
            m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
            m.translate((-sx / 2, -sy / 2, -sz / 2))
        elif self.shape == "cylinder":
            m = o3d.geometry.TriangleMesh.create_cylinder(radius=sx / 2, height=sz, resolution=32, split=1)
        elif self.shape == "ellipsoid":
            m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=16)
            v = np.asarray(m.vertices) * (np.array(self.size) / 2)
            m.vertices = o3d.utility.Vector3dVector(v)
        else:
            raise ValueError(f"unknown part shape {self.shape!r}")
        m.translate(self.center)
        return m

    def scaled(self, s: float) -> "Part":
        return Part(self.shape, tuple(x * s for x in self.size), tuple(x * s for x in self.center))


@dataclass(frozen=True)
class RoomObject:
    """A textured object: primitives in object coordinates placed by ``T_world_obj`` (4, 4)."""

    name: str
    parts: tuple[Part, ...]
    T_world_obj: np.ndarray
    texture: Texture

    def triangles(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """World-frame (vertices (V, 3) float32, triangles (T, 3) uint32) per part."""
        out = []
        for part in self.parts:
            m = part.mesh()
            m.transform(self.T_world_obj)
            out.append((np.asarray(m.vertices, np.float32), np.asarray(m.triangles, np.uint32)))
        return out


def person_parts(height: float = 1.7) -> tuple[Part, ...]:
    """A standing person-like figure of ``height`` metres; frame: origin at the floor between the
    feet, z up, facing -y."""
    s = height / 1.7
    return tuple(p.scaled(s) for p in (
        Part("ellipsoid", (0.16, 0.18, 0.85), (-0.11, 0, 0.43)),   # legs
        Part("ellipsoid", (0.16, 0.18, 0.85), (0.11, 0, 0.43)),
        Part("ellipsoid", (0.46, 0.26, 0.65), (0, 0, 1.12)),       # torso
        Part("ellipsoid", (0.12, 0.12, 0.62), (-0.29, 0, 1.1)),    # arms
        Part("ellipsoid", (0.12, 0.12, 0.62), (0.29, 0, 1.1)),
        Part("ellipsoid", (0.2, 0.23, 0.25), (0, 0, 1.57)),        # head
    ))


def _rigid(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) applied to (N, 3) float32 points, as broadcasts (a BLAS matmul with an inner size
    of 3 is many times slower here)."""
    R = T[:3, :3].astype(np.float32)
    return p[:, :1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2] + T[:3, 3].astype(np.float32)


class RayScene:
    """An Open3D RaycastingScene over a list of objects, mapping hits back to object keys."""

    def __init__(self, objects: Sequence[RoomObject], keys: Sequence[int]):
        self.objects = list(objects)
        self.keys = np.asarray(keys, dtype=np.int32)
        self.scene = o3d.t.geometry.RaycastingScene()
        geom_to_obj = []
        for i, obj in enumerate(self.objects):
            for verts, tris in obj.triangles():
                gid = self.scene.add_triangles(o3c.Tensor(verts), o3c.Tensor(tris))
                if gid != len(geom_to_obj):
                    raise RuntimeError("unexpected Open3D geometry id order")
                geom_to_obj.append(i)
        self.geom_to_obj = np.asarray(geom_to_obj, dtype=np.int32)
        self.T_obj_world = [invert(o.T_world_obj) for o in self.objects]

    def cast(self, rays: np.ndarray, light_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast (N, 6) rays (z-unit directions in the camera).

        Returns:
            t (N,) float32 ray parameter (= z-depth; 0 = miss), colour (N, 3) uint8, object key (N,)
            int32 (-1 = miss).
        """
        out = self.scene.cast_rays(o3c.Tensor(np.ascontiguousarray(rays, dtype=np.float32)))
        gid = out["geometry_ids"].numpy()
        t = out["t_hit"].numpy()
        hit = (gid != _INVALID) & np.isfinite(t)
        obj = np.full(len(rays), -1, dtype=np.int32)
        obj[hit] = self.geom_to_obj[gid[hit]]
        idx = np.flatnonzero(hit)
        pts = rays[idx, :3] + rays[idx, 3:] * t[idx, None]
        # Group hit pixels by object once, then texture each object's contiguous run.
        order = np.argsort(obj[idx], kind="stable")
        bounds = np.searchsorted(obj[idx][order], np.arange(len(self.objects) + 1))
        n = out["primitive_normals"].numpy()[idx]
        shade = 0.55 + 0.45 * np.abs(n[:, 0] * light_dir[0] + n[:, 1] * light_dir[1] + n[:, 2] * light_dir[2])
        color = np.zeros((len(rays), 3), dtype=np.uint8)
        col_hit = np.empty((len(idx), 3), dtype=np.float32)
        for i, o in enumerate(self.objects):
            sel = order[bounds[i]:bounds[i + 1]]
            if sel.size == 0:
                continue
            col_hit[sel] = o.texture.colors(_rigid(self.T_obj_world[i], pts[sel]))
        color[idx] = np.clip(col_hit * shade[:, None] + 0.5, 0, 255).astype(np.uint8)
        keys = np.full(len(rays), -1, dtype=np.int32)
        keys[idx] = self.keys[obj[idx]]
        depth = np.zeros(len(rays), dtype=np.float32)
        depth[idx] = t[idx]
        return depth, color, keys


__all__ = ["TEXTURE_KINDS", "Part", "RayScene", "RoomObject", "Texture", "person_parts", "random_texture"]
