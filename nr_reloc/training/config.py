"""How the routing networks are trained (:class:`TrainingConfig`), and the schedules shipped with the
network presets (:data:`DEFAULT_TRAINING`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from nr_reloc.configtools import ConfigError, config_from_dict


@dataclass
class TrainingConfig:
    """How the routing networks are trained.

    Attributes:
        frame_step: use every ``frame_step``-th mapping frame.
        stride: sub-image stride (pixels); routing at query time uses the same.
        normal_window: plane-fit window (sub-image pixels) for normals.
        batch_size: (query, node) samples per optimisation step, over all processes.
        epochs: epochs per level (an int, or one value per routing level).
        steps_per_epoch: optimisation steps per epoch.
        lr: Adam learning rate; betas (0.9, 0.999).
        lr_step_epochs, lr_gamma: the learning rate is multiplied by ``lr_gamma`` every ``lr_step_epochs``.
        outlier_labels: train the outlier class (from depth 1 on); False for the ablation.
        outlier_fraction: fraction of samples given another node's identity and the outlier label.
        jitter_gain, jitter_bias: colour jitter, per sample ``c * U(1 - g, 1 + g) + U(-b, b)`` per channel.
        seed: base of every random stream (per level, epoch and rank, so a resumed run repeats itself).
        device: "auto" (GPU if present), "cpu" or "cuda".
        occluder_copies: occluded copies of each used mapping frame added to the training data (0: off,
            as in the paper). Needs ``outlier_labels``.
        occluder_coverage: (low, high) fraction of a copy's valid pixels the pasted occluders cover.
        occluder_seed: the k-th occluded copy is pasted with ``numpy.random.default_rng(occluder_seed + k)``.
            The default (10,000,000) keeps training occluders apart from the ones the benches evaluate on
            (seeds below 1,000,000: frame index + 100003 x occluder set).
        occluder_sample_fraction: fraction of each batch drawn from pasted pixels (occluders and moved
            structure, when there are any); each is shown with a random node of the level and the outlier
            label. 0.3 rejected more changed pixels of the demo room than 0.15 at a static rate under 10 %
            (bench_neural_tree --part outliers).
        moved_copies: copies of each used mapping frame with moved structure pasted in (a patch of another
            used mapping frame at a place at least ``moved_min_shift_m`` from where it is, covering
            ``occluder_coverage`` of the valid pixels), added to the training data (0: off, as in the
            paper). Needs ``outlier_labels``. A frame's occluded copies come first, then its moved ones.
            Off by default: on the demo room it rejected more static pixels for every changed one it
            added, alone or with occluders, whether the patch was cut as a rectangle or as one surface
            segment (the rectangle did less harm; bench_neural_tree --part outliers, bench/README.md).
        moved_seed: the k-th moved copy is pasted with ``numpy.random.default_rng(moved_seed + k)``. The
            default (20,000,000) keeps these apart from the training occluders (``occluder_seed`` + k) and
            from every seed the benches evaluate on (below 1,000,000).
        moved_min_shift_m: least distance (metres) between a pasted point and where that structure is.
        revealed_copies: copies of each used mapping frame in which what stands in front inside a
            rectangle is replaced by the surfaces around it continued, where those lie off the scene
            model (no model point within 3 cm), as a removed or moved object leaves surfaces no mapping
            frame saw (:func:`nr_reloc.datasets.occluders.remove_foreground`); their pixels are
            outliers (0: off, as in the paper). Needs ``outlier_labels``; comes after a frame's occluded
            and moved copies. Off by default: on the demo room the tree learned to reject the generated
            surfaces (85 % of fresh ones) but not the true revealed walls (1 %), and it rejected more
            static pixels (bench_neural_tree --part outliers, bench/README.md).
        revealed_coverage: (low, high) fraction of a revealed copy's valid pixels replaced.
        revealed_seed: the k-th revealed copy is drawn with ``numpy.random.default_rng(revealed_seed + k)``,
            apart from the other training seeds and from every seed the benches evaluate on.
    """

    frame_step: int = 2
    stride: int = 4
    normal_window: int = 5
    batch_size: int = 256
    epochs: Any = 8
    steps_per_epoch: int = 250
    lr: float = 1e-3
    lr_step_epochs: int = 3
    lr_gamma: float = 0.5
    outlier_labels: bool = True
    outlier_fraction: float = 0.25
    jitter_gain: float = 0.2
    jitter_bias: float = 0.08
    seed: int = 0
    device: str = "auto"
    occluder_copies: int = 0
    occluder_coverage: Any = (0.1, 0.3)
    occluder_seed: int = 10_000_000
    occluder_sample_fraction: float = 0.3
    moved_copies: int = 0
    moved_seed: int = 20_000_000
    moved_min_shift_m: float = 0.5
    revealed_copies: int = 0
    revealed_coverage: Any = (0.05, 0.3)
    revealed_seed: int = 30_000_000

    def __post_init__(self) -> None:
        # Types first: a YAML typo ("x", 1e-3 as a string) must fail here, not hours into training.
        for name in ("frame_step", "stride", "normal_window", "batch_size", "steps_per_epoch", "lr_step_epochs", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"TrainingConfig.{name} must be an integer, got {v!r}")
        for name in ("occluder_copies", "occluder_seed", "moved_copies", "moved_seed", "revealed_copies", "revealed_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"TrainingConfig.{name} must be an integer >= 0, got {v!r}")
        for name in ("lr", "lr_gamma", "outlier_fraction", "jitter_gain", "jitter_bias", "occluder_sample_fraction",
                     "moved_min_shift_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ConfigError(f"TrainingConfig.{name} must be a finite number, got {v!r}")
        if not isinstance(self.outlier_labels, bool):
            raise ConfigError(f"TrainingConfig.outlier_labels must be true or false, got {self.outlier_labels!r}")
        epochs = list(self.epochs) if isinstance(self.epochs, (list, tuple)) else [self.epochs]
        if not epochs or any(isinstance(e, bool) or not isinstance(e, int) or e < 1 for e in epochs):
            raise ConfigError(f"TrainingConfig.epochs must be an integer >= 1 or a list of them, got {self.epochs!r}")
        if self.lr <= 0 or self.lr_gamma <= 0 or self.lr_step_epochs < 1 or self.normal_window < 1 or self.seed < 0:
            raise ConfigError("TrainingConfig: lr > 0, lr_gamma > 0, lr_step_epochs >= 1, normal_window >= 1, seed >= 0")
        if self.frame_step < 1 or self.stride < 1 or self.batch_size < 1 or self.steps_per_epoch < 1:
            raise ConfigError("TrainingConfig: frame_step, stride, batch_size, steps_per_epoch must be >= 1")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ConfigError(f"TrainingConfig.outlier_fraction must be in [0, 1), got {self.outlier_fraction}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"TrainingConfig.device must be auto, cpu or cuda, got {self.device!r}")
        if isinstance(self.epochs, tuple):
            self.epochs = list(self.epochs)
        for name in ("occluder_coverage", "revealed_coverage"):
            try:
                cov = [float(x) for x in getattr(self, name)]
            except (TypeError, ValueError):
                cov = []
            if len(cov) != 2 or not 0.0 < cov[0] <= cov[1] < 1.0:
                raise ConfigError(f"TrainingConfig.{name} must be (low, high) with 0 < low <= high < 1, "
                                  f"got {getattr(self, name)!r}")
            setattr(self, name, cov)
        if self.occluder_copies < 0:
            raise ConfigError(f"TrainingConfig.occluder_copies must be >= 0, got {self.occluder_copies}")
        if not 0.0 <= self.occluder_sample_fraction < 1.0:
            raise ConfigError("TrainingConfig.occluder_sample_fraction must be in [0, 1), "
                              f"got {self.occluder_sample_fraction}")
        if self.occluder_copies > 0 and not self.outlier_labels:
            raise ConfigError("TrainingConfig.occluder_copies needs outlier_labels (occluders train the outlier class)")
        if self.moved_min_shift_m <= 0:
            raise ConfigError(f"TrainingConfig.moved_min_shift_m must be > 0, got {self.moved_min_shift_m}")
        if self.moved_copies > 0 and not self.outlier_labels:
            raise ConfigError("TrainingConfig.moved_copies needs outlier_labels (moved structure trains the outlier class)")
        if self.revealed_copies > 0 and not self.outlier_labels:
            raise ConfigError("TrainingConfig.revealed_copies needs outlier_labels (revealed surfaces train the outlier class)")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "TrainingConfig":
        return config_from_dict(cls, d)

    def epochs_for(self, depth: int) -> int:
        if isinstance(self.epochs, (list, tuple)):
            return int(self.epochs[min(depth, len(self.epochs) - 1)])
        return int(self.epochs)


# Training schedules shipped with the network presets (nr_reloc.routing.PRESETS). "cpu" was sized by
# measurement on a shared 2-core machine (bench/bench_neural_tree.py): 18,000 steps of 128 samples took
# about 5 min with one torch thread; "paper" is the authors' schedule (60-80 epochs of 1000 steps per level).
DEFAULT_TRAINING: dict[str, dict[str, Any]] = {
    "cpu": {"frame_step": 2, "batch_size": 128, "epochs": 12, "steps_per_epoch": 500, "lr_step_epochs": 3},
    "paper": {"frame_step": 1, "batch_size": 256, "epochs": [60, 60, 60, 70, 80], "steps_per_epoch": 1000,
              "lr_step_epochs": 20},
}
