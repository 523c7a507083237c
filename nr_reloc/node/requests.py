"""Service requests waiting for results of the next processed frames."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped

from nr_reloc.result import RelocalizationResult


@dataclass
class PendingRequest:
    """One service call waiting for results from the next processed frames."""

    deadline: float  # time.monotonic()
    max_attempts: int
    prior: np.ndarray | None
    attempts: int = 0
    result: RelocalizationResult | None = None
    pose_msg: PoseWithCovarianceStamped | None = None
    done: threading.Event = field(default_factory=threading.Event)

