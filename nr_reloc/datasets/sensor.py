"""Synthetic RGB-D sensors that err the way real ones do, for the synthetic room.

An ideal synthetic frame is exact: every pixel's depth is the surface's, colour and depth are one
instant, the reference pose is the camera's. A real structured-light camera (Kinect v1, the
sensors of 7-Scenes and RIO-10) is none of that, and a relocalizer calibrated on ideal frames is
over-confident on real ones. :class:`SensorModel` adds, per frame and from a fixed seed:

- depth noise whose standard deviation grows with z squared, and the quantisation of a
  disparity-based depth (steps of ``z^2 / (f b) * disparity_step``);
- lens distortion of colour and depth (depth is registered to colour, so it shares the lens);
  the sequence declares it (``lens_distortion``) as a driver's camera_info would, and
  :func:`nr_reloc.datasets.open_sequence` removes it;
- a colour / depth time offset and motion blur of the colour image over its exposure;
- reference poses with mm / 0.1 deg noise and a time offset (a motion-capture or tracking
  system's stamps are never the camera's).

Time is that of a camera walked along the path at ``walking_speed_mps``: the offsets move the
camera by what they would at that speed, whatever the number of frames on the loop.

``SENSORS`` holds the named models a spec selects (``synthetic:...,sensor=kinect``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nr_reloc.distortion import LensDistortion
from nr_reloc.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, slerp_wxyz, so3_exp


@dataclass(frozen=True)
class SensorModel:
    """How a synthetic camera errs. Every default is that of ``kinect``.

    Attributes:
        name: the spec's ``sensor=`` value.
        depth_noise_m: (a, b): depth standard deviation ``a + b * (z - 0.4)^2`` metres (Nguyen et al. 2012,
            Kinect v1 axial noise: 1.2 mm + 1.9 mm / m^2).
        disparity_step_px: disparity quantisation in pixels (Kinect v1: 1/8 px), 0 = none.
        depth_focal_px / depth_baseline_m: focal length and projector-camera baseline of the depth camera,
            which set the quantisation step (580 px, 7.5 cm).
        distortion: lens distortion of colour and depth (OpenCV order), or None.
        color_time_offset_s: the colour image is exposed this much after the depth image.
        exposure_s: colour exposure time; the image is the mean of ``blur_samples`` renders over it.
        blur_samples: renders averaged for motion blur (1 = none).
        reference_time_offset_s: the reference pose is the camera's this much later.
        reference_noise_m / reference_noise_deg: standard deviation of the reference pose's position noise
            per axis and of its rotation noise angle.
        walking_speed_mps: the camera's speed along the path, for the time offsets.
    """

    name: str = "kinect"
    depth_noise_m: tuple[float, float] = (0.0012, 0.0019)
    disparity_step_px: float = 1.0 / 8.0
    depth_focal_px: float = 580.0
    depth_baseline_m: float = 0.075
    distortion: LensDistortion | None = LensDistortion("plumb_bob", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    color_time_offset_s: float = 0.012
    exposure_s: float = 0.016
    blur_samples: int = 3
    reference_time_offset_s: float = 0.010
    reference_noise_m: float = 0.001
    reference_noise_deg: float = 0.1
    walking_speed_mps: float = 0.4

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        """(…) depth standard deviation in metres at z-depths ``z`` metres."""
        a, b = self.depth_noise_m
        return a + b * (np.asarray(z, np.float64) - 0.4) ** 2

    def noisy_depth(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float32 metres with noise and disparity quantisation; invalid (0) pixels stay 0."""
        z = np.asarray(depth, np.float64)
        valid = z > 0
        out = z + rng.standard_normal(z.shape) * self.depth_sigma(z)
        if self.disparity_step_px > 0:
            fb = self.depth_focal_px * self.depth_baseline_m
            disp = np.where(valid & (out > 0), fb / np.where(out > 0, out, 1.0), 0.0)
            disp = np.round(disp / self.disparity_step_px) * self.disparity_step_px
            out = np.where(disp > 0, fb / np.where(disp > 0, disp, 1.0), 0.0)
        return np.where(valid & (out > 0), out, 0.0).astype(np.float32)

    def reference_pose(self, T_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(4, 4) the recorded pose: ``T_true`` (already taken at the reference's time) with noise."""
        T = np.array(T_true, np.float64)
        w = rng.standard_normal(3)
        w *= np.radians(self.reference_noise_deg) / max(np.linalg.norm(w), 1e-12) * abs(rng.standard_normal())
        T[:3, :3] = so3_exp(w) @ T[:3, :3]
        T[:3, 3] += rng.standard_normal(3) * self.reference_noise_m
        return T


#: Named sensors for ``synthetic:...,sensor=NAME`` (``ideal``: exact frames, the default).
SENSORS: dict[str, SensorModel | None] = {"ideal": None, "kinect": SensorModel()}


def pose_along(poses: np.ndarray, position: float, closed: bool = True) -> np.ndarray:
    """(4, 4) pose at fractional index ``position`` of a path of (N, 4, 4) poses: linear in position,
    slerp in rotation between the two neighbours (a closed path wraps around; an open one clamps)."""
    n = len(poses)
    if n == 1:
        return np.array(poses[0], np.float64)
    if closed:
        position = position % n
    else:
        position = float(np.clip(position, 0, n - 1))
    i0 = int(np.floor(position)) % n
    i1 = (i0 + 1) % n if closed else min(i0 + 1, n - 1)
    a = position - np.floor(position)
    q = slerp_wxyz(matrix_to_quat_wxyz(poses[i0][:3, :3])[None], matrix_to_quat_wxyz(poses[i1][:3, :3])[None], np.array([a]))[0]
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(q)
    T[:3, 3] = (1 - a) * poses[i0][:3, 3] + a * poses[i1][:3, 3]
    return T


def frames_per_second_along(poses: np.ndarray, index: int, speed_mps: float, closed: bool = True) -> float:
    """Frames per second of a camera walked at ``speed_mps`` along the path near frame ``index``:
    the inverse of the time it takes to the next frame (a still camera: 30 frames per second)."""
    n = len(poses)
    j = (index + 1) % n if closed else min(index + 1, n - 1)
    k = index if j != index else max(index - 1, 0)
    step = float(np.linalg.norm(poses[j][:3, 3] - poses[k][:3, 3]))
    return speed_mps / step if step > 1e-9 else 30.0
