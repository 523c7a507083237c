"""How the covariance terms of a pose add up to the reported covariance, and fitting that on scenes.

A relocalized pose carries three covariance terms (:mod:`nr_reloc.confidence`): the **frame** term
(what this view's geometry constrains), the **alternatives** term (the spread of other refined
poses the evidence cannot rule out: other basins) and the **map** term (how far the map disagrees
with its own held-out frames, grown with the view's distance from the mapping cameras). Each is a
model with its own blind spots: the frame term counts correlated residuals as independent, the
map term is measured where the map was fused from, and neither sees the reference poses' own error.

:class:`CovarianceCalibration` weighs them, per block (position, rotation), and adds a floor::

    C = S (f C_frame + a C_alternatives + m C_map) S + diag(floor^2)

(``S`` scales position and rotation blocks by the square roots of their weights, so that the
cross terms stay consistent and C positive semi-definite). The weights are not chosen by hand:
:func:`fit_calibration` fits them by maximum likelihood on accepted poses of scenes with reference
poses, and the benches fit them leave-one-room-out, so that no room's figures rest on constants
fitted on it (bench/bench_confidence.py). The shipped defaults are unit weights and no floor: fitted
leave one room out, no fitting rule covered the rooms left out better than the terms simply added
(bench/README.md, *Pose confidence*).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from nr_reloc.config import Config, option

#: names of the covariance terms, in the order of the calibration's weights
TERMS = ("frame", "alternatives", "map")


@dataclass
class CovarianceCalibration(Config):
    """Weights of the covariance terms and a floor, per block (unit weights and no floor by default:
    the terms simply added)."""

    config_name = "calibration"

    position_frame_scale: float = option(1.0, "weight of the frame term's position block (1 = as the term is)", ge=0)
    position_alternatives_scale: float = option(1.0, "weight of the alternatives term's position block", ge=0)
    position_map_scale: float = option(1.0, "weight of the map term's position block", ge=0)
    position_floor_m: float = option(0.0, "standard deviation added on every position axis, metres: the error no term "
                                     "models (the reference poses' own, the scene model's blur)", ge=0)
    rotation_frame_scale: float = option(1.0, "weight of the frame term's rotation block", ge=0)
    rotation_alternatives_scale: float = option(1.0, "weight of the alternatives term's rotation block", ge=0)
    rotation_map_scale: float = option(1.0, "weight of the map term's rotation block", ge=0)
    rotation_floor_deg: float = option(0.0, "standard deviation added on every rotation axis, degrees", ge=0)

    def weights(self, block: str) -> tuple[float, float, float]:
        """(frame, alternatives, map) weights of ``"position"`` or ``"rotation"``."""
        return tuple(float(getattr(self, f"{block}_{t}_scale")) for t in TERMS)  # type: ignore[return-value]

    def combine(self, terms: Mapping[str, np.ndarray]) -> np.ndarray:
        """The reported (6,6) ROS-order covariance from the (6,6) terms ``frame``, ``alternatives``, ``map``
        (a missing term counts as zero)."""
        out = np.zeros((6, 6))
        wp, wr = self.weights("position"), self.weights("rotation")
        for name, a, b in zip(TERMS, wp, wr):
            c = terms.get(name)
            if c is None:
                continue
            s = np.sqrt(np.array([a] * 3 + [b] * 3))
            out += s[:, None] * np.asarray(c, np.float64) * s[None, :]
        out[np.arange(3), np.arange(3)] += self.position_floor_m**2
        out[np.arange(3, 6), np.arange(3, 6)] += np.radians(self.rotation_floor_deg) ** 2
        return out


@dataclass
class CalibrationSample:
    """One accepted pose with a reference: its error and its covariance terms.

    Attributes:
        position_error_m: (3,) estimated minus reference camera centre, world metres.
        rotation_error_rad: (3,) rotation vector of ``R_est R_ref^T``, world axes.
        terms: {"frame", "alternatives", "map"} -> (6,6) ROS-order covariances.
    """

    position_error_m: np.ndarray
    rotation_error_rad: np.ndarray
    terms: dict[str, np.ndarray]


def _block_nll(params: np.ndarray, errors: np.ndarray, blocks: np.ndarray, floor_scale: float, weights: np.ndarray) -> float:
    """Weighted mean Gaussian negative log-likelihood of (N,3) errors under (N,T,3,3) term blocks
    weighted by exp(params[:T]) plus a floor of (exp(params[T]) * floor_scale)^2."""
    w = np.exp(params[:-1])
    cov = np.einsum("t,ntij->nij", w, blocks) + (np.exp(params[-1]) * floor_scale) ** 2 * np.eye(3)
    sign, logdet = np.linalg.slogdet(cov)
    if np.any(sign <= 0):
        return 1e12
    maha = np.einsum("ni,ni->n", errors, np.linalg.solve(cov, errors[..., None])[..., 0])
    return float(np.sum(weights * (logdet + maha)) / np.sum(weights))


def fit_calibration(samples: Iterable[CalibrationSample], max_position_error_m: float = 0.5,
                    max_rotation_error_deg: float = 20.0, fitted: tuple[str, ...] = ("frame", "map"),
                    groups: Iterable[str] | None = None) -> CovarianceCalibration:
    """Maximum-likelihood weights and floors of the terms on poses with references.

    Poses off by more than ``max_position_error_m`` / ``max_rotation_error_deg`` (gross failures, not
    a covariance's business) are left out. Only the ``fitted`` terms get a weight; the others, and a
    term that is zero on every sample, keep weight 1. The alternatives term is not fitted by
    default: it is not a noise model to scale but the measured distance to other poses the
    evidence cannot rule out, and most such spreads sit on right poses, so a fit over pooled scenes
    weighs it down to almost nothing, and with it the one sign a wrong pose gives.
    Weights are searched in [1e-3, 1e3] and floors in [1e-5 m, 0.5 m] / [1e-3 deg, 20 deg].
    With ``groups`` (one name per sample, e.g. its scene) every group weighs the same in the
    likelihood, however many poses it has: a calibration is to hold on a scene it was not fitted on,
    and one scene with many queries would otherwise decide it alone.

    Raises:
        ValueError: fewer than 5 usable samples.
    """
    from scipy.optimize import minimize

    items = list(samples)
    names = [None] * len(items) if groups is None else list(groups)
    if len(names) != len(items):
        raise ValueError(f"groups names {len(names)} samples, there are {len(items)}")
    keep = [i for i, x in enumerate(items) if np.linalg.norm(x.position_error_m) <= max_position_error_m
            and np.degrees(np.linalg.norm(x.rotation_error_rad)) <= max_rotation_error_deg]
    s = [items[i] for i in keep]
    kept_names = [names[i] for i in keep]
    count = {g: kept_names.count(g) for g in set(kept_names)}
    sample_weights = np.array([1.0 / count[g] for g in kept_names])
    if len(s) < 5:
        raise ValueError(f"need at least 5 accepted poses within the error limits to fit a calibration, got {len(s)}")
    out: dict[str, float] = {}
    for block, sl, floor_scale, lo, hi in (("position", slice(0, 3), 1.0, 1e-5, 0.5),
                                           ("rotation", slice(3, 6), 1.0, np.radians(1e-3), np.radians(20.0))):
        e = np.array([x.position_error_m if block == "position" else x.rotation_error_rad for x in s], np.float64)
        blocks = np.array([[np.asarray(x.terms.get(t, np.zeros((6, 6))), np.float64)[sl, sl] for t in TERMS] for x in s])
        present = np.array([t in fitted and np.any(blocks[:, k] != 0) for k, t in enumerate(TERMS)])
        x0 = np.zeros(len(TERMS) + 1)
        x0[-1] = np.log(max(lo, float(np.median(np.linalg.norm(e, axis=1))) / 4))
        bounds = [(np.log(1e-3), np.log(1e3)) if p else (0.0, 0.0) for p in present] + [(np.log(lo), np.log(hi))]
        res = minimize(_block_nll, x0, args=(e, blocks, floor_scale, sample_weights), method="L-BFGS-B", bounds=bounds)
        w = np.exp(res.x)
        for k, t in enumerate(TERMS):
            out[f"{block}_{t}_scale"] = float(w[k]) if present[k] else 1.0
        out[f"{block}_floor_{'m' if block == 'position' else 'deg'}"] = float(w[-1] if block == "position" else np.degrees(w[-1]))
    return CovarianceCalibration(**out)


def calibration_to_dict(c: CovarianceCalibration, digits: int = 4) -> dict[str, Any]:
    """The calibration as a YAML-ready dict, rounded to ``digits`` significant digits."""
    return {k: float(f"{v:.{digits}g}") for k, v in vars(c).items()}
