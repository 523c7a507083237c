"""Write an :class:`~nr_reloc.evaluation.report.EvaluationReport` into a directory.

:func:`write_report` writes

- ``frames.csv``: one row per frame: id, ground truth present, success, reason, errors, DCRE,
  1-sigma position / rotation and whether the accepted pose was flagged ``uncertain``, per-stage
  timings (ms);
- ``summary.json``: :meth:`EvaluationReport.summary_dict`;
- ``submission.txt``: RIO-10 submission lines ``<frame_id> qw qx qy qz tx ty tz`` (camera-to-world)
  for every frame with an accepted pose, ground truth or not; failed frames are left out, which
  the benchmark counts as N/A;
- ``trajectory.png`` (top view of ground truth vs predicted camera centres) and
  ``error_curves.png`` (cumulative translation / rotation / DCRE error curves), drawn by
  :mod:`nr_reloc.evaluation.plots`;
- ``summary.md``: the summary as a Markdown table (:func:`~nr_reloc.evaluation.report.summary_markdown`).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

from nr_reloc.evaluation.plots import plot_error_curves, plot_trajectory
from nr_reloc.evaluation.report import EvaluationReport, stage_keys, summary_markdown
from nr_reloc.geometry import matrix_to_quat_wxyz


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return ""
    return f"{x:.6g}"


def write_csv(report: EvaluationReport, path: str | os.PathLike) -> Path:
    """Per-frame CSV; empty cells where a value does not exist (no ground truth, no prediction)."""
    path = Path(path)
    stages = stage_keys(k for r in report.records for k in r.timings_ms)
    header = [
        "frame_id", "has_ground_truth", "success", "reason", "translation_m", "rotation_deg", "dcre",
        "candidate_translation_m", "candidate_rotation_deg", "n_inliers", "fitness",
        "position_sigma_m", "rotation_sigma_deg", "uncertain", "qw", "qx", "qy", "qz", "tx", "ty", "tz",
    ] + [f"ms_{k}" for k in stages]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in report.records:
            e = r.errors
            pose = [""] * 7
            if r.T_world_cam is not None:
                pose = [_fmt(v) for v in (*matrix_to_quat_wxyz(r.T_world_cam[:3, :3]), *r.T_world_cam[:3, 3])]
            w.writerow(
                [
                    r.frame_id, int(r.T_gt is not None), int(r.success), r.reason,
                    _fmt(e.translation_m if e else None), _fmt(e.rotation_deg if e else None),
                    _fmt(e.dcre if e else None),
                    _fmt(r.candidate_translation_m), _fmt(r.candidate_rotation_deg), r.n_inliers, _fmt(r.fitness),
                    _fmt(r.position_sigma_m), _fmt(r.rotation_sigma_deg), int(r.uncertain) if r.success else "", *pose,
                ]
                + [_fmt(r.timings_ms.get(k)) for k in stages]
            )
    return path


def write_submission(report: EvaluationReport, path: str | os.PathLike) -> Path:
    path = Path(path)
    lines = report.submission_lines()
    path.write_text("".join(line + "\n" for line in lines))
    return path


def write_report(report: EvaluationReport, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write every output of the report into ``out_dir`` (created) and record the paths in ``report.files``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "csv": write_csv(report, out / "frames.csv"),
        "submission": write_submission(report, out / "submission.txt"),
        "trajectory_plot": plot_trajectory(report, out / "trajectory.png"),
        "error_plot": plot_error_curves(report, out / "error_curves.png"),
    }
    summary = out / "summary.json"
    summary.write_text(json.dumps(report.summary_dict(), indent=2) + "\n")
    files["summary"] = summary
    md = out / "summary.md"
    md.write_text(summary_markdown(report))
    files["markdown"] = md
    report.files = files
    return files
