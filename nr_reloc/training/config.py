"""How the routing networks are trained (:class:`TrainingConfig`), and the schedules shipped with the
network presets (:data:`DEFAULT_TRAINING`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from nr_reloc.config import Config, ConfigError, option


def _epochs_ok(v: Any) -> bool:
    items = list(v) if isinstance(v, (list, tuple)) else [v]
    return bool(items) and all(isinstance(e, int) and not isinstance(e, bool) and e >= 1 for e in items)


def _coverage_ok(v: Any) -> bool:
    try:
        cov = [float(x) for x in v]
    except (TypeError, ValueError):
        return False
    return len(cov) == 2 and 0.0 < cov[0] <= cov[1] < 1.0


_COVERAGE_RULE = "(low, high) with 0 < low <= high < 1"


@dataclass
class TrainingConfig(Config):
    """How the routing networks are trained: sampling, optimisation, and the pasted training copies
    (occluders, moved structure, revealed surfaces) that teach the outlier class. The pasted copies
    are off by default, as in the paper; their seeds keep them apart from each other and from every
    seed the benches evaluate on (below 1,000,000: frame index + 100003 x occluder set)."""

    frame_step: int = option(2, "use every frame_step-th mapping frame", ge=1)
    stride: int = option(4, "sub-image stride, pixels; routing at query time uses the same", ge=1)
    normal_window: int = option(5, "plane-fit window for normals, sub-image pixels", ge=1)
    batch_size: int = option(256, "(query, node) samples per optimisation step, over all processes", ge=1)
    epochs: Any = option(8, "epochs per level: an int, or one value per routing level (the last repeats)",
                         check=(_epochs_ok, "an integer >= 1 or a list of them"))
    steps_per_epoch: int = option(250, "optimisation steps per epoch", ge=1)
    lr: float = option(1e-3, "Adam learning rate; betas (0.9, 0.999)", gt=0)
    lr_step_epochs: int = option(3, "the learning rate is multiplied by lr_gamma every this-many epochs", ge=1)
    lr_gamma: float = option(0.5, "learning-rate decay factor, see lr_step_epochs", gt=0)
    outlier_labels: bool = option(True, "train the outlier class (from depth 1 on); false for the ablation")
    outlier_fraction: float = option(0.25, "fraction of samples given another node's identity and the outlier label",
                                     ge=0.0, lt=1.0)
    jitter_gain: float = option(0.2, "colour jitter gain g: per sample and channel c * U(1 - g, 1 + g) + U(-b, b)")
    jitter_bias: float = option(0.08, "colour jitter bias b, see jitter_gain")
    seed: int = option(0, "base of every random stream (per level, epoch and rank, so a resumed run repeats itself)", ge=0)
    device: str = option("auto", "auto (GPU if present), cpu or cuda", choices=("auto", "cpu", "cuda"))
    occluder_copies: int = option(0, "occluded copies of each used mapping frame added to the training data (0 = off); "
                                  "needs outlier_labels", ge=0)
    occluder_coverage: Any = option((0.1, 0.3), "(low, high) fraction of a copy's valid pixels the pasted occluders (or "
                                    "the moved structure) cover", check=(_coverage_ok, _COVERAGE_RULE))
    occluder_seed: int = option(10_000_000, "the k-th occluded copy is pasted with default_rng(occluder_seed + k)", ge=0)
    occluder_sample_fraction: float = option(0.3, "fraction of each batch drawn from pasted pixels (occluders, moved "
                                             "structure), each shown with a random node of the level and the outlier "
                                             "label", ge=0.0, lt=1.0)
    moved_copies: int = option(0, "copies of each used mapping frame with moved structure pasted in (a patch of another "
                               "mapping frame at least moved_min_shift_m from where it is), after its occluded copies "
                               "(0 = off); needs outlier_labels", ge=0)
    moved_seed: int = option(20_000_000, "the k-th moved copy is pasted with default_rng(moved_seed + k)", ge=0)
    moved_min_shift_m: float = option(0.5, "least distance between a pasted point and where that structure is, metres",
                                      gt=0)
    revealed_copies: int = option(0, "copies of each used mapping frame where what stands in front inside a rectangle "
                                  "is replaced by the surrounding surfaces continued where they lie off the scene model, "
                                  "as a removed object leaves them; their pixels are outliers (0 = off); needs "
                                  "outlier_labels", ge=0)
    revealed_coverage: Any = option((0.05, 0.3), "(low, high) fraction of a revealed copy's valid pixels replaced",
                                    check=(_coverage_ok, _COVERAGE_RULE))
    revealed_seed: int = option(30_000_000, "the k-th revealed copy is drawn with default_rng(revealed_seed + k)", ge=0)

    def validate(self) -> None:
        # Lists, as the checkpoints record them (JSON), so a resumed run compares equal.
        if isinstance(self.epochs, tuple):
            self.epochs = list(self.epochs)
        self.occluder_coverage = [float(x) for x in self.occluder_coverage]
        self.revealed_coverage = [float(x) for x in self.revealed_coverage]
        for name, what in (("occluder_copies", "occluders"), ("moved_copies", "moved structure"),
                           ("revealed_copies", "revealed surfaces")):
            if getattr(self, name) > 0 and not self.outlier_labels:
                raise ConfigError(f"TrainingConfig.{name} needs outlier_labels ({what} train the outlier class)")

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
