"""Relocalization metrics exactly as the RIO-10 benchmark defines them.

Per frame (poses are (4, 4) float64 camera-to-world ``T_world_cam``, metres):

- translation error: distance between the two camera centres, metres;
- rotation error: ``2 acos |q_est . q_gt|``, degrees;
- DCRE (dense correspondence re-projection error): every valid pixel of the depth map *rendered
  from the scene model at the ground-truth pose* is back-projected with the true pose and
  re-projected with the predicted pose; DCRE is the mean over those pixels of
  ``min(|pixel displacement| / image diagonal, 1)``.

  Choice for a case the definition leaves open: a point that lands on or behind the predicted
  camera's image plane (z <= 0 in the predicted camera frame) has no image position, so it counts
  as the maximal displacement 1. Points that re-project outside the image keep their (clipped)
  displacement, as in RIO-10.

Summary over all listed frames with ground truth (each a fraction of that count):

- ``pose_5cm5deg``: translation < 5 cm and rotation < 5 deg;
- ``dcre_005`` / ``dcre_015``: DCRE < 0.05 / < 0.15;
- ``outlier_05``: DCRE >= 0.5 (only frames with a prediction can be outliers);
- ``na``: frames without a prediction (missing, or the method reported failure);
- ``score`` = 1 + dcre_005 - outlier_05.

Beside them, what a user of the poses cares about, counted separately (``n_*``) and as fractions:
``correct`` (accepted and within 5 cm / 5 deg), ``accepted_wrong`` (accepted but outside it),
``gross_wrong`` (accepted and outside 25 cm or 10 deg, or DCRE >= 0.5: a subset of
accepted_wrong), and ``failed`` (no pose: honest failures). Medians are given over the accepted
frames (``median_translation_m`` ...) and over all frames with failures counted as infinitely wrong
(``median_translation_m_all``, ``median_rotation_deg_all``; inf when half or more failed), as the
benchmark's N/A counting implies.

Missing predictions count as failures of every accuracy measure. These are pure functions on
arrays; the rendered depth comes from a callable such as ``SceneModel.render_depth``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np

from nr_reloc.camera import Intrinsics, backproject_pixels
from nr_reloc.geometry import invert, rotation_error_deg, translation_error_m

# RIO-10 thresholds.
POSE_THRESHOLD_M = 0.05
POSE_THRESHOLD_DEG = 5.0
DCRE_THRESHOLDS = (0.05, 0.15)
OUTLIER_THRESHOLD = 0.5
#: an accepted pose beyond either of these is grossly wrong (as is one with DCRE >= OUTLIER_THRESHOLD)
GROSS_THRESHOLD_M = 0.25
GROSS_THRESHOLD_DEG = 10.0

#: ``render_depth(T_world_cam (4, 4), intrinsics) -> (H, W) float32 metres, 0 = no surface``
RenderDepth = Callable[[np.ndarray, Intrinsics], np.ndarray]


def pose_correct(translation_m: float, rotation_deg: float) -> bool:
    """Whether a pose error counts for Pose(5cm,5deg): both strictly under the thresholds, as
    :func:`summarize` counts them (metres, degrees; nan counts as wrong)."""
    return bool(translation_m < POSE_THRESHOLD_M and rotation_deg < POSE_THRESHOLD_DEG)


def _check_pose(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) pose, got shape {T.shape}")
    return T


def dcre_displacements(
    T_est: np.ndarray, T_gt: np.ndarray, depth_gt: np.ndarray, intrinsics: Intrinsics
) -> np.ndarray:
    """Per-pixel normalised displacement ``min(|p' - p| / diagonal, 1)`` of the DCRE.

    Args:
        T_est, T_gt: (4, 4) camera-to-world poses (predicted, ground truth).
        depth_gt: (H, W) depth in metres seen from ``T_gt`` (rendered from the scene model),
            0 or non-finite = no surface; H, W must match ``intrinsics``.
    Returns:
        (N,) float64 values in [0, 1], one per valid pixel (row-major order).
    """
    T_est = _check_pose(T_est, "T_est")
    T_gt = _check_pose(T_gt, "T_gt")
    depth = np.asarray(depth_gt)
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth is {depth.shape[1] if depth.ndim == 2 else '?'}x{depth.shape[0]} (WxH) but the intrinsics "
            f"are {intrinsics.width}x{intrinsics.height}"
        )
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(0, np.float64)
    v, u = np.nonzero(valid)
    uv = np.stack([u, v], axis=-1).astype(np.float64)
    # float64 throughout so that the true pose gives a displacement of exactly 0.
    pts_gt_cam = backproject_pixels(uv, depth[valid].astype(np.float64), intrinsics)
    # Camera-gt -> world -> camera-est in one transform.
    T_est_gt = invert(T_est) @ T_gt
    p = pts_gt_cam @ T_est_gt[:3, :3].T + T_est_gt[:3, 3]
    z = p[:, 2]
    in_front = z > 1e-9
    disp = np.ones(len(p), np.float64)
    zf = z[in_front]
    u2 = intrinsics.fx * p[in_front, 0] / zf + intrinsics.cx
    v2 = intrinsics.fy * p[in_front, 1] / zf + intrinsics.cy
    d = np.hypot(u2 - uv[in_front, 0], v2 - uv[in_front, 1]) / intrinsics.diagonal
    disp[in_front] = np.minimum(d, 1.0)
    return disp


def dcre(T_est: np.ndarray, T_gt: np.ndarray, depth_gt: np.ndarray, intrinsics: Intrinsics) -> float:
    """RIO-10 DCRE of one prediction (mean of :func:`dcre_displacements`).

    Returns NaN when ``depth_gt`` has no valid pixel (DCRE undefined for that frame).
    """
    d = dcre_displacements(T_est, T_gt, depth_gt, intrinsics)
    return float(d.mean()) if len(d) else float("nan")


@dataclass
class FrameErrors:
    """Errors of one frame; NaN where there is no prediction or no ground truth.

    Attributes:
        predicted: a pose was submitted for this frame.
        translation_m: camera-centre distance, metres.
        rotation_deg: rotation error, degrees.
        dcre: DCRE in [0, 1] (NaN if the rendered depth had no valid pixel).
    """

    predicted: bool
    translation_m: float = float("nan")
    rotation_deg: float = float("nan")
    dcre: float = float("nan")


def frame_errors(
    T_est: np.ndarray | None,
    T_gt: np.ndarray,
    intrinsics: Intrinsics,
    render_depth: RenderDepth | None = None,
    sensor_depth: np.ndarray | None = None,
) -> FrameErrors:
    """Errors of one prediction against its ground truth.

    The DCRE depth is ``render_depth(T_gt, intrinsics)`` (RIO-10: depth rendered from the scene
    model at the ground-truth pose). Only when ``render_depth`` is None and ``sensor_depth`` is
    given is the frame's sensor depth used instead (a fallback: holes and dynamic objects in the
    sensor depth make it differ from the benchmark's figure); with neither, DCRE stays NaN.
    ``T_est`` None means no prediction: every error stays NaN.
    """
    if T_est is None:
        return FrameErrors(predicted=False)
    T_est = _check_pose(T_est, "T_est")
    T_gt = _check_pose(T_gt, "T_gt")
    out = FrameErrors(
        predicted=True,
        translation_m=translation_error_m(T_est, T_gt),
        rotation_deg=rotation_error_deg(T_est, T_gt),
    )
    if render_depth is not None:
        depth = render_depth(T_gt, intrinsics)
    else:
        depth = sensor_depth
    if depth is not None:
        out.dcre = dcre(T_est, T_gt, depth, intrinsics)
    return out


@dataclass
class MetricsSummary:
    """RIO-10 summary of a set of frames with ground truth (fractions of ``n_frames``).

    DCRE-based fields are None when no DCRE could be computed for any prediction (no depth source).
    Median errors are over the frames with a prediction (None if there is none); the ``_all``
    medians over every frame, failures counted as infinite. ``n_correct + n_accepted_wrong +
    n_failed == n_frames``; ``n_gross_wrong`` counts the grossly wrong among the accepted-but-wrong.
    """

    n_frames: int
    n_predicted: int
    pose_5cm5deg: float
    dcre_005: float | None
    dcre_015: float | None
    outlier_05: float | None
    na: float
    score: float | None
    median_translation_m: float | None
    median_rotation_deg: float | None
    median_dcre: float | None
    n_correct: int = 0
    n_accepted_wrong: int = 0
    n_gross_wrong: int = 0
    n_failed: int = 0
    accepted_wrong: float = 0.0
    gross_wrong: float = 0.0
    median_translation_m_all: float | None = None
    median_rotation_deg_all: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def _median_or_none(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else None


def summarize(
    predicted: Sequence[bool] | np.ndarray,
    translation_m: Sequence[float] | np.ndarray,
    rotation_deg: Sequence[float] | np.ndarray,
    dcre_values: Sequence[float] | np.ndarray,
) -> MetricsSummary:
    """RIO-10 summary over N frames with ground truth.

    Args:
        predicted: (N,) bool, a pose was submitted (False = missing or failed: N/A).
        translation_m, rotation_deg, dcre_values: (N,) float errors, NaN where not predicted.
            A predicted frame whose DCRE is NaN (its rendered depth was empty) counts as within no
            DCRE threshold and as no outlier.
    """
    pred = np.asarray(predicted, dtype=bool)
    t = np.asarray(translation_m, dtype=np.float64)
    r = np.asarray(rotation_deg, dtype=np.float64)
    d = np.asarray(dcre_values, dtype=np.float64)
    n = len(pred)
    if not (len(t) == len(r) == len(d) == n):
        raise ValueError(f"summarize: arrays differ in length ({n}, {len(t)}, {len(r)}, {len(d)})")
    if n == 0:
        raise ValueError("summarize: no frames with ground truth to evaluate")
    with np.errstate(invalid="ignore"):
        pose_ok = pred & (t < POSE_THRESHOLD_M) & (r < POSE_THRESHOLD_DEG)
        have_dcre = pred & np.isfinite(d)
        d005 = have_dcre & (d < DCRE_THRESHOLDS[0])
        d015 = have_dcre & (d < DCRE_THRESHOLDS[1])
        outl = have_dcre & (d >= OUTLIER_THRESHOLD)
        gross = pred & ((t > GROSS_THRESHOLD_M) | (r > GROSS_THRESHOLD_DEG) | (have_dcre & (d >= OUTLIER_THRESHOLD)))
    wrong = pred & ~pose_ok
    any_dcre = bool(have_dcre.any()) or not pred.any()
    dcre_005 = float(d005.sum() / n) if any_dcre else None
    outlier_05 = float(outl.sum() / n) if any_dcre else None
    return MetricsSummary(
        n_frames=n,
        n_predicted=int(pred.sum()),
        pose_5cm5deg=float(pose_ok.sum() / n),
        dcre_005=dcre_005,
        dcre_015=float(d015.sum() / n) if any_dcre else None,
        outlier_05=outlier_05,
        na=float((~pred).sum() / n),
        score=(1.0 + dcre_005 - outlier_05) if any_dcre else None,
        median_translation_m=_median_or_none(t[pred]),
        median_rotation_deg=_median_or_none(r[pred]),
        median_dcre=_median_or_none(d[pred]),
        n_correct=int(pose_ok.sum()),
        n_accepted_wrong=int(wrong.sum()),
        n_gross_wrong=int(gross.sum()),
        n_failed=int((~pred).sum()),
        accepted_wrong=float(wrong.sum() / n),
        gross_wrong=float(gross.sum() / n),
        median_translation_m_all=float(np.median(np.where(pred, t, np.inf))),
        median_rotation_deg_all=float(np.median(np.where(pred, r, np.inf))),
    )


def summarize_errors(errors: Sequence[FrameErrors]) -> MetricsSummary:
    """:func:`summarize` over a list of :class:`FrameErrors`."""
    return summarize(
        [e.predicted for e in errors],
        [e.translation_m for e in errors],
        [e.rotation_deg for e in errors],
        [e.dcre for e in errors],
    )
