"""An analytic test scene: a box-shaped room with box furniture, ray-cast exactly.

Gives the downstream stages (pose solving, refinement, pipeline) a scene with known geometry
that needs no fusion, mesh or trained network: surface points with normals and colours, and
exact depth rendering from any pose. Shapes follow nr_reloc.scene.SceneModel (``points``,
``normals``, ``colors``, ``render_depth``).
"""

from __future__ import annotations

import numpy as np
import pytest

from nr_reloc.camera import Intrinsics
from nr_reloc.frame import Frame
from nr_reloc.geometry import look_at

ROOM_MIN = np.array([0.0, 0.0, 0.0])
ROOM_MAX = np.array([4.0, 3.5, 2.6])
# Furniture boxes (min, max): a table, a cupboard, a crate, a shelf on the wall.
BOXES = np.array(
    [
        [[0.8, 0.6, 0.0], [1.8, 1.4, 0.75]],
        [[3.2, 0.2, 0.0], [3.9, 1.4, 1.9]],
        [[2.0, 2.4, 0.0], [2.6, 3.0, 0.5]],
        [[0.05, 1.8, 1.2], [0.4, 3.0, 1.5]],
    ]
)




def _texture(p: np.ndarray) -> np.ndarray:
    """Deterministic blocky colour of world points (N,3) -> (N,3) uint8."""
    cell = np.floor(p / 0.25).astype(np.int64)
    h = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    h = np.abs(h)
    return np.stack([(h % 251), (h // 251) % 241, (h // 60491) % 239], axis=1).astype(np.uint8)


class AnalyticRoom:
    """Room interior + boxes; ``points``/``normals``/``colors`` sample every visible surface.

    ``boxes``: (B,2,3) furniture boxes (min, max corners), default ``BOXES``.
    """

    def __init__(self, spacing: float = 0.03, boxes: np.ndarray | None = None):
        self.boxes = BOXES if boxes is None else np.asarray(boxes, float).reshape(-1, 2, 3)
        pts, nrm = [], []
        # Room walls, normals pointing inward.
        faces = self._box_faces(ROOM_MIN, ROOM_MAX, spacing, inward=True)
        for b in self.boxes:
            faces += self._box_faces(b[0], b[1], spacing, inward=False)
        for p, n in faces:
            pts.append(p)
            nrm.append(n)
        self.points = np.concatenate(pts).astype(np.float32)
        self.normals = np.concatenate(nrm).astype(np.float32)
        self.colors = _texture(self.points)

    @staticmethod
    def _box_faces(lo, hi, spacing, inward):
        out = []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            ga = np.arange(lo[a] + spacing / 2, hi[a], spacing)
            gb = np.arange(lo[b] + spacing / 2, hi[b], spacing)
            A, B = np.meshgrid(ga, gb, indexing="ij")
            for side, value in ((-1, lo[axis]), (1, hi[axis])):
                if not inward and axis == 2 and side == -1 and value <= ROOM_MIN[2]:
                    continue  # the bottom of a box standing on the floor is never seen
                p = np.zeros((A.size, 3))
                p[:, a], p[:, b], p[:, axis] = A.ravel(), B.ravel(), value
                n = np.zeros_like(p)
                n[:, axis] = -side if inward else side
                out.append((p, n))
        return out

    def render_depth(self, T_world_cam: np.ndarray, intr: Intrinsics, pixels: np.ndarray | None = None) -> np.ndarray:
        """(H,W) float32 exact z-depth of the scene from ``T_world_cam``, 0 = no hit ((N,) at the
        (N,2) integer pixels (u, v) given)."""
        depth = self._cast(T_world_cam, intr)[0]
        if pixels is None:
            return depth
        pix = np.asarray(pixels).reshape(-1, 2)
        return depth[pix[:, 1], pix[:, 0]]

    def _cast(self, T_world_cam, intr):
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
        d = d_cam @ T_world_cam[:3, :3].T  # world directions whose camera z-component is 1
        c = T_world_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t_lo = (ROOM_MIN - c) * inv
            t_hi = (ROOM_MAX - c) * inv
            t = np.nanmin(np.maximum(t_lo, t_hi), axis=1)  # leaving the room
            for lo, hi in self.boxes:
                t1, t2 = (lo - c) * inv, (hi - c) * inv
                t_near = np.nanmax(np.minimum(t1, t2), axis=1)
                t_far = np.nanmin(np.maximum(t1, t2), axis=1)
                hit = (t_far >= t_near) & (t_near > 1e-6)
                t = np.where(hit & (t_near < t), t_near, t)
        t = np.where(np.isfinite(t) & (t > 0), t, 0.0)
        hit_pts = c + d * t[:, None]
        return t.reshape(intr.height, intr.width).astype(np.float32), hit_pts

    def frame(self, T_world_cam: np.ndarray, intr: Intrinsics, frame_id: str = "analytic", noise_std: float = 0.0, rng=None) -> Frame:
        depth, hit = self._cast(T_world_cam, intr)
        if noise_std > 0:
            rng = rng or np.random.default_rng(0)
            depth = np.where(depth > 0, depth + rng.normal(0, noise_std, depth.shape), 0).astype(np.float32)
        color = _texture(hit).reshape(intr.height, intr.width, 3)
        return Frame(color, depth, intr, T_world_cam, frame_id, 0.0)


def small_intrinsics() -> Intrinsics:
    return Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)


from nr_reloc.geometry import perturb_pose as perturb  # noqa: E402,F401


@pytest.fixture(scope="module")
def room() -> AnalyticRoom:
    """The analytic room (import this fixture into a test module to use it)."""
    return AnalyticRoom()


@pytest.fixture(scope="module")
def view(room: AnalyticRoom) -> tuple[np.ndarray, Frame]:
    """(T_world_cam, frame) of one view across the room, 2 mm depth noise."""
    T = look_at([3.0, 2.8, 1.5], [1.2, 0.8, 0.6])
    return T, room.frame(T, small_intrinsics(), noise_std=0.002)
