"""Plots of an :class:`~nr_reloc.evaluation.report.EvaluationReport`, as
:func:`~nr_reloc.evaluation.writer.write_report` writes them: ``trajectory.png`` (:func:`plot_trajectory`,
a top view of ground-truth and predicted camera centres) and ``error_curves.png``
(:func:`plot_error_curves`, cumulative translation / rotation / DCRE error curves with the RIO-10
thresholds). matplotlib is imported only when a plot is drawn (Agg backend).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nr_reloc.metrics import DCRE_THRESHOLDS, OUTLIER_THRESHOLD, POSE_THRESHOLD_DEG, POSE_THRESHOLD_M, pose_correct

if TYPE_CHECKING:
    from nr_reloc.evaluation.report import EvaluationReport


def _up_axis(Ts: list[np.ndarray]) -> np.ndarray:
    # Hand-held and robot cameras are mostly upright: the mean of the cameras' "up" (-y of the
    # optical frame) is a good world up without assuming the dataset's axis convention.
    up = -np.mean([T[:3, 1] for T in Ts], axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def _plane_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def plot_trajectory(report: EvaluationReport, path: str | os.PathLike) -> Path:
    """Top view (projected along the estimated world up) of ground-truth and predicted camera centres.

    Accepted predictions are dots coloured green (within 5 cm / 5 deg) or red, each joined to its
    ground-truth centre by a thin line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    gt = [r.T_gt for r in report.records if r.T_gt is not None]
    pred = [r for r in report.records if r.T_world_cam is not None]
    poses = gt or [r.T_world_cam for r in pred]
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=100)
    if poses:
        e1, e2 = _plane_basis(_up_axis(poses))
        P = np.array([[e1, e2]])[0]  # (2, 3)
        if gt:
            c = np.array([T[:3, 3] for T in gt]) @ P.T
            ax.plot(c[:, 0], c[:, 1], "-", color="0.4", lw=1.2, label="ground truth")
            ax.plot(c[:, 0], c[:, 1], ".", color="0.4", ms=3)
        good_label = bad_label = nogt_label = True
        for r in pred:
            p = r.T_world_cam[:3, 3] @ P.T
            ok = r.errors is not None and pose_correct(r.errors.translation_m, r.errors.rotation_deg)
            if r.T_gt is not None:
                g = r.T_gt[:3, 3] @ P.T
                ax.plot([g[0], p[0]], [g[1], p[1]], "-", color="tab:green" if ok else "tab:red", lw=0.6, alpha=0.7)
            if r.errors is None:
                color, label = "tab:blue", ("predicted (no ground truth)" if nogt_label else None)
                nogt_label = False
            elif ok:
                color, label = "tab:green", ("predicted (5 cm, 5 deg)" if good_label else None)
                good_label = False
            else:
                color, label = "tab:red", ("predicted (worse)" if bad_label else None)
                bad_label = False
            ax.plot(p[0], p[1], "o", color=color, ms=4, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    n_ok = sum(r.success for r in report.records)
    ax.set_title(f"{report.method} on {report.sequence}:\n{n_ok}/{len(report.records)} frames localized", fontsize=9)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


def plot_error_curves(report: EvaluationReport, path: str | os.PathLike) -> Path:
    """Cumulative curves: fraction of all frames with ground truth whose error is <= x, for translation
    (cm), rotation (deg) and DCRE. Missing predictions never count, so curves end below 1 when some
    frames failed. Dashed lines mark the RIO-10 thresholds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    errs = [r.errors for r in report.records if r.errors is not None]
    n = len(errs)
    specs = [
        ("translation error (cm)", [e.translation_m * 100 for e in errs], 50.0, [POSE_THRESHOLD_M * 100]),
        ("rotation error (deg)", [e.rotation_deg for e in errs], 30.0, [POSE_THRESHOLD_DEG]),
        ("DCRE", [e.dcre for e in errs], 1.0, [*DCRE_THRESHOLDS, OUTLIER_THRESHOLD]),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), dpi=100)
    for ax, (label, vals, xmax, marks) in zip(axes, specs):
        v = np.sort(np.array([x for x in vals if x is not None and math.isfinite(x)], dtype=np.float64))
        if n and len(v):
            x = np.concatenate([[0.0], v, [max(xmax, v[-1])]])
            y = np.concatenate([[0.0], np.arange(1, len(v) + 1) / n, [len(v) / n]])
            ax.step(x, y, where="post", color="tab:blue")
        for m in marks:
            ax.axvline(m, color="0.5", ls="--", lw=0.8)
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of frames")
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"{report.method} on {report.sequence} ({n} frames with ground truth)")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path
