"""Which map a frame was taken in, cheaply: a colour descriptor per map and a score per frame.

A map's descriptor is the distribution of its scene model's point colours over a coarse RGB
palette (``BINS_PER_CHANNEL``\\ :sup:`3` bins), mixed with a little of the uniform distribution so
that a colour the map never saw (an object added since mapping, a person) costs a bounded penalty
rather than an infinite one. A frame is scored against a map by the mean log-likelihood, per
sampled pixel with valid depth, of its colours under the map's distribution (nats per pixel):
naive Bayes over the pixels, which needs no pose, is the same from every viewpoint inside the room
and costs one histogram of the frame and one dot product per map.

Scene points sample the surfaces about uniformly while a frame's pixels weigh near surfaces more;
the score is a ranking between maps, not a calibrated probability, and a room outside the set still
gets a best map: the full pipeline on the candidates decides whether the frame is in any of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nr_reloc.frame import Frame

#: descriptor kind written into map sets; a set written with another kind recomputes its descriptors
DESCRIPTOR_KIND = "colour_rgb8"
DESCRIPTOR_VERSION = 1
#: quantisation levels per RGB channel (8: 512 bins of 32 grey levels each)
BINS_PER_CHANNEL = 8
N_BINS = BINS_PER_CHANNEL**3
#: weight of the uniform distribution mixed into a map's colour distribution
UNIFORM_WEIGHT = 0.05


def colour_bins(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (N,) int64 palette bin of each colour (flattened)."""
    q = np.asarray(rgb).reshape(-1, 3).astype(np.int64) * BINS_PER_CHANNEL // 256
    return (q[:, 0] * BINS_PER_CHANNEL + q[:, 1]) * BINS_PER_CHANNEL + q[:, 2]


@dataclass
class MapDescriptor:
    """A map's colour distribution.

    Attributes:
        counts: (N_BINS,) float64 point count per palette bin of the map's scene model.
        log_p: (N_BINS,) float64 log-probability per bin, the uniform distribution mixed in.
    """

    counts: np.ndarray
    log_p: np.ndarray

    @classmethod
    def from_colors(cls, colors: np.ndarray) -> "MapDescriptor":
        """From the (P,3) uint8 RGB colours of a scene model's points."""
        counts = np.bincount(colour_bins(colors), minlength=N_BINS).astype(np.float64)
        return cls.from_counts(counts)

    @classmethod
    def from_counts(cls, counts: np.ndarray) -> "MapDescriptor":
        counts = np.asarray(counts, np.float64).reshape(N_BINS)
        p = counts / max(counts.sum(), 1.0)
        return cls(counts, np.log((1.0 - UNIFORM_WEIGHT) * p + UNIFORM_WEIGHT / N_BINS))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"kind": np.array(DESCRIPTOR_KIND), "version": np.array(DESCRIPTOR_VERSION), "counts": self.counts}


def frame_histogram(frame: Frame, stride: int = 2) -> np.ndarray:
    """(N_BINS,) float64 normalised colour histogram of every ``stride``-th pixel (both directions)
    with valid depth; all zeros when the frame has no such pixel or no colour image."""
    color = np.asarray(frame.color)
    depth = np.asarray(frame.depth)
    if color.ndim != 3 or color.shape[:2] != depth.shape:
        return np.zeros(N_BINS)
    c = color[::stride, ::stride, :3]
    d = depth[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0)
    h = np.bincount(colour_bins(c[valid]), minlength=N_BINS).astype(np.float64)
    total = h.sum()
    return h / total if total > 0 else h


def scores(log_p: np.ndarray, histogram: np.ndarray) -> np.ndarray:
    """(M,) mean log-likelihood (nats per pixel) of a frame's histogram (N_BINS,) under each of the
    M maps' distributions ``log_p`` (M, N_BINS); -inf for an empty histogram."""
    if histogram.sum() <= 0:
        return np.full(len(log_p), -np.inf)
    return np.asarray(log_p, np.float64) @ histogram


__all__ = ["DESCRIPTOR_KIND", "DESCRIPTOR_VERSION", "MapDescriptor", "N_BINS", "colour_bins", "frame_histogram", "scores"]
