"""Run a relocalizer over a frame sequence and score it the way RIO-10 does (no files, no plots).

:func:`evaluate` accepts any object with ``relocalize(frame) -> RelocalizationResult`` (the
neural-routing :class:`~nr_reloc.pipeline.Relocalizer`, the FPFH baseline, ...) and returns an
:class:`EvaluationReport`: one :class:`FrameRecord` per frame and the RIO-10 summary
(:mod:`nr_reloc.metrics`), with the outcome counts (correct, accepted but wrong, grossly wrong,
failed), the accepted poses flagged uncertain (``n_uncertain``, ``n_uncertain_wrong`` of them
outside 5 cm / 5 deg), labelled medians (over accepted frames, and over all frames with failures as
infinite) and median per-stage timings. :func:`summary_markdown` renders summaries as a Markdown
table, :func:`submission_line` one RIO-10 submission line.

Plots are drawn by :mod:`nr_reloc.evaluation.plots`; :func:`nr_reloc.evaluation.writer.write_report`
writes a report's files (``frames.csv``, ``summary.json``, ``submission.txt``, the plots and
``summary.md``).

A frame counts as predicted only if the result says ``success``; the pose of a rejected candidate
is kept in the record (and the CSV's ``candidate_*`` columns) for diagnosis but never scored.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol

import numpy as np

from nr_reloc.frame import Frame, FrameSequence
from nr_reloc.geometry import matrix_to_quat_wxyz, rigidity_error, rotation_error_deg, translation_error_m
from nr_reloc.metrics import (
    DCRE_THRESHOLDS, GROSS_THRESHOLD_DEG, GROSS_THRESHOLD_M, OUTLIER_THRESHOLD, POSE_THRESHOLD_DEG, POSE_THRESHOLD_M, FrameErrors, MetricsSummary,
    RenderDepth, frame_errors, pose_correct, summarize_errors,
)
from nr_reloc.result import RelocalizationResult

log = logging.getLogger(__name__)

#: stage keys reported first, in this order (others follow alphabetically)
STAGE_ORDER = ("routing", "ransac", "features", "registration", "refine", "total")


class SupportsRelocalize(Protocol):
    def relocalize(self, frame: Frame) -> RelocalizationResult: ...


@dataclass
class FrameRecord:
    """What happened on one frame.

    Attributes:
        frame_id: the frame's id (the submission line's first field).
        success: the relocalizer accepted a pose (only those are scored and submitted).
        reason: the relocalizer's explanation.
        T_world_cam: (4, 4) accepted pose, or None.
        T_candidate: (4, 4) pose of a rejected candidate (diagnostics only), or None.
        T_gt: (4, 4) ground truth, or None when the frame has none.
        errors: RIO-10 errors of the accepted pose (None when the frame has no ground truth).
        candidate_translation_m / candidate_rotation_deg: errors of a rejected candidate (NaN if none).
        timings_ms: per-stage times from the result, plus ``wall`` measured around ``relocalize``;
            ``total`` falls back to ``wall`` when the result gives none.
        position_sigma_m / rotation_sigma_deg: the result's 1-sigma position (m) / rotation (deg).
        uncertain: the pose was accepted but flagged as too uncertain to use (its sigma over
            ``confidence.max_position_sigma_m`` / ``max_rotation_sigma_deg``, with
            ``confidence.on_uncertain: flag``); False for rejected frames.
        covariance: (6,6) ROS-order covariance of the accepted pose, or None.
    """

    frame_id: str
    success: bool
    reason: str
    T_world_cam: np.ndarray | None
    T_candidate: np.ndarray | None
    T_gt: np.ndarray | None
    errors: FrameErrors | None
    candidate_translation_m: float = float("nan")
    candidate_rotation_deg: float = float("nan")
    n_inliers: int = 0
    fitness: float = 0.0
    timings_ms: dict[str, float] = field(default_factory=dict)
    position_sigma_m: float = float("nan")
    rotation_sigma_deg: float = float("nan")
    uncertain: bool = False
    covariance: np.ndarray | None = None


@dataclass
class EvaluationReport:
    """Result of :func:`evaluate`.

    Attributes:
        method: name of the evaluated method.
        sequence: name of the frame sequence.
        records: one :class:`FrameRecord` per frame, in sequence order.
        metrics: RIO-10 summary over the frames with ground truth (None if there is none).
        median_ms: median per-stage time over all frames, milliseconds.
        dcre_depth: where the DCRE depth came from: ``"rendered"``, ``"sensor"`` or ``"none"``.
        query_intrinsics / map_intrinsics: the distinct cameras of the query frames and of the map's
            mapping frames (fx, fy, cx, cy, width, height; the map's empty when it does not record them).
        files: written output files by kind (``csv``, ``summary``, ``submission``, ``trajectory_plot``,
            ``error_plot``, ``markdown``), filled by :func:`nr_reloc.evaluation.writer.write_report`;
            empty until the report is written.
    """

    method: str
    sequence: str
    records: list[FrameRecord]
    metrics: MetricsSummary | None
    median_ms: dict[str, float]
    dcre_depth: str
    files: dict[str, Path] = field(default_factory=dict)
    query_intrinsics: list[dict] = field(default_factory=list)
    map_intrinsics: list[dict] = field(default_factory=list)

    def summary_dict(self) -> dict[str, Any]:
        """The JSON summary: metric keys at top level (``pose_5cm5deg``, ``dcre_005``, ``dcre_015``,
        ``outlier_05``, ``na``, ``score``, medians), ``median_ms`` per stage, counts and thresholds."""
        out: dict[str, Any] = {
            "method": self.method,
            "sequence": self.sequence,
            "n_frames": len(self.records),
            "n_with_ground_truth": sum(r.T_gt is not None for r in self.records),
            "n_success": sum(r.success for r in self.records),
            "query_intrinsics": list(self.query_intrinsics),
            "map_intrinsics": list(self.map_intrinsics),
        }
        m = self.metrics.to_dict() if self.metrics is not None else {}
        for k in (
            "pose_5cm5deg", "dcre_005", "dcre_015", "outlier_05", "na", "score",
            "median_translation_m", "median_rotation_deg", "median_dcre",
        ):
            out[k] = m.get(k)
        counts = ("n_correct", "n_accepted_wrong", "n_gross_wrong", "n_failed")

        def finite(v):  # JSON has no infinity: a median beyond every accepted frame is written "inf"
            return "inf" if isinstance(v, float) and math.isinf(v) else v

        out["accepted_wrong"] = m.get("accepted_wrong")
        out["gross_wrong"] = m.get("gross_wrong")
        out["counts"] = {k[2:]: m.get(k) for k in counts}
        out["median_translation_m_all"] = finite(m.get("median_translation_m_all"))
        out["medians"] = {
            "accepted_frames": {"translation_m": m.get("median_translation_m"), "rotation_deg": m.get("median_rotation_deg")},
            "all_frames_failures_infinite": {"translation_m": finite(m.get("median_translation_m_all")),
                                             "rotation_deg": finite(m.get("median_rotation_deg_all"))},
        }
        sig = [r.position_sigma_m for r in self.records if r.success and math.isfinite(r.position_sigma_m)]
        out["median_position_sigma_m"] = float(np.median(sig)) if sig else None
        # Flagged poses are accepted and scored like the others; this says how many a user with
        # confidence.on_uncertain: fail would have seen as failures instead.
        flagged = [r for r in self.records if r.success and r.uncertain]
        out["n_uncertain"] = len(flagged)
        out["n_uncertain_wrong"] = sum(1 for r in flagged if r.errors is not None
                                       and not pose_correct(r.errors.translation_m, r.errors.rotation_deg))
        out["median_ms"] = dict(self.median_ms)
        out["dcre_depth"] = self.dcre_depth
        out["thresholds"] = {
            "pose_m": POSE_THRESHOLD_M, "pose_deg": POSE_THRESHOLD_DEG,
            "dcre": list(DCRE_THRESHOLDS), "outlier": OUTLIER_THRESHOLD,
            "gross_m": GROSS_THRESHOLD_M, "gross_deg": GROSS_THRESHOLD_DEG,
        }
        return out

    def submission_lines(self) -> list[str]:
        """RIO-10 submission lines for every accepted pose (see :func:`submission_line`)."""
        return [submission_line(r.frame_id, r.T_world_cam) for r in self.records if r.success]


def submission_line(frame_id: str, T_world_cam: np.ndarray) -> str:
    """``"<frame_id> qw qx qy qz tx ty tz"`` of a camera-to-world pose (RIO-10 submission format).

    ``frame_id`` is written as is (RIO-10 ids look like ``seq01_03/frame-000042``); the quaternion
    has qw >= 0.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    q = matrix_to_quat_wxyz(T[:3, :3])
    t = T[:3, 3]
    return f"{frame_id} " + " ".join(f"{x:.9g}" for x in (*q, *t))


def stage_keys(keys: Iterable[str]) -> list[str]:
    """The stage names of ``keys`` in report order: :data:`STAGE_ORDER` first, the others alphabetically."""
    keys = set(keys)
    return [k for k in STAGE_ORDER if k in keys] + sorted(keys - set(STAGE_ORDER))


def _median_timings(records: list[FrameRecord]) -> dict[str, float]:
    keys = stage_keys(k for r in records for k in r.timings_ms)
    out = {}
    for k in keys:
        vals = [r.timings_ms[k] for r in records if k in r.timings_ms and math.isfinite(r.timings_ms[k])]
        if vals:
            out[k] = float(np.median(vals))
    return out


def evaluate(
    relocalizer: SupportsRelocalize,
    frames: FrameSequence,
    render_depth: RenderDepth | None = None,
    progress: bool = True,
    *,
    sensor_depth_fallback: bool = False,
    method: str | None = None,
    on_result: Callable[[Frame, RelocalizationResult], None] | None = None,
) -> EvaluationReport:
    """Relocalize every frame of ``frames`` and score the results.

    Args:
        relocalizer: any object with ``relocalize(frame) -> RelocalizationResult``.
        frames: the query sequence; frames with ``T_world_cam`` None get submission lines but no errors.
        render_depth: ``render_depth(T_world_cam, intrinsics) -> (H, W) float32 metres`` of the scene
            model (e.g. ``SceneModel.render_depth``); the DCRE depth is rendered at the ground-truth pose.
        progress: report progress (:func:`nr_reloc.progress.progress`: a bar on a terminal, a few lines otherwise).
        sensor_depth_fallback: without ``render_depth``, compute DCRE from the frame's sensor depth
            instead (recorded as ``dcre_depth: "sensor"``). Without either, DCRE figures are None.
        method: name recorded in the summary (default: the relocalizer's class name).
        on_result: called with ``(frame, result)`` after each frame, outside the timed region
            (e.g. :meth:`nr_reloc.bags.record.ResultRecorder.add`); None calls nothing.
    """
    from nr_reloc.progress import progress as progress_bar

    if render_depth is not None:
        dcre_depth = "rendered"
    elif sensor_depth_fallback:
        dcre_depth = "sensor"
    else:
        dcre_depth = "none"
        log.warning("no render_depth given: DCRE, Outlier(0.5) and Score are not computed")
    name = method or type(relocalizer).__name__
    seq_name = getattr(frames, "name", type(frames).__name__)
    records: list[FrameRecord] = []
    cameras: list = []
    bar = progress_bar(total=len(frames), desc=f"eval {name}", unit="frame", enabled=progress)
    for i in range(len(frames)):
        frame = frames[i]
        t0 = time.perf_counter()
        result = relocalizer.relocalize(frame)
        wall_ms = (time.perf_counter() - t0) * 1e3
        records.append(_record(frame, result, wall_ms, render_depth, sensor_depth_fallback))
        if frame.intrinsics not in cameras:
            cameras.append(frame.intrinsics)
        if on_result is not None:
            on_result(frame, result)
        bar.update(1)
        ok = sum(r.success for r in records)
        bar.set_postfix(success=f"{ok}/{len(records)}")
    bar.close()

    scored = [r.errors for r in records if r.errors is not None]
    metrics = summarize_errors(scored) if scored else None
    report = EvaluationReport(
        method=name, sequence=seq_name, records=records, metrics=metrics,
        median_ms=_median_timings(records), dcre_depth=dcre_depth,
        query_intrinsics=[dataclasses.asdict(k) for k in cameras],
        map_intrinsics=[dataclasses.asdict(k) for k in getattr(getattr(relocalizer, "scene", None), "mapping_intrinsics", None) or []],
    )
    return report


def _record(
    frame: Frame,
    result: RelocalizationResult,
    wall_ms: float,
    render_depth: RenderDepth | None,
    sensor_depth_fallback: bool,
) -> FrameRecord:
    T = None if result.T_world_cam is None else np.asarray(result.T_world_cam, dtype=np.float64)
    success, reason = bool(result.success), str(result.reason)
    if success and (T is None or rigidity_error(T) is not None):
        why = "no pose" if T is None else rigidity_error(T)
        success, reason = False, f"success reported with an invalid pose ({why})"
        log.warning("%s: %s", frame.frame_id, reason)
    T_acc = T if success else None
    T_cand = None if success else (T if T is not None and rigidity_error(T) is None else None)
    T_gt = None if frame.T_world_cam is None else np.asarray(frame.T_world_cam, dtype=np.float64)
    timings = {k: float(v) for k, v in (result.timings_ms or {}).items()}
    timings["wall"] = wall_ms
    timings.setdefault("total", wall_ms)
    rec = FrameRecord(
        frame_id=frame.frame_id, success=success, reason=reason, T_world_cam=T_acc, T_candidate=T_cand,
        T_gt=T_gt, errors=None, n_inliers=int(result.n_inliers), fitness=float(result.fitness),
        timings_ms=timings, position_sigma_m=float(getattr(result, "position_sigma_m", float("nan"))),
        rotation_sigma_deg=float(getattr(result, "rotation_sigma_deg", float("nan"))),
        uncertain=success and bool(getattr(result, "uncertain", False)),
        covariance=np.asarray(result.covariance, np.float64) if success and result.covariance is not None else None,
    )
    if T_gt is not None:
        rec.errors = frame_errors(
            T_acc, T_gt, frame.intrinsics, render_depth=render_depth,
            sensor_depth=frame.depth if sensor_depth_fallback else None,
        )
        if T_cand is not None:
            rec.candidate_translation_m = translation_error_m(T_cand, T_gt)
            rec.candidate_rotation_deg = rotation_error_deg(T_cand, T_gt)
    return rec


# ------------------------------------------------------------------------------------ summary text


_TABLE_COLUMNS = (
    ("Pose(5cm,5deg)", "pose_5cm5deg", "{:.3f}"),
    ("DCRE(0.05)", "dcre_005", "{:.3f}"),
    ("DCRE(0.15)", "dcre_015", "{:.3f}"),
    ("Outlier(0.5)", "outlier_05", "{:.3f}"),
    ("N/A", "na", "{:.3f}"),
    ("Score", "score", "{:.3f}"),
    ("median t accepted (cm)", "median_translation_m", "{:.1f}"),
    ("median r accepted (deg)", "median_rotation_deg", "{:.2f}"),
    ("median t all frames (cm)", "median_translation_m_all", "{:.1f}"),
    ("accepted wrong", "accepted_wrong", "{:.3f}"),
    ("gross wrong", "gross_wrong", "{:.3f}"),
    ("flagged uncertain (n)", "n_uncertain", "{:d}"),
)


def summary_markdown(summaries: Mapping[str, Mapping[str, Any]] | EvaluationReport) -> str:
    """Markdown table, one row per method, of RIO-10 summaries (``EvaluationReport.summary_dict()``
    dicts keyed by a row name, or one report). Median errors are over accepted frames; accepted
    wrong / gross wrong are fractions of all frames, flagged uncertain a count of accepted poses.
    Adds the median total time per frame when present."""
    if isinstance(summaries, EvaluationReport):
        summaries = {summaries.method: summaries.summary_dict()}
    head = ["method", "frames"] + [c[0] for c in _TABLE_COLUMNS] + ["median ms/frame"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in summaries.items():
        cells = [str(name), str(s.get("n_with_ground_truth", s.get("n_frames", "")))]
        for _, key, fmt in _TABLE_COLUMNS:
            v = s.get(key)
            if v is None:
                cells.append("n/a")
            elif v == "inf" or (isinstance(v, float) and math.isinf(v)):
                cells.append("inf")
            else:
                cells.append(fmt.format(v * 100 if key.startswith("median_translation_m") else v))
        total = (s.get("median_ms") or {}).get("total")
        cells.append("n/a" if total is None else f"{total:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def print_summary(report: EvaluationReport | Mapping[str, Mapping[str, Any]], file=None) -> None:
    """Print :func:`summary_markdown` (to stdout by default)."""
    print(summary_markdown(report), end="", file=file or sys.stdout)
