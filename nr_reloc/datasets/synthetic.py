"""Procedural indoor scenes for tests, the demo, and dynamic-scene ground truth.

:class:`SyntheticRoom` builds a room (floor, four walls, optional ceiling, a table with a vase,
furniture-like boxes, shelves, sofas, cylinders and lamps along the walls) from a seed. Every object
carries a procedural texture (checker, stripes, bricks, rings, waves, marble) evaluated at the ray
hit point *in object coordinates*, so a surface point has the same colour from every view and
objects differ in colour and pattern: colour is informative, as on a real room.

The room exists in two states: the mapped room and a *changed* room (one object removed, one moved
to another place, two added, the vase shifted on the table, and a person-sized figure standing
in the room). Rendering the changed room also yields ``changed_mask``: the pixels whose visible
surface is not the surface the mapped room shows there.

Rendering is exact ray casting with Open3D's ``RaycastingScene`` (vectorized over pixels); depth
is z-depth in metres, colour gets a view-independent Lambertian shading.

:func:`paste_occluders` adds textured 3-D shapes (boxes, ellipsoids, person-like figures) in front
of the camera of any RGB-D frame, with correct depth ordering, covering a requested fraction of the
frame's valid pixels: the dynamic-robustness benchmark on real query frames.

World frame of the room: z up, origin at the centre of the floor, metres.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import open3d as o3d
import open3d.core as o3c

from nr_reloc.camera import Intrinsics
from nr_reloc.datasets.frame import DatasetError, Frame
from nr_reloc.geometry import look_at, invert
from nr_reloc.scene import pinhole_rays

SYNTHETIC_FPS = 30.0
_INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass
class MaskedFrame(Frame):
    """A Frame with a per-pixel mask of what changed since mapping.

    Attributes:
        changed_mask: (H, W) bool, True where the visible surface differs from the mapped scene
            (moved, removed or added objects, occluders).
    """

    changed_mask: np.ndarray

    def __post_init__(self) -> None:
        self.changed_mask = np.asarray(self.changed_mask, dtype=bool)
        if self.changed_mask.shape != self.depth.shape:
            raise ValueError(f"changed_mask {self.changed_mask.shape} does not match depth {self.depth.shape}")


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


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = (x, y, z)
    return T




def _furniture(kind: str, width: float, depth: float, rng: np.random.Generator) -> tuple[Part, ...]:
    """Parts of a furniture piece; object frame: origin at the floor under its centre, x along the
    wall, +y towards the wall, z up."""
    if kind == "cabinet":
        h = rng.uniform(1.2, 1.9)
        return (Part("box", (width, depth, h), (0, 0, h / 2)),)
    if kind == "low_box":
        h = rng.uniform(0.4, 0.9)
        r = rng.uniform(0.12, 0.2)
        return (Part("box", (width, depth, h), (0, 0, h / 2)),
                Part("ellipsoid", (2 * r, 2 * r, 1.6 * r), (rng.uniform(-0.2, 0.2) * width, 0, h + 0.8 * r)))
    if kind == "shelf":
        h = rng.uniform(1.0, 1.8)
        t = 0.03
        parts = [Part("box", (t, depth, h), (-width / 2 + t / 2, 0, h / 2)),
                 Part("box", (t, depth, h), (width / 2 - t / 2, 0, h / 2)),
                 Part("box", (width, t, h), (0, depth / 2 - t / 2, h / 2))]
        n = int(rng.integers(3, 6))
        for z in np.linspace(0.05, h - t / 2, n):
            parts.append(Part("box", (width - 2 * t, depth - t, t), (0, -t / 2, float(z))))
        return tuple(parts)
    if kind == "cylinder":
        r = min(width, depth) / 2 * rng.uniform(0.6, 0.95)
        h = rng.uniform(0.4, 1.2)
        return (Part("cylinder", (2 * r, 2 * r, h), (0, 0, h / 2)),)
    if kind == "sofa":
        hs, hb = 0.45, rng.uniform(0.35, 0.55)
        return (Part("box", (width, depth, hs), (0, 0, hs / 2)),
                Part("box", (width, 0.15, hb), (0, depth / 2 - 0.075, hs + hb / 2)),
                Part("box", (0.12, depth, 0.2), (-width / 2 + 0.06, 0, hs + 0.1)),
                Part("box", (0.12, depth, 0.2), (width / 2 - 0.06, 0, hs + 0.1)))
    if kind == "lamp":
        h = rng.uniform(1.3, 1.7)
        return (Part("cylinder", (0.3, 0.3, 0.03), (0, 0, 0.015)),
                Part("cylinder", (0.04, 0.04, h), (0, 0, h / 2)),
                Part("ellipsoid", (0.4, 0.4, 0.3), (0, 0, h + 0.1)))
    raise ValueError(f"unknown furniture kind {kind!r}")


FURNITURE_KINDS = ("cabinet", "low_box", "shelf", "cylinder", "sofa", "lamp")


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


@dataclass(frozen=True)
class _Slot:
    x: float
    y: float
    yaw: float  # object +y (its back) towards the wall
    width: float
    depth: float


def _rigid(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) applied to (N, 3) float32 points, as broadcasts (a BLAS matmul with an inner size
    of 3 is many times slower here)."""
    R = T[:3, :3].astype(np.float32)
    return p[:, :1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2] + T[:3, 3].astype(np.float32)


class _RayScene:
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


# ------------------------------------------------------------------------------------------ rooms
def synthetic_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """Kinect-like pinhole intrinsics (fx = fy = 585 at 640 px wide) for an image of the given size."""
    f = 585.0 * width / 640.0
    return Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


class SyntheticRoom:
    """A procedural textured room and its changed version, from a seed.

    Args:
        seed: every random choice (layout, sizes, textures, changes) derives from it.
        size: (3,) room extent (x, y, z) in metres; floor at z = 0, centred on the origin.
        ceiling: whether the room has a ceiling (without one, upward rays miss: depth 0).
    Attributes:
        objects: mapped-room objects; ``changed_objects``: the changed room. Objects present in
        both with the same pose share their key; moved or added objects get new keys.
        person_position: (3,) floor point of the person-sized figure in the changed room.
    """

    def __init__(self, seed: int = 0, size: tuple[float, float, float] = (4.4, 3.6, 2.6), ceiling: bool = True):
        self.seed = int(seed)
        self.size = tuple(float(s) for s in size)
        self.ceiling = bool(ceiling)
        rng = np.random.default_rng([self.seed, 0x5EED])
        lx, ly, lz = self.size
        if lx < 3.5 or ly < 3.0 or lz < 2.2:
            raise ValueError(f"room size {self.size} too small: need at least 3.5 x 3.0 x 2.2 m")
        self.light_dir = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
        objs: list[RoomObject] = []
        t = 0.1
        objs.append(RoomObject("floor", (Part("box", (lx + 2 * t, ly + 2 * t, t), (0, 0, -t / 2)),), np.eye(4),
                               random_texture(rng, ("checker", "marble", "bricks"), (0.25, 0.5))))
        walls = [("wall_x+", (t, ly, lz), (lx / 2 + t / 2, 0, lz / 2)), ("wall_x-", (t, ly, lz), (-lx / 2 - t / 2, 0, lz / 2)),
                 ("wall_y+", (lx, t, lz), (0, ly / 2 + t / 2, lz / 2)), ("wall_y-", (lx, t, lz), (0, -ly / 2 - t / 2, lz / 2))]
        for (name, sz, c), kind in zip(walls, rng.permutation(["stripes", "bricks", "waves", "marble"])):
            objs.append(RoomObject(name, (Part("box", sz, c),), np.eye(4), random_texture(rng, (str(kind),), (0.12, 0.4),
                                                                                      value=(0.55, 0.95))))
        if self.ceiling:
            objs.append(RoomObject("ceiling", (Part("box", (lx + 2 * t, ly + 2 * t, t), (0, 0, lz + t / 2)),), np.eye(4),
                                   random_texture(rng, ("waves",), (0.4, 0.8), saturation=(0.05, 0.2), value=(0.8, 0.95))))
        # Table with a vase in the middle; cameras pass above and around it.
        tw, td, th = rng.uniform(0.6, 0.75), rng.uniform(0.4, 0.5), rng.uniform(0.7, 0.8)
        legs = tuple(Part("box", (0.05, 0.05, th - 0.04), (sx * (tw / 2 - 0.05), sy * (td / 2 - 0.05), (th - 0.04) / 2))
                     for sx in (-1, 1) for sy in (-1, 1))
        objs.append(RoomObject("table", (Part("box", (tw, td, 0.04), (0, 0, th - 0.02)),) + legs,
                               _pose(0, 0, 0, rng.uniform(-0.3, 0.3)), random_texture(rng, ("rings", "marble"), (0.05, 0.12))))
        vase = (Part("cylinder", (0.09, 0.09, 0.2), (0, 0, 0.1)), Part("ellipsoid", (0.13, 0.13, 0.1), (0, 0, 0.2)))
        vase_xy = rng.uniform(-0.12, 0.12, 2)
        vase_tex = random_texture(rng, ("stripes", "checker"), (0.03, 0.06))
        objs.append(RoomObject("vase", vase, _pose(*vase_xy, th), vase_tex))
        # Furniture along the walls, in slots that never overlap each other or the camera paths.
        slots = ([_Slot(x, ly / 2 - 0.3, 0.0, 0.9, 0.55) for x in (-1.3, 0.0, 1.3)]
                 + [_Slot(x, -ly / 2 + 0.3, np.pi, 0.9, 0.55) for x in (-1.3, 0.0, 1.3)]
                 + [_Slot(lx / 2 - 0.3, y, -np.pi / 2, 0.7, 0.55) for y in (-0.8, 0.8)]
                 + [_Slot(-lx / 2 + 0.3, y, np.pi / 2, 0.7, 0.55) for y in (-0.8, 0.8)])
        order = rng.permutation(len(slots))
        n_static = 6  # of 10 slots: the changed room needs 4 free ones (moved, 2 added, the person)
        used, free = [int(i) for i in order[:n_static]], [int(i) for i in order[n_static:]]
        furniture = []
        for k, si in enumerate(used):
            furniture.append(self._place(rng, slots[si], f"furniture{k}"))
        objs.extend(furniture)
        self.objects: list[RoomObject] = objs
        self.keys = list(range(len(objs)))

        # The changed room.
        nk = len(objs)
        changed = [o for o in objs if not o.name.startswith("furniture") and o.name != "vase"]
        ckeys = [self.keys[i] for i, o in enumerate(objs) if not o.name.startswith("furniture") and o.name != "vase"]
        fidx = [i for i, o in enumerate(objs) if o.name.startswith("furniture")]
        pick = rng.permutation(len(fidx))
        removed, moved = fidx[pick[0]], fidx[pick[1]]
        for i in fidx:
            if i not in (removed, moved):
                changed.append(objs[i])
                ckeys.append(self.keys[i])
        mo = objs[moved]
        dest = slots[free[0]]
        changed.append(RoomObject(mo.name + "_moved", mo.parts, _pose(dest.x, dest.y, 0, dest.yaw + rng.uniform(-0.2, 0.2)),
                                  mo.texture))
        ckeys.append(nk)
        for j, si in enumerate(free[1:3]):
            changed.append(self._place(rng, slots[si], f"added{j}"))
            ckeys.append(nk + 1 + j)
        shift = rng.uniform(0.08, 0.12) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        changed.append(RoomObject("vase_moved", vase, _pose(*(vase_xy + shift), th), vase_tex))
        ckeys.append(nk + 3)
        # The person stands in the last free wall slot, facing the room (object -y).
        ps = slots[free[3]]
        self.person_position = np.array([ps.x, ps.y, 0.0])
        person_yaw = ps.yaw + rng.uniform(-0.4, 0.4)
        changed.append(RoomObject("person", person_parts(rng.uniform(1.6, 1.85)),
                                  _pose(*self.person_position, yaw=person_yaw),
                                  random_texture(rng, ("stripes", "checker", "waves"), (0.05, 0.15))))
        ckeys.append(nk + 4)
        self.changed_objects: list[RoomObject] = changed
        self.changed_keys = ckeys
        self.removed = [objs[removed].name]
        self.moved = [mo.name, "vase"]
        self.added = [o.name for o in changed if o.name.startswith("added")] + ["person"]
        self._scenes: dict[bool, _RayScene] = {}

    @staticmethod
    def _place(rng: np.random.Generator, slot: _Slot, name: str) -> RoomObject:
        kind = str(rng.choice(FURNITURE_KINDS))
        width = slot.width * rng.uniform(0.7, 1.0)
        depth = slot.depth * rng.uniform(0.6, 1.0)
        if kind == "lamp":
            width = depth = 0.4
        parts = _furniture(kind, width, depth, rng)
        # Push the piece back against the wall.
        back = slot.depth / 2 - depth / 2
        c, s = np.cos(slot.yaw), np.sin(slot.yaw)
        T = _pose(slot.x - s * back, slot.y + c * back, 0.0, slot.yaw)
        return RoomObject(name, parts, T, random_texture(rng))

    def _scene(self, changed: bool) -> _RayScene:
        if changed not in self._scenes:
            if changed:
                self._scenes[changed] = _RayScene(self.changed_objects, self.changed_keys)
            else:
                self._scenes[changed] = _RayScene(self.objects, self.keys)
        return self._scenes[changed]

    def render_full(self, T_world_cam: np.ndarray, intrinsics: Intrinsics, changed: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render colour (H, W, 3) uint8 RGB, depth (H, W) float32 metres (0 = no hit) and object keys
        (H, W) int32 (-1 = no hit) at camera-to-world pose ``T_world_cam``."""
        h, w = intrinsics.height, intrinsics.width
        rays = pinhole_rays(T_world_cam, intrinsics).reshape(-1, 6)
        depth, color, keys = self._scene(changed).cast(rays, self.light_dir)
        return color.reshape(h, w, 3), depth.reshape(h, w), keys.reshape(h, w)

    def render(self, T_world_cam: np.ndarray, intrinsics: Intrinsics, changed: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(colour (H, W, 3) uint8 RGB, depth (H, W) float32 metres) of the mapped or changed room."""
        color, depth, _ = self.render_full(T_world_cam, intrinsics, changed)
        return color, depth

    def changed_mask(self, T_world_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
        """(H, W) bool: pixels whose visible surface in the changed room is not the mapped room's."""
        _, _, k0 = self.render_full(T_world_cam, intrinsics, False)
        _, _, k1 = self.render_full(T_world_cam, intrinsics, True)
        return k0 != k1

    def render_frame(self, T_world_cam: np.ndarray, intrinsics: Intrinsics, changed: bool = False,
                     frame_id: str = "synthetic", timestamp: float = 0.0) -> Frame:
        """A Frame of the mapped room, or a MaskedFrame of the changed room (with ``changed_mask``)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        color, depth, keys = self.render_full(T, intrinsics, changed)
        if not changed:
            return Frame(color, depth, intrinsics, T.copy(), frame_id, float(timestamp))
        _, _, k0 = self.render_full(T, intrinsics, False)
        return MaskedFrame(color, depth, intrinsics, T.copy(), frame_id, float(timestamp), changed_mask=keys != k0)

    def trajectory(self, n: int, query: bool = False) -> np.ndarray:
        """(n, 4, 4) camera-to-world poses along a smooth closed loop around the table, looking
        across the room. ``query=True`` gives a nearby but different loop (smaller, higher, shifted
        in phase and gaze), as a relocalization query path."""
        if n < 1:
            raise ValueError(f"need at least one frame, got n={n}")
        lx, ly, lz = self.size
        rng = np.random.default_rng([self.seed, 0x7A1, int(query)])
        a, b = (lx / 2 - 1.15, ly / 2 - 1.1) if not query else (lx / 2 - 1.3, ly / 2 - 1.22)
        h0 = 1.35 + (0.12 if query else 0.0)
        phase0 = rng.uniform(0, 2 * np.pi)
        s = np.arange(n) / n
        theta = phase0 + 2 * np.pi * s + (0.35 if query else 0.0)
        eye = np.stack([a * np.cos(theta), b * np.sin(theta), h0 + 0.12 * np.sin(3 * theta)], axis=1)
        g = 1.3 if query else 1.1
        target = np.stack([-g * eye[:, 0] + 0.5 * np.sin(2 * theta + (1.0 if query else 0.0)),
                           -g * eye[:, 1] + 0.4 * np.cos(3 * theta),
                           0.85 + 0.25 * np.sin(2 * theta + 0.5)], axis=1)
        return np.stack([look_at(e, t) for e, t in zip(eye, target)])


SPEC_PREFIX = "synthetic:"


class SyntheticSequence:
    """A lazy FrameSequence rendering a SyntheticRoom along given poses.

    Frames of the changed room are MaskedFrame. ``spec`` is a string that :func:`open_synthetic`
    turns back into the same sequence (None for custom poses).
    """

    def __init__(self, room: SyntheticRoom, poses: np.ndarray, intrinsics: Intrinsics, changed: bool = False,
                 name: str = "synthetic", spec: str | None = None):
        self.room = room
        self.poses = np.asarray(poses, dtype=np.float64)
        self.intrinsics = intrinsics
        self.changed = bool(changed)
        self.name = name
        self.spec = spec

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        i = int(index)
        if not -n <= i < n:
            raise IndexError(f"frame index {index} out of range for {self.name} ({n} frames)")
        i %= n
        return self.room.render_frame(self.poses[i], self.intrinsics, self.changed,
                                      frame_id=f"{self.name}/frame-{i:06d}", timestamp=i / SYNTHETIC_FPS)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"SyntheticSequence({self.name!r}, {len(self)} frames)"


def synthetic_sequence(seed: int = 0, path: str = "map", n: int = 60, width: int = 160, height: int = 120,
                       ceiling: bool = True, room: SyntheticRoom | None = None) -> SyntheticSequence:
    """The mapped room along the mapping loop (``path="map"``) or the changed room along the query
    loop (``path="query"``), ``n`` frames of ``width`` x ``height``."""
    if path not in ("map", "query"):
        raise ValueError(f"path must be 'map' or 'query', got {path!r}")
    room = room if room is not None else SyntheticRoom(seed, ceiling=ceiling)
    spec = f"{SPEC_PREFIX}seed={room.seed},path={path},n={n},size={width}x{height}" + ("" if room.ceiling else ",ceiling=0")
    query = path == "query"
    return SyntheticSequence(room, room.trajectory(n, query=query), synthetic_intrinsics(width, height), changed=query,
                             name=f"synthetic{room.seed}_{path}", spec=spec)


def open_synthetic(spec: str) -> SyntheticSequence:
    """Rebuild a sequence from its ``spec``, e.g. ``"synthetic:seed=0,path=map,n=60,size=160x120"``.

    Raises:
        DatasetError: the string is not a synthetic sequence spec.
    """
    if not spec.startswith(SPEC_PREFIX):
        raise DatasetError(f"{spec!r} is not a synthetic sequence (expected {SPEC_PREFIX}seed=...,path=...,n=...,size=WxH)")
    try:
        kv = dict(item.split("=", 1) for item in spec[len(SPEC_PREFIX):].split(",") if item)
        unknown = set(kv) - {"seed", "path", "n", "size", "ceiling"}
        if unknown:
            raise ValueError(f"unknown key(s) {sorted(unknown)}")
        w, h = (int(x) for x in kv.get("size", "160x120").split("x"))
        return synthetic_sequence(int(kv.get("seed", 0)), kv.get("path", "map"), int(kv.get("n", 60)), w, h,
                                  ceiling=kv.get("ceiling", "1") != "0")
    except ValueError as e:
        raise DatasetError(f"bad synthetic sequence spec {spec!r}: {e}") from None


def make_synthetic_scene(seed: int = 0, n_map: int = 60, n_query: int = 20, width: int = 160, height: int = 120,
                         ceiling: bool = True) -> tuple[SyntheticSequence, SyntheticSequence, SyntheticRoom]:
    """The mapped room along the mapping loop and the changed room along the query loop.

    Returns:
        (map_frames: Frame sequence of the mapped room, query_frames: MaskedFrame sequence of the
        changed room, room). Both render lazily at ``width`` x ``height`` with synthetic_intrinsics.
    """
    room = SyntheticRoom(seed, ceiling=ceiling)
    map_seq = synthetic_sequence(seed, "map", n_map, width, height, room=room)
    query_seq = synthetic_sequence(seed, "query", n_query, width, height, room=room)
    return map_seq, query_seq, room


# -------------------------------------------------------------------------------------- occluders
_CAM_LIGHT = np.array([0.3, -0.6, -0.74]) / np.linalg.norm([0.3, -0.6, -0.74])


def _random_occluder(rng: np.random.Generator, intr: Intrinsics, z: float, name: str) -> RoomObject:
    """A textured shape centred on a random ray at depth ``z``, in camera coordinates (y down), sized
    to roughly a fifth of the image height before scaling."""
    kind = str(rng.choice(["box", "ellipsoid", "person"]))
    u = rng.uniform(0.15, 0.85) * intr.width
    v = rng.uniform(0.2, 0.8) * intr.height
    center = np.array([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
    extent = 0.2 * intr.height / intr.fy * z  # metres spanning ~20 % of the image height at depth z
    if kind == "person":
        h = 1.7
        # Figure frame: z up -> camera -y; scale so its height spans ~2 extents; centre at mid-height.
        parts = tuple(Part(p.shape, p.size, (p.center[0], p.center[1], p.center[2] - h / 2)).scaled(2 * extent / h)
                      for p in person_parts(h))
        R_up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # figure z -> camera -y, figure y -> camera z
    else:
        dims = tuple(float(x) for x in extent * rng.uniform(0.6, 1.6, 3))
        parts = (Part(kind, dims),)
        R_up = np.eye(3)
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    R_yaw = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about the camera y axis (upright)
    tilt = rng.uniform(-0.3, 0.3)
    ct, st = np.cos(tilt), np.sin(tilt)
    R_tilt = np.array([[ct, -st, 0], [st, ct, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R_tilt @ R_yaw @ R_up
    T[:3, 3] = center
    return RoomObject(name, parts, T, random_texture(rng, scale=(0.02 * z, 0.08 * z)))


def _scaled_about_center(obj: RoomObject, s: float) -> RoomObject:
    return RoomObject(obj.name, tuple(p.scaled(s) for p in obj.parts), obj.T_world_obj, obj.texture)


def _max_scale(obj: RoomObject, min_depth: float = 0.15) -> float:
    """Largest scale about the object's origin keeping every part in front of the camera by ``min_depth``."""
    z0 = obj.T_world_obj[2, 3]
    reach = max(np.linalg.norm(np.asarray(p.center)) + np.linalg.norm(p.size) / 2 for p in obj.parts)
    return max((z0 - min_depth) / reach, 1e-3)


def paste_occluders(frame: Frame, rng: np.random.Generator | int, coverage: tuple[float, float] = (0.2, 0.4),
                    max_tries: int = 20) -> MaskedFrame:
    """Paste textured 3-D objects absent at mapping time in front of the camera of ``frame``.

    Shapes (boxes, ellipsoids, person-like figures; 1 to 3 of them) are ray-cast in the camera frame;
    a pixel takes the occluder's colour and depth where the occluder is nearer than the sensor's
    depth or the sensor had none. Their common scale is searched so that the occluded fraction of
    the frame's valid-depth pixels falls in ``coverage``.

    Args:
        frame: any RGB-D frame (e.g. a real 7-Scenes query frame); not modified.
        rng: a numpy Generator (or an int seed) choosing shapes, positions and textures.
        coverage: (low, high) fraction of valid pixels to cover, 0 < low <= high < 1.
        max_tries: fresh shape sets to try before giving up.
    Returns:
        MaskedFrame with the new colour and depth; ``changed_mask`` marks every pixel an occluder
        shows (ORed with the input's mask if it already is a MaskedFrame).
    Raises:
        DatasetError: the frame has no valid depth, or no shape set reached the coverage.
    """
    lo, hi = float(coverage[0]), float(coverage[1])
    if not 0.0 < lo <= hi < 1.0:
        raise ValueError(f"coverage must satisfy 0 < low <= high < 1, got {coverage}")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    depth = np.asarray(frame.depth, dtype=np.float32)
    valid = depth > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise DatasetError(f"frame {frame.frame_id}: no valid depth, cannot measure occluder coverage")
    intr = frame.intrinsics
    rays = pinhole_rays(np.eye(4), intr).reshape(-1, 6)
    # A coarse grid of every 4th pixel for the scale search; the final check is at full resolution.
    step = 4 if min(intr.width, intr.height) >= 64 and (depth[::4, ::4] > 0).sum() >= 100 else 1
    coarse = pinhole_rays(np.eye(4), intr)[::step, ::step].reshape(-1, 6)
    d_coarse = depth[::step, ::step].reshape(-1)
    v_coarse = d_coarse > 0
    target = rng.uniform(lo, hi)
    median_z = float(np.median(depth[valid]))

    def covered(objs: list[RoomObject], r: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, col, key = _RayScene(objs, range(len(objs))).cast(r, _CAM_LIGHT)
        vis = (key >= 0) & ((d <= 0) | (t < d))
        return vis, t, col

    for _ in range(max_tries):
        n = int(rng.integers(1, 4))
        z_hi = max(0.6, 0.85 * median_z)
        base = [_random_occluder(rng, intr, float(rng.uniform(min(0.5, z_hi * 0.7), z_hi)), f"occluder{i}")
                for i in range(n)]
        s_max = min(_max_scale(o) for o in base)
        s_lo, s_hi = 0.0, s_max

        last_full: list = []

        def frac(s: float, full: bool) -> float:
            objs = [_scaled_about_center(o, s) for o in base]
            if full:
                vis, t, col = covered(objs, rays, depth.reshape(-1))
                last_full[:] = [vis, t, col]
                return float((vis & valid.reshape(-1)).sum()) / n_valid
            vis, _, _ = covered(objs, coarse, d_coarse)
            return float((vis & v_coarse).sum()) / max(int(v_coarse.sum()), 1)

        if frac(s_max, False) < lo:
            continue
        for _ in range(14):
            mid = 0.5 * (s_lo + s_hi)
            if frac(mid, False) < target:
                s_lo = mid
            else:
                s_hi = mid
        s = 0.5 * (s_lo + s_hi)
        # Refine at full resolution (the coarse grid can be off by a few per cent).
        f_lo, f_hi = 0.0, s_max
        for _ in range(8):
            f = frac(s, True)
            if lo <= f <= hi:
                break
            if f < lo:
                f_lo = s
            else:
                f_hi = s
            s = 0.5 * (f_lo + f_hi)
        else:
            continue
        vis, t, col = last_full
        vis = vis.reshape(depth.shape)
        new_depth = np.where(vis, t.reshape(depth.shape), depth).astype(np.float32)
        new_color = np.where(vis[..., None], col.reshape(depth.shape + (3,)), frame.color).astype(np.uint8)
        mask = vis | (frame.changed_mask if isinstance(frame, MaskedFrame) else False)
        return MaskedFrame(new_color, new_depth, intr, None if frame.T_world_cam is None else frame.T_world_cam.copy(),
                           frame.frame_id, frame.timestamp, changed_mask=mask)
    raise DatasetError(
        f"frame {frame.frame_id}: could not place occluders covering {lo:.0%}-{hi:.0%} of its valid pixels "
        f"in {max_tries} tries"
    )


def paste_moved_structure(frame: Frame, sources: Sequence[Frame], rng: np.random.Generator | int,
                          coverage: tuple[float, float] = (0.1, 0.3), min_shift_m: float = 0.5,
                          max_tries: int = 20) -> MaskedFrame:
    """Paste into ``frame`` a patch of mapped structure cut from another frame, at a place where it is not.

    Where :func:`paste_occluders` adds objects the map never saw, this shows the map's own structure at a
    wrong place, as moved furniture does: a rectangle of one of ``sources`` (colour and depth) is cut
    around a random pixel, keeping the pixels at or in front of that pixel's surface (the object it hits,
    with its silhouette), and pasted at another position of ``frame``. The patch keeps its own geometry:
    each pixel keeps its distance from the camera along the shifted ray (the patch turned about the camera
    centre). A pasted pixel is kept only where its world point (under ``frame``'s pose) lies at least
    ``min_shift_m`` from where that structure really is (under the source's pose) and its depth differs
    from ``frame``'s own by more than 10 cm, so that the patch never shows mapped structure at its place.

    Args:
        frame: an RGB-D frame with a pose; not modified.
        sources: frames with poses to cut from (entries that are ``frame`` itself are skipped); the same
            size and intrinsics as ``frame``.
        rng: a numpy Generator (or an int seed) choosing the source, the patch and where it goes.
        coverage: (low, high) fraction of ``frame``'s valid pixels the patch covers, 0 < low <= high < 1.
        min_shift_m: least distance (metres) between a pasted point and its true place.
        max_tries: patches to try before giving up.
    Returns:
        MaskedFrame with the new colour and depth; ``changed_mask`` marks the pasted pixels (ORed with the
        input's mask if it already is a MaskedFrame).
    Raises:
        DatasetError: ``frame`` has no pose or no valid depth, no source fits, or no patch reached the coverage.
    """
    lo, hi = float(coverage[0]), float(coverage[1])
    if not 0.0 < lo <= hi < 1.0:
        raise ValueError(f"coverage must satisfy 0 < low <= high < 1, got {coverage}")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    if frame.T_world_cam is None:
        raise DatasetError(f"frame {frame.frame_id}: no pose, cannot tell where pasted structure would be")
    depth = np.asarray(frame.depth, dtype=np.float32)
    valid = depth > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise DatasetError(f"frame {frame.frame_id}: no valid depth, cannot measure the pasted coverage")
    H, W = depth.shape
    srcs = [s for s in sources if s is not frame and s.T_world_cam is not None and s.depth.shape == depth.shape
            and s.frame_id != frame.frame_id]
    if not srcs:
        raise DatasetError(f"frame {frame.frame_id}: no other frame with a pose and the same size to cut from")
    intr = frame.intrinsics
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ray = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1)  # z = 1
    ray_len = np.linalg.norm(ray, axis=-1)
    T_t = np.asarray(frame.T_world_cam, np.float64)
    target = rng.uniform(lo, hi)
    scale = 1.0  # grows or shrinks the patch towards the target coverage
    for _ in range(max_tries):
        src = srcs[int(rng.integers(0, len(srcs)))]
        sd = np.asarray(src.depth, dtype=np.float32)
        aspect = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        area = min(0.9 * H * W, scale * target * n_valid)
        ph = int(np.clip(round(np.sqrt(area / aspect)), 4, H - 1))
        pw = int(np.clip(round(np.sqrt(area * aspect)), 4, W - 1))
        r0, c0 = int(rng.integers(0, H - ph + 1)), int(rng.integers(0, W - pw + 1))  # cut here
        r1, c1 = int(rng.integers(0, H - ph + 1)), int(rng.integers(0, W - pw + 1))  # paste here
        patch_d = sd[r0:r0 + ph, c0:c0 + pw]
        seed_d = float(patch_d[ph // 2, pw // 2])
        if seed_d <= 0:
            continue
        keep = (patch_d > 0) & (patch_d <= 1.15 * seed_d)  # the seed's surface and what is in front of it
        dist = patch_d.astype(np.float64) * ray_len[r0:r0 + ph, c0:c0 + pw]
        new_d = dist / ray_len[r1:r1 + ph, c1:c1 + pw]
        new_pts = ray[r1:r1 + ph, c1:c1 + pw] * new_d[..., None]
        true_pts = ray[r0:r0 + ph, c0:c0 + pw] * patch_d[..., None].astype(np.float64)
        T_s = np.asarray(src.T_world_cam, np.float64)
        w_new = new_pts @ T_t[:3, :3].T + T_t[:3, 3]
        w_true = true_pts @ T_s[:3, :3].T + T_s[:3, 3]
        tgt_d = depth[r1:r1 + ph, c1:c1 + pw]
        keep &= np.linalg.norm(w_new - w_true, axis=-1) >= min_shift_m
        keep &= (tgt_d <= 0) | (np.abs(new_d - tgt_d) > 0.1)
        mask = np.zeros((H, W), bool)
        mask[r1:r1 + ph, c1:c1 + pw] = keep
        frac = float((mask & valid).sum()) / n_valid
        if not lo <= frac <= hi:
            scale *= float(np.clip(target / max(frac, 1e-3), 0.5, 2.0))
            continue
        new_depth = depth.copy()
        new_depth[r1:r1 + ph, c1:c1 + pw][keep] = new_d[keep].astype(np.float32)
        new_color = np.array(frame.color, dtype=np.uint8, copy=True)
        new_color[r1:r1 + ph, c1:c1 + pw][keep] = np.asarray(src.color)[r0:r0 + ph, c0:c0 + pw][keep]
        changed = mask | (frame.changed_mask if isinstance(frame, MaskedFrame) else False)
        return MaskedFrame(new_color, new_depth, intr, T_t.copy(), frame.frame_id, frame.timestamp, changed_mask=changed)
    raise DatasetError(f"frame {frame.frame_id}: could not paste moved structure covering {lo:.0%}-{hi:.0%} of its "
                       f"valid pixels in {max_tries} tries")


__all__ = [
    "MaskedFrame", "Texture", "Part", "RoomObject", "SyntheticRoom", "SyntheticSequence", "make_synthetic_scene",
    "synthetic_sequence", "open_synthetic", "paste_occluders", "paste_moved_structure", "synthetic_intrinsics", "look_at", "person_parts", "random_texture",
]
