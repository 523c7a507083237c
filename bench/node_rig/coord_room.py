"""A scene and a stand-in solver for exercising the ROS node before (and besides) a trained map.

The scene is a box room whose every surface point is coloured by its own world coordinates
(8 bits per axis over the room's extent). The test solver decodes each valid pixel's colour back
to a world point, back-projects its depth to a camera point and solves the rigid transform with
Kabsch: a real pose estimate from real correspondences, which lets the node tests compare poses
with ground truth. It is a test double of nr_reloc.pipeline.Relocalizer: the node tests run on it,
and stream_frames.py publishes its frames (``--scene coord_room``).
"""

from __future__ import annotations

import time

import numpy as np

from nr_reloc.camera import Intrinsics, backproject
from nr_reloc.frame import Frame
from nr_reloc.geometry import look_at
from nr_reloc.ransac import kabsch
from nr_reloc.result import RelocalizationResult

ROOM_LO = np.array([-2.0, -1.5, -1.0])
ROOM_HI = np.array([2.0, 1.5, 1.5])
INTRINSICS = Intrinsics(130.0, 130.0, 79.5, 59.5, 160, 120)




def trajectory(n: int) -> np.ndarray:
    """(n, 4, 4) poses on a small loop inside the room, each looking at a different wall corner."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = []
    for t in th:
        eye = np.array([0.5 * np.cos(t), 0.4 * np.sin(t), 0.1 * np.sin(2 * t)])
        target = eye + np.array([np.cos(t + 0.8), np.sin(t + 0.8), -0.2 + 0.1 * np.cos(t)])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def render(T_world_cam: np.ndarray, intr: Intrinsics = INTRINSICS) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray cast of the room: ((H, W, 3) uint8 RGB coordinate colours, (H, W) float32 depth m)."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], axis=-1)
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = d_cam @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (ROOM_HI - o) / d
        t_lo = (ROOM_LO - o) / d
    t_axis = np.where(d > 0, t_hi, np.where(d < 0, t_lo, np.inf))
    t = t_axis.min(axis=-1)  # z of d_cam is 1, so the ray parameter is the depth
    p = o + d * t[..., None]
    color = np.round((p - ROOM_LO) / (ROOM_HI - ROOM_LO) * 255).clip(0, 255).astype(np.uint8)
    return color, t.astype(np.float32)


def make_frame(T_world_cam: np.ndarray, frame_id: str = "coord_room", timestamp: float = 0.0) -> Frame:
    color, depth = render(T_world_cam)
    return Frame(color, depth, INTRINSICS, T_world_cam, frame_id, timestamp)




class RoomSurface:
    """The room's walls as a scene model stand-in: ``points`` (P, 3) float32 world metres on a 5 cm
    grid of every wall, ``colors`` (P, 3) uint8 their coordinate colours (what ~/map_cloud shows)."""

    def __init__(self, step: float = 0.05):
        pts = []
        for axis in range(3):
            a, b = [i for i in range(3) if i != axis]
            ga = np.arange(ROOM_LO[a], ROOM_HI[a] + 1e-9, step)
            gb = np.arange(ROOM_LO[b], ROOM_HI[b] + 1e-9, step)
            A, B = np.meshgrid(ga, gb)
            for side in (ROOM_LO[axis], ROOM_HI[axis]):
                p = np.zeros((A.size, 3))
                p[:, a], p[:, b], p[:, axis] = A.ravel(), B.ravel(), side
                pts.append(p)
        self.points = np.concatenate(pts).astype(np.float32)
        self.colors = np.round((self.points - ROOM_LO) / (ROOM_HI - ROOM_LO) * 255).clip(0, 255).astype(np.uint8)


class CoordinateColourRelocalizer:
    """Solves T_world_cam from the coordinate colours of :func:`render` (test double).

    A prior (``prior_T_world_cam``) is checked as the real relocalizer's refinement would reject a wrong
    one: a solution farther than ``PRIOR_GATE_M`` from the prior fails, the reason naming the prior, so
    a test sees whether a request's prior reached the solver.

    Args:
        delay_s: extra time spent per frame (to make the solver slower than the input stream).
        n_samples: pixels used per frame (fixed seed).
        inlier_distance: residual below which a correspondence counts as an inlier, metres.
        uncertain_every: every n-th accepted pose is flagged ``uncertain`` with a 1 m / 0.1 rad
            sigma (as the relocalizer's ``confidence.on_uncertain: flag`` does); 0 = none.
    """

    PRIOR_GATE_M = 0.5

    def __init__(self, delay_s: float = 0.0, n_samples: int = 1500, inlier_distance: float = 0.03,
                 uncertain_every: int = 0):
        self.delay_s = delay_s
        self.uncertain_every = uncertain_every
        self._accepted = 0
        self.n_samples = n_samples
        self.inlier_distance = inlier_distance
        self.scene = RoomSurface()

    def relocalize(self, frame: Frame, prior_T_world_cam: np.ndarray | None = None) -> RelocalizationResult:
        t0 = time.perf_counter()
        if self.delay_s:
            time.sleep(self.delay_s)
        pts_cam = backproject(frame.depth, frame.intrinsics)
        valid = np.flatnonzero(frame.depth.reshape(-1) > 0)
        rng = np.random.default_rng(0)
        idx = rng.choice(valid, size=min(self.n_samples, valid.size), replace=False)
        cam = pts_cam.reshape(-1, 3)[idx].astype(np.float64)
        col = frame.color.reshape(-1, 3)[idx]
        world = col.astype(np.float64) / 255.0 * (ROOM_HI - ROOM_LO) + ROOM_LO
        T = kabsch(cam, world)
        residual = np.linalg.norm(cam @ T[:3, :3].T + T[:3, 3] - world, axis=1)
        inl = residual < self.inlier_distance
        # One refit on the inliers keeps the estimate clean when part of the frame is garbage.
        if inl.sum() >= 3:
            T = kabsch(cam[inl], world[inl])
            residual = np.linalg.norm(cam @ T[:3, :3].T + T[:3, 3] - world, axis=1)
            inl = residual < self.inlier_distance
        ratio = float(inl.mean()) if inl.size else 0.0
        ok = ratio >= 0.6
        reason = "ok" if ok else f"only {100 * ratio:.0f}% of correspondences agree"
        if ok and prior_T_world_cam is not None:
            off = float(np.linalg.norm(np.asarray(prior_T_world_cam)[:3, 3] - T[:3, 3]))
            if off > self.PRIOR_GATE_M:
                ok, reason = False, f"the solved pose lies {off:.2f} m from the prior"
        self._accepted += ok
        uncertain = ok and self.uncertain_every > 0 and self._accepted % self.uncertain_every == 0
        total = (time.perf_counter() - t0) * 1e3
        return RelocalizationResult(
            success=ok,
            reason=reason,
            T_world_cam=T,
            covariance=np.diag([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2] if uncertain else [1e-4, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5]),
            uncertain=uncertain,
            inlier_points_cam=cam[inl].astype(np.float32),
            inlier_colors=col[inl],
            outlier_points_cam=cam[~inl].astype(np.float32),
            outlier_colors=col[~inl],
            n_inliers=int(inl.sum()),
            n_outliers=int((~inl).sum()),
            inlier_ratio=ratio,
            fitness=ratio,
            timings_ms={"routing": 0.0, "ransac": total, "refine": 0.0, "total": total},
        )
