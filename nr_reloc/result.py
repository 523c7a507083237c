"""What a relocalization attempt returns (library, node and CLI share this type)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty_points() -> np.ndarray:
    return np.zeros((0, 3), np.float32)


def _empty_colors() -> np.ndarray:
    return np.zeros((0, 3), np.uint8)


@dataclass
class RelocalizationResult:
    """Outcome of relocalizing one frame.

    Attributes:
        success: True only when the pose passed the acceptance checks.
        reason: human-readable explanation ("ok" on success, the failure cause otherwise).
        T_world_cam: (4, 4) float64 camera-to-world pose, metres; None when no pose was found.
            On failure it may still hold the best rejected candidate for diagnostics.
        covariance: (6, 6) float64 pose covariance in ROS order (x, y, z, roll, pitch, yaw),
            metres and radians, expressed in the world frame: the refinement's point-to-plane
            term, the spread of alternative poses and the map's consistency term
            (:mod:`nr_reloc.confidence`), weighed by the calibration (:mod:`nr_reloc.calibration`).
        covariance_terms: those terms, ``{"frame", "alternatives", "map"}`` -> (6, 6), as they were
            before the calibration weighed them (empty when no pose was accepted or judged).
        position_sigma_m / rotation_sigma_deg: 1-sigma position (m) and rotation (deg) of that
            covariance along its worst direction; nan when no pose was found.
        uncertain: the pose is a success but its sigma exceeds the configured limit
            (``confidence.on_uncertain: flag``).
        inlier_points_cam / outlier_points_cam: (N, 3) float32 camera-frame points of query pixels
            kept / rejected by routing and pose verification; colours (N, 3) uint8 RGB beside them.
        n_inliers, n_outliers: counts of the above; inlier_ratio = n_inliers / (n_inliers + n_outliers).
        fitness: fraction of the frame's valid points within the refinement's inlier distance of the map.
        colour_agreement: grey-level correlation of the frame's colours with the scene model's at the
            refined pose, as the refiner's colour check measured it (nan where it was not checked:
            no refinement, no colours, or the check disabled).
        timings_ms: per-stage wall time, keys ``routing``, ``ransac``, ``refine``, ``total`` (summed
            over the draws).
        draws: routing + RANSAC + refinement runs made on this frame (1 + the retries used,
            ``RelocalizerConfig.retries``); a failure reports the first draw's reason and candidate.
    """

    success: bool
    reason: str
    T_world_cam: np.ndarray | None = None
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6) * 1e3)
    covariance_terms: dict[str, np.ndarray] = field(default_factory=dict)
    inlier_points_cam: np.ndarray = field(default_factory=_empty_points)
    inlier_colors: np.ndarray = field(default_factory=_empty_colors)
    outlier_points_cam: np.ndarray = field(default_factory=_empty_points)
    outlier_colors: np.ndarray = field(default_factory=_empty_colors)
    n_inliers: int = 0
    n_outliers: int = 0
    inlier_ratio: float = 0.0
    fitness: float = 0.0
    colour_agreement: float = float("nan")
    position_sigma_m: float = float("nan")
    rotation_sigma_deg: float = float("nan")
    uncertain: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)
    draws: int = 1


def result_summary(result: RelocalizationResult, frame_id: str, T_world_cam_true: np.ndarray | None = None) -> dict:
    """JSON-able summary of one result (what ``nr-reloc relocalize --json`` prints per frame).

    Keys: ``frame_id``, ``success``, ``reason``, ``n_inliers``, ``n_outliers``, ``fitness``, ``timings_ms``
    (rounded to 0.01 ms); with a pose also ``q_wxyz`` and ``t`` (camera-to-world rotation as a w x y z
    quaternion, translation in metres), ``position_std_m`` (1-sigma along x, y, z of the world frame),
    ``position_sigma_m`` / ``rotation_sigma_deg`` (1-sigma along the worst direction, as the node's
    ``~/relocalize`` response and ``~/status`` give) and ``uncertain``; with a pose and the true (4,4)
    ``T_world_cam_true`` also ``translation_error_m`` and ``rotation_error_deg``.
    """
    from nr_reloc.geometry import matrix_to_quat_wxyz, rotation_error_deg, translation_error_m

    d = {
        "frame_id": frame_id,
        "success": bool(result.success),
        "reason": result.reason,
        "n_inliers": int(result.n_inliers),
        "n_outliers": int(result.n_outliers),
        "fitness": float(result.fitness),
        "timings_ms": {k: round(float(v), 2) for k, v in result.timings_ms.items()},
    }
    T = result.T_world_cam
    if T is not None:
        d["q_wxyz"] = [float(x) for x in matrix_to_quat_wxyz(T[:3, :3])]
        d["t"] = [float(x) for x in T[:3, 3]]
        d["position_std_m"] = [float(x) for x in np.sqrt(np.clip(np.diag(result.covariance)[:3], 0, None))]
        d["position_sigma_m"] = float(result.position_sigma_m)
        d["rotation_sigma_deg"] = float(result.rotation_sigma_deg)
        d["uncertain"] = bool(result.uncertain)
        if T_world_cam_true is not None:
            d["translation_error_m"] = translation_error_m(T, T_world_cam_true)
            d["rotation_error_deg"] = rotation_error_deg(T, T_world_cam_true)
    return d
