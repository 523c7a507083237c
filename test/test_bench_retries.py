"""bench_retries assembles the answer of ``retries = r`` from single draws: the first accepted draw
among the first r + 1, with the time of every draw it took."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_retries import outcome, summarize  # noqa: E402


def test_retries_r_take_the_first_accepted_of_r_plus_one_draws():
    rows = [  # (outcome, ms, flagged uncertain) per draw
        [("ok", 100.0, False)],                                              # found at once
        [("failed", 200.0, False), ("ok", 150.0, False)],                    # found by the first retry
        [("failed", 200.0, False), ("failed", 210.0, False), ("wrong", 220.0, True)],  # wrong (flagged), second retry
        [("failed", 300.0, False), ("gross", 250.0, False)],                 # grossly wrong at the first retry
    ]
    r0, r1, r2 = (summarize(rows, r) for r in (0, 1, 2))
    assert (r0["pose_5cm5deg"], r0["accepted_wrong"], r0["gross_wrong"], r0["failed"]) == (0.25, 0, 0, 3)
    assert (r1["pose_5cm5deg"], r1["accepted_wrong"], r1["gross_wrong"], r1["failed"]) == (0.5, 1, 1, 1)
    assert (r2["pose_5cm5deg"], r2["accepted_wrong"], r2["gross_wrong"], r2["failed"]) == (0.5, 2, 1, 0)
    # Flagged counts only accepted wrong answers that say `uncertain`.
    assert (r0["wrong_flagged"], r1["wrong_flagged"], r2["wrong_flagged"]) == (0, 0, 1)
    # A frame's time is that of the draws it took.
    assert r0["median_ms"] == np.median([100, 200, 200, 300])
    assert r1["median_ms"] == np.median([100, 350, 410, 550])
    assert r2["median_ms"] == np.median([100, 350, 630, 550])


def test_outcome_separates_right_wrong_and_grossly_wrong_poses():
    truth = np.eye(4)
    frame = SimpleNamespace(T_world_cam=truth)

    def at(dx):
        T = np.eye(4)
        T[0, 3] = dx
        return SimpleNamespace(success=True, T_world_cam=T)

    assert outcome(at(0.049), frame) == "ok"
    assert outcome(at(0.06), frame) == "wrong"
    assert outcome(at(0.30), frame) == "gross"
    assert outcome(SimpleNamespace(success=False, T_world_cam=None), frame) == "failed"
