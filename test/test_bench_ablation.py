"""The ablation bench's candidate rank: the first RANSAC candidate within 5 cm / 5 deg, 0-based."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_ablation import first_good_candidate_rank, pose_good  # noqa: E402


def _pose(yaw_deg: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_rank_is_that_of_the_first_candidate_within_both_thresholds():
    gt = _pose(30.0, (1.0, 2.0, 0.5))
    cands = np.stack([
        _pose(30.0, (1.2, 2.0, 0.5)),   # 20 cm off
        _pose(37.0, (1.0, 2.0, 0.5)),   # 7 deg off
        _pose(30.0, (1.049, 2.0, 0.5)),  # 4.9 cm, 0 deg: the first good one
        _pose(30.0, (1.0, 2.0, 0.5)),   # exact, but later
    ])
    assert first_good_candidate_rank(cands, gt) == 2
    assert first_good_candidate_rank(cands[3:], gt) == 0


def test_no_good_candidate_counts_as_the_number_of_candidates():
    gt = _pose()
    cands = np.stack([_pose(10.0), _pose(0.0, (0.06, 0, 0)), _pose(0.0, (0.0, 0.0, -0.051))])
    assert first_good_candidate_rank(cands, gt) == 3
    assert first_good_candidate_rank(np.zeros((0, 4, 4)), gt) == 0
    assert not pose_good(None, gt)
