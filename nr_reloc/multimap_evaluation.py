"""Scoring relocalization against a map set: the RIO-10 figures, and which room each answer named.

A query's ground truth is a pose in one map of the set, its *truth map*. A pose answered in
another map is not a pose in the truth map's frame at all: it is scored as an accepted pose that is
wrong beyond every threshold (translation and rotation error infinite, DCRE 1), so a wrong room
lowers Pose(5cm,5deg) and raises accepted-wrong and Outlier(0.5) as a grossly wrong pose would.
The per-frame map answers (which map, which were searched, disputed or not) are kept beside the
report and written to ``maps.csv`` / ``maps.json``.

    from nr_reloc.multimap import MultiMapRelocalizer
    from nr_reloc.multimap_evaluation import evaluate_map_set, write_map_set_report

    multi = MultiMapRelocalizer("maps/building")
    ev = evaluate_map_set(multi, frames, truth_map="kitchen")
    write_map_set_report(ev, "reports/eval_building")
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from nr_reloc.evaluation.report import EvaluationReport, evaluate
from nr_reloc.evaluation.writer import write_report
from nr_reloc.frame import Frame, FrameSequence
from nr_reloc.metrics import FrameErrors, summarize_errors
from nr_reloc.multimap import MultiMapRelocalizer, MultiMapResult
from nr_reloc.result import RelocalizationResult

#: the errors a pose answered in a map other than the truth map is scored with
WRONG_MAP_ERRORS = FrameErrors(predicted=True, translation_m=math.inf, rotation_deg=math.inf, dcre=1.0)


@dataclass
class MapAnswer:
    """Which map one frame was answered in.

    Attributes:
        frame_id: the frame.
        map_id / map_frame: the map the pose is in and its TF frame (None when the frame failed).
        truth_map: the map the frame's ground truth is in (None without ground truth).
        right_map: the pose is in the truth map (None when no pose was accepted or there is no truth map).
        top1: the truth map ranked first in retrieval (None without a truth map).
        tried: the maps the full pipeline ran on, in order.
        disputed_by: other maps that accepted the frame without clearly losing.
        uncertain: the answer was flagged uncertain.
        reason: the answer's reason.
    """

    frame_id: str
    map_id: str | None
    map_frame: str | None
    truth_map: str | None
    right_map: bool | None
    top1: bool | None
    tried: list[str]
    disputed_by: list[str]
    uncertain: bool
    reason: str


@dataclass
class MapSetEvaluation:
    """:func:`evaluate_map_set`'s result: the RIO-10 report (wrong-map poses scored as grossly wrong)
    and one :class:`MapAnswer` per frame, in the report's order."""

    report: EvaluationReport
    answers: list[MapAnswer]
    files: dict[str, Path] = field(default_factory=dict)

    def summary_dict(self) -> dict[str, Any]:
        """``frames``, ``accepted``, ``right_map`` / ``wrong_map_accepted`` (accepted poses in the truth
        map / in another), ``right_map_fraction`` (of accepted poses with a truth map; None if none),
        ``no_map`` (frames no map accepted), ``uncertain``, ``retrieval_top1`` (fraction of frames with
        a truth map that ranked it first; None if none)."""
        judged = [a for a in self.answers if a.right_map is not None]
        ranked = [a for a in self.answers if a.top1 is not None]
        right = sum(bool(a.right_map) for a in judged)
        return {
            "frames": len(self.answers),
            "accepted": sum(a.map_id is not None for a in self.answers),
            "right_map": right,
            "wrong_map_accepted": len(judged) - right,
            "right_map_fraction": right / len(judged) if judged else None,
            "no_map": sum(a.reason == "no_map" for a in self.answers),
            "uncertain": sum(a.uncertain for a in self.answers),
            "retrieval_top1": sum(bool(a.top1) for a in ranked) / len(ranked) if ranked else None,
        }


class _AnsweringRelocalizer:
    """The set's relocalizer seen as one map's (frame -> RelocalizationResult), keeping each answer."""

    def __init__(self, multi: MultiMapRelocalizer, map_id: str | None):
        self.multi, self.map_id = multi, map_id
        self.answers: list[MultiMapResult] = []

    def relocalize(self, frame: Frame) -> RelocalizationResult:
        answer = self.multi.relocalize(frame, map_id=self.map_id)
        self.answers.append(answer)
        return answer.result


def evaluate_map_set(
    multi: MultiMapRelocalizer,
    frames: FrameSequence,
    truth_map: str | None,
    *,
    map_id: str | None = None,
    render_depth: Callable | None = None,
    progress: bool = True,
    sensor_depth_fallback: bool = False,
    method: str = "nr",
    on_answer: Callable[[Frame, MultiMapResult], None] | None = None,
) -> MapSetEvaluation:
    """Relocalize every frame of ``frames`` against the set and score it.

    Args:
        multi: the set's relocalizer.
        frames: the query sequence; its ground truth (where it has any) is in ``truth_map``'s frame.
        truth_map: the map of the set the ground truth is in (None: the frames have no ground truth
            to score; map answers are still kept).
        map_id: restrict every frame's search to this map (as a caller that knows the room would).
        render_depth: ``render_depth(T_world_cam, intrinsics) -> (H, W)`` depth of the truth map's scene
            model, for DCRE (see :func:`nr_reloc.evaluation.report.evaluate`).
        progress, sensor_depth_fallback, method: as for :func:`~nr_reloc.evaluation.report.evaluate`.
        on_answer: called with ``(frame, answer)`` after each frame.
    Raises:
        MapSetError: ``truth_map`` or ``map_id`` is not a map of the set.
    """
    for name in (truth_map, map_id):
        if name is not None:
            multi.map_set.entry(name)  # raises MapSetError naming the set's maps
    adapter = _AnsweringRelocalizer(multi, map_id)
    hook = None
    if on_answer is not None:
        def hook(frame: Frame, _result: RelocalizationResult) -> None:
            on_answer(frame, adapter.answers[-1])
    report = evaluate(adapter, frames, render_depth=render_depth, progress=progress,
                      sensor_depth_fallback=sensor_depth_fallback, method=method, on_result=hook)
    answers = []
    for rec, a in zip(report.records, adapter.answers):
        right = None if truth_map is None or not rec.success else a.map_id == truth_map
        if right is False and rec.errors is not None:
            rec.errors = replace(WRONG_MAP_ERRORS)  # a record of its own, not the shared constant
        ranked = [c.map_id for c in a.candidates]
        answers.append(MapAnswer(rec.frame_id, a.map_id, a.map_frame, truth_map, right,
                                 None if truth_map is None or not ranked else ranked[0] == truth_map,
                                 a.tried, list(a.disputed_by), bool(a.success and a.uncertain), a.reason))
    scored = [r.errors for r in report.records if r.errors is not None]
    report.metrics = summarize_errors(scored) if scored else None
    report.map_intrinsics = []  # the set's maps may have different cameras: not one map's to report
    return MapSetEvaluation(report, answers)


def truth_scene_depth(multi: MultiMapRelocalizer, truth_map: str) -> Callable:
    """``render_depth`` of the truth map's scene model (loaded apart from the set's budget: the
    relocalizer may evict that map while the report still renders in it)."""
    from nr_reloc.scene import SceneModel

    return SceneModel.load(multi.map_set.entry(truth_map).path).render_depth


def write_map_set_report(ev: MapSetEvaluation, out_dir: str | Path) -> dict[str, Path]:
    """Write the report (:func:`nr_reloc.evaluation.writer.write_report`) plus ``maps.csv`` (one row
    per frame: ``frame_id``, ``truth_map``, ``map_id``, ``map_frame``, ``right_map``, ``top1``,
    ``uncertain``, ``tried``, ``disputed_by``, ``reason``) and ``maps.json``
    (:meth:`MapSetEvaluation.summary_dict`). Returns every written file by kind."""
    out = Path(out_dir)
    files = dict(write_report(ev.report, out))
    cols = ("frame_id", "truth_map", "map_id", "map_frame", "right_map", "top1", "uncertain", "tried", "disputed_by", "reason")
    rows = [[a.frame_id, a.truth_map or "", a.map_id or "", a.map_frame or "",
             "" if a.right_map is None else int(a.right_map), "" if a.top1 is None else int(a.top1), int(a.uncertain),
             " ".join(a.tried), " ".join(a.disputed_by), a.reason] for a in ev.answers]
    files["maps_csv"] = out / "maps.csv"
    with open(files["maps_csv"], "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        w.writerows(rows)
    files["maps_summary"] = out / "maps.json"
    files["maps_summary"].write_text(json.dumps(ev.summary_dict(), indent=2) + "\n")
    ev.report.files.update({k: files[k] for k in ("maps_csv", "maps_summary")})
    ev.files = files
    return files


__all__ = ["MapAnswer", "MapSetEvaluation", "WRONG_MAP_ERRORS", "evaluate_map_set", "truth_scene_depth",
           "write_map_set_report"]
