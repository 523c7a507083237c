"""Procedural indoor scenes for tests, the demo, and dynamic-scene ground truth.

:class:`SyntheticRoom` builds a room (floor, four walls, optional ceiling, a table with a vase,
furniture-like boxes, shelves, sofas, cylinders and lamps along the walls) from a seed. Every object
carries a procedural texture (checker, stripes, bricks, rings, waves, marble) evaluated at the ray
hit point *in object coordinates*, so a surface point has the same colour from every view and
objects differ in colour and pattern: colour is informative, as on a real room. The objects and
their ray casting are :mod:`nr_reloc.datasets.shapes`.

The room exists in two states: the mapped room and a *changed* room (one object removed, one moved
to another place, two added, the vase shifted on the table, and a person-sized figure standing
in the room). Rendering the changed room also yields ``changed_mask``: the pixels whose visible
surface is not the surface the mapped room shows there.

Rendering is exact ray casting with Open3D's ``RaycastingScene`` (vectorized over pixels); depth
is z-depth in metres, colour gets a view-independent Lambertian shading.

Occluders and moved structure pasted into real frames are :mod:`nr_reloc.datasets.occluders`.
A sequence may be seen through a sensor model that errs like a real camera (depth noise and
quantisation, lens distortion, colour / depth time offset and motion blur, noisy reference poses):
:mod:`nr_reloc.datasets.sensor`, selected by ``sensor=`` in the spec.

World frame of the room: z up, origin at the centre of the floor, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from nr_reloc.camera import Intrinsics, pinhole_rays
from nr_reloc.datasets.sensor import SENSORS, SensorModel, frames_per_second_along, pose_along
from nr_reloc.datasets.shapes import Part, RayScene, RoomObject, person_parts, random_texture
from nr_reloc.frame import DatasetError, Frame, MaskedFrame
from nr_reloc.geometry import look_at

SYNTHETIC_FPS = 30.0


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


@dataclass(frozen=True)
class _Slot:
    x: float
    y: float
    yaw: float  # object +y (its back) towards the wall
    width: float
    depth: float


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
        self._scenes: dict[bool, RayScene] = {}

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

    def _scene(self, changed: bool) -> RayScene:
        if changed not in self._scenes:
            if changed:
                self._scenes[changed] = RayScene(self.changed_objects, self.changed_keys)
            else:
                self._scenes[changed] = RayScene(self.objects, self.keys)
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
    turns back into the same sequence (None for custom poses). With a ``sensor``, the frames are
    what that camera records along the (closed) path: raw images with its lens distortion
    (declared as ``lens_distortion``), noisy depth, colour offset in time and blurred, and the
    reference pose of the recording rather than the true one (:mod:`nr_reloc.datasets.sensor`).
    """

    def __init__(self, room: SyntheticRoom, poses: np.ndarray, intrinsics: Intrinsics, changed: bool = False,
                 name: str = "synthetic", spec: str | None = None, sensor: SensorModel | None = None):
        self.room = room
        self.poses = np.asarray(poses, dtype=np.float64)
        self.intrinsics = intrinsics
        self.changed = bool(changed)
        self.name = name
        self.spec = spec
        self.sensor = sensor
        self._distortion_maps = None

    @property
    def lens_distortion(self):
        """The lens distortion of the raw frames (the sensor's), or None."""
        return None if self.sensor is None else self.sensor.distortion

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        i = int(index)
        if not -n <= i < n:
            raise IndexError(f"frame index {index} out of range for {self.name} ({n} frames)")
        i %= n
        if self.sensor is not None:
            return self._sensor_frame(i)
        return self.room.render_frame(self.poses[i], self.intrinsics, self.changed,
                                      frame_id=f"{self.name}/frame-{i:06d}", timestamp=i / SYNTHETIC_FPS)

    def _sensor_frame(self, i: int) -> Frame:
        from nr_reloc.distortion import distort_images, distortion_maps

        sensor, k = self.sensor, self.intrinsics
        rng = np.random.default_rng([self.room.seed, 0x5E5, int(self.changed), i])
        fps = frames_per_second_along(self.poses, i, sensor.walking_speed_mps)
        T_depth = self.poses[i]
        _, depth, keys = self.room.render_full(T_depth, k, self.changed)
        # Colour: the mean of renders over the exposure, which starts color_time_offset_s after depth's.
        t0 = sensor.color_time_offset_s - sensor.exposure_s / 2
        times = t0 + sensor.exposure_s * (np.arange(sensor.blur_samples) + 0.5) / sensor.blur_samples
        acc = np.zeros((k.height, k.width, 3), np.float64)
        for t in times:
            c, _, _ = self.room.render_full(pose_along(self.poses, i + t * fps), k, self.changed)
            acc += c
        color = np.clip(acc / len(times) + 0.5, 0, 255).astype(np.uint8)
        depth = sensor.noisy_depth(depth, rng)
        mask = None
        if self.changed:
            _, _, k0 = self.room.render_full(T_depth, k, False)
            mask = keys != k0
        if sensor.distortion is not None and not sensor.distortion.is_zero:
            if self._distortion_maps is None:
                self._distortion_maps = distortion_maps(k, sensor.distortion)
            color, depth = distort_images(color, depth, k, sensor.distortion, self._distortion_maps)
            if mask is not None:
                _, m = distort_images(color, mask.astype(np.float32), k, sensor.distortion, self._distortion_maps)
                mask = m > 0.5
        T_ref = sensor.reference_pose(pose_along(self.poses, i + sensor.reference_time_offset_s * fps), rng)
        fid, ts = f"{self.name}/frame-{i:06d}", i / SYNTHETIC_FPS
        if mask is None:
            return Frame(color, depth, k, T_ref, fid, ts)
        return MaskedFrame(color, depth, k, T_ref, fid, ts, changed_mask=mask)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"SyntheticSequence({self.name!r}, {len(self)} frames)"


def synthetic_sequence(seed: int = 0, path: str = "map", n: int = 60, width: int = 160, height: int = 120,
                       ceiling: bool = True, room: SyntheticRoom | None = None, sensor: str = "ideal") -> SyntheticSequence:
    """The mapped room along the mapping loop (``path="map"``) or the changed room along the query
    loop (``path="query"``), ``n`` frames of ``width`` x ``height``, seen by the named ``sensor``
    (:data:`nr_reloc.datasets.sensor.SENSORS`; ``ideal``: exact frames)."""
    if path not in ("map", "query"):
        raise ValueError(f"path must be 'map' or 'query', got {path!r}")
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {', '.join(SENSORS)}, got {sensor!r}")
    room = room if room is not None else SyntheticRoom(seed, ceiling=ceiling)
    spec = f"{SPEC_PREFIX}seed={room.seed},path={path},n={n},size={width}x{height}" + ("" if room.ceiling else ",ceiling=0")
    spec += "" if sensor == "ideal" else f",sensor={sensor}"
    query = path == "query"
    return SyntheticSequence(room, room.trajectory(n, query=query), synthetic_intrinsics(width, height), changed=query,
                             name=f"synthetic{room.seed}_{path}" + ("" if sensor == "ideal" else f"_{sensor}"), spec=spec,
                             sensor=SENSORS[sensor])


def open_synthetic(spec: str) -> SyntheticSequence:
    """Rebuild a sequence from its ``spec``, e.g. ``"synthetic:seed=0,path=map,n=60,size=160x120"``.

    Raises:
        DatasetError: the string is not a synthetic sequence spec.
    """
    if not spec.startswith(SPEC_PREFIX):
        raise DatasetError(f"{spec!r} is not a synthetic sequence (expected {SPEC_PREFIX}seed=...,path=...,n=...,size=WxH)")
    try:
        kv = dict(item.split("=", 1) for item in spec[len(SPEC_PREFIX):].split(",") if item)
        unknown = set(kv) - {"seed", "path", "n", "size", "ceiling", "sensor"}
        if unknown:
            raise ValueError(f"unknown key(s) {sorted(unknown)}")
        w, h = (int(x) for x in kv.get("size", "160x120").split("x"))
        return synthetic_sequence(int(kv.get("seed", 0)), kv.get("path", "map"), int(kv.get("n", 60)), w, h,
                                  ceiling=kv.get("ceiling", "1") != "0", sensor=kv.get("sensor", "ideal"))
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


__all__ = [
    "SyntheticRoom", "SyntheticSequence", "make_synthetic_scene", "synthetic_sequence", "open_synthetic",
    "synthetic_intrinsics", "look_at",
]
