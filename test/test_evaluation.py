import csv
import json

import numpy as np
import pytest

from nr_reloc.camera import Intrinsics
from nr_reloc.evaluation.report import evaluate, submission_line, summary_markdown
from nr_reloc.evaluation.writer import write_report
from nr_reloc.frame import Frame
from nr_reloc.geometry import pose_from_quat_trans, se3_exp
from nr_reloc.result import RelocalizationResult

INTR = Intrinsics(fx=100.0, fy=100.0, cx=79.5, cy=59.5, width=160, height=120)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ListSequence:
    def __init__(self, frames, name="toy"):
        self.frames, self.name = frames, name

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def __iter__(self):
        return iter(self.frames)


def make_frames():
    frames = []
    for i in range(6):
        T = se3_exp(np.array([0.1 * i, 0.02 * i, 0.0, 0.0, 0.05 * i, 0.0]))
        frames.append(
            Frame(
                color=np.zeros((120, 160, 3), np.uint8), depth=np.full((120, 160), 2.0, np.float32),
                intrinsics=INTR, T_world_cam=None if i == 5 else T, frame_id=f"seq01_02/frame-{i:06d}",
                timestamp=i / 30,
            )
        )
    return frames


class ScriptedRelocalizer:
    """Answers each frame with a fixed perturbation of its pose (the test knows the expected errors)."""

    def __init__(self, truth):
        self.truth = truth  # frame_id -> true pose (also for frames whose Frame hides it)

    def relocalize(self, frame):
        i = int(frame.frame_id[-6:])
        T = self.truth[frame.frame_id]
        timings = {"routing": 10.0 + i, "ransac": 5.0, "refine": 2.0, "total": 17.0 + i}
        if i == 1:
            T = T @ se3_exp(np.array([0.1, 0, 0, 0, 0, 0]))  # 10 cm off -> 5 px on the 2 m plane
        if i == 2:
            # a failure's flag means nothing: it must not be counted as a flagged pose
            return RelocalizationResult(False, "too few inliers", T_world_cam=T @ se3_exp(np.full(6, 0.01)), timings_ms=timings,
                                        uncertain=True)
        if i == 3:
            T = T @ se3_exp(np.array([0, 0, 0, 0, np.radians(10.0), 0]))
        # frames 1 (10 cm off) and 4 (exact) are accepted but flagged too uncertain to use
        return RelocalizationResult(True, "ok", T_world_cam=T, timings_ms=timings, n_inliers=100, fitness=0.9, uncertain=i in (1, 4))


def constant_plane_render(T_world_cam, intrinsics):
    return np.full((intrinsics.height, intrinsics.width), 2.0, np.float32)


def test_submission_line_format():
    T = pose_from_quat_trans(np.array([0.5, 0.5, -0.5, 0.5]), np.array([1.0, -2.5, 0.25]))
    line = submission_line("seq01_03/frame-000042", T)
    fields = line.split()
    assert fields[0] == "seq01_03/frame-000042"
    assert len(fields) == 8
    np.testing.assert_allclose([float(x) for x in fields[1:]], [0.5, 0.5, -0.5, 0.5, 1.0, -2.5, 0.25], atol=1e-9)
    # qw is made non-negative, the same rotation either way
    T2 = pose_from_quat_trans(np.array([-0.5, -0.5, 0.5, -0.5]), np.zeros(3))
    assert float(submission_line("f", T2).split()[1]) == pytest.approx(0.5)


def test_evaluate_writes_consistent_outputs(tmp_path):
    frames = make_frames()
    truth = {f.frame_id: se3_exp(np.array([0.1 * i, 0.02 * i, 0.0, 0.0, 0.05 * i, 0.0])) for i, f in enumerate(frames)}
    report = evaluate(
        ScriptedRelocalizer(truth), ListSequence(frames), render_depth=constant_plane_render,
        progress=False, method="scripted",
    )
    write_report(report, tmp_path)
    s = report.summary_dict()
    # 5 frames with ground truth: 0 exact, 1 10 cm off, 2 failed, 3 rotated 10 deg, 4 exact
    assert s["n_frames"] == 6 and s["n_with_ground_truth"] == 5 and s["n_success"] == 5
    assert s["pose_5cm5deg"] == pytest.approx(2 / 5)
    assert s["na"] == pytest.approx(1 / 5)
    assert s["dcre_005"] == pytest.approx(3 / 5)  # 0, 0.025 and 0 are below 0.05; the 10 deg turn is not
    assert s["dcre_015"] == pytest.approx(4 / 5)
    assert s["outlier_05"] == 0.0
    assert s["score"] == pytest.approx(1.6)
    assert s["median_ms"]["routing"] == pytest.approx(12.5)  # median of 10..15
    assert s["median_ms"]["total"] == pytest.approx(19.5)
    assert s["dcre_depth"] == "rendered"
    # what users care about: 2 correct, 2 accepted but wrong (10 cm, 10 deg), 1 honest failure
    assert s["counts"]["correct"] == 2 and s["counts"]["accepted_wrong"] == 2 and s["counts"]["failed"] == 1
    assert s["accepted_wrong"] == pytest.approx(2 / 5)
    assert s["medians"]["accepted_frames"]["translation_m"] == pytest.approx(0.0, abs=1e-9)
    # flagged poses stay accepted and scored; the summary says how many, and how many were wrong
    assert s["n_uncertain"] == 2 and s["n_uncertain_wrong"] == 1

    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(s))

    rows = list(csv.DictReader(open(tmp_path / "frames.csv")))
    assert [r["frame_id"] for r in rows] == [f.frame_id for f in frames]
    assert rows[1]["translation_m"] != "" and float(rows[1]["translation_m"]) == pytest.approx(0.1)
    assert float(rows[1]["dcre"]) == pytest.approx(0.025)
    assert rows[2]["success"] == "0" and rows[2]["reason"] == "too few inliers"
    assert rows[2]["translation_m"] == "" and rows[2]["candidate_translation_m"] != ""
    assert float(rows[3]["rotation_deg"]) == pytest.approx(10.0)
    assert rows[5]["has_ground_truth"] == "0" and rows[5]["translation_m"] == "" and rows[5]["success"] == "1"
    assert float(rows[0]["ms_refine"]) == 2.0 and "ms_wall" in rows[0]
    assert [r["uncertain"] for r in rows] == ["0", "1", "", "0", "1", "0"]

    lines = (tmp_path / "submission.txt").read_text().splitlines()
    # every accepted pose is submitted, also the frame without ground truth; the failure is not
    assert [ln.split()[0] for ln in lines] == [frames[i].frame_id for i in (0, 1, 3, 4, 5)]
    q_t = np.array([float(x) for x in lines[-1].split()[1:]])
    np.testing.assert_allclose(pose_from_quat_trans(q_t[:4], q_t[4:]), truth[frames[5].frame_id], atol=1e-6)

    import matplotlib.image as mpimg

    for name in ("trajectory.png", "error_curves.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == PNG_MAGIC
        img = mpimg.imread(tmp_path / name)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.01  # something was drawn

    md = (tmp_path / "summary.md").read_text()
    assert "| scripted | 5 | 0.400 |" in md


def test_evaluate_counts_invalid_success_as_failure_and_without_depth_source():
    frames = make_frames()[:2]

    class Broken:
        def relocalize(self, frame):
            return RelocalizationResult(True, "ok", T_world_cam=np.full((4, 4), np.nan))

    report = evaluate(Broken(), ListSequence(frames), progress=False)
    s = report.summary_dict()
    assert s["na"] == 1.0 and s["pose_5cm5deg"] == 0.0
    assert s["score"] == 1.0  # no predictions: nothing inside DCRE(0.05) and nothing an outlier
    assert "invalid pose" in report.records[0].reason
    assert report.submission_lines() == []
    assert "total" in s["median_ms"]  # falls back to wall time


def test_summary_markdown_rows():
    md = summary_markdown({
        "nr": {"n_with_ground_truth": 40, "pose_5cm5deg": 0.9, "dcre_005": 0.8, "dcre_015": 0.9, "outlier_05": 0.05,
               "na": 0.0, "score": 1.75, "median_translation_m": 0.021, "median_rotation_deg": 1.3, "n_uncertain": 3,
               "median_ms": {"total": 420.0}},
        "baseline": {"n_with_ground_truth": 40, "pose_5cm5deg": 0.4, "dcre_005": None, "na": 0.5, "median_ms": {}},
    })
    lines = md.strip().splitlines()
    assert len(lines) == 4
    assert lines[2] == "| nr | 40 | 0.900 | 0.800 | 0.900 | 0.050 | 0.000 | 1.750 | 2.1 | 1.30 | n/a | n/a | n/a | 3 | 420 |"
    assert "| baseline | 40 | 0.400 | n/a |" in lines[3]
