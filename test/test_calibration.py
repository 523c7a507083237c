"""The covariance calibration: how the terms combine, and that fitting recovers known weights."""

import numpy as np
import pytest

from nr_reloc.calibration import CalibrationSample, CovarianceCalibration, fit_calibration
from nr_reloc.config import ConfigError
from nr_reloc.pipeline import RelocalizerConfig


def _psd(rng, scale):
    a = rng.normal(size=(6, 6)) * scale
    return a @ a.T / 6


def test_terms_combine_by_block_weights_plus_floors():
    rng = np.random.default_rng(0)
    F, A, M = _psd(rng, 0.01), _psd(rng, 0.02), _psd(rng, 0.005)
    assert np.allclose(CovarianceCalibration().combine({"frame": F, "alternatives": A, "map": M}), F + A + M)
    c = CovarianceCalibration(position_frame_scale=4.0, rotation_frame_scale=9.0, position_alternatives_scale=0.0,
                              rotation_alternatives_scale=0.0, position_map_scale=0.0, rotation_map_scale=0.0,
                              position_floor_m=0.01, rotation_floor_deg=1.0)
    out = c.combine({"frame": F, "alternatives": A, "map": M})
    assert np.allclose(out[:3, :3], 4 * F[:3, :3] + 1e-4 * np.eye(3))
    assert np.allclose(out[3:, 3:], 9 * F[3:, 3:] + np.radians(1.0) ** 2 * np.eye(3))
    assert np.allclose(out[:3, 3:], 6 * F[:3, 3:])  # cross terms by the geometric mean
    assert np.all(np.linalg.eigvalsh(out) > 0)
    with pytest.raises(ConfigError, match="calibration.position_floor_m"):
        RelocalizerConfig.from_dict({"calibration": {"position_floor_m": -1}})


def test_fitting_recovers_the_weights_errors_were_drawn_with():
    rng = np.random.default_rng(1)
    truth = dict(position_frame_scale=4.0, position_map_scale=0.25, position_floor_m=0.01,
                 rotation_frame_scale=2.0, rotation_map_scale=1.0, rotation_floor_deg=1.5)
    c_true = CovarianceCalibration(**truth, position_alternatives_scale=1.0, rotation_alternatives_scale=1.0)
    samples = []
    for _ in range(1500):
        terms = {"frame": _psd(rng, 0.01 * rng.uniform(0.2, 3)), "map": np.diag(rng.uniform(0.2, 3, 6)) * 4e-4,
                 "alternatives": np.zeros((6, 6))}
        e = rng.multivariate_normal(np.zeros(6), c_true.combine(terms))
        samples.append(CalibrationSample(e[:3], e[3:], terms))
    # and two gross failures the fit must leave out
    samples += [CalibrationSample(np.array([2.0, 0, 0]), np.zeros(3), samples[0].terms)] * 2
    fit = fit_calibration(samples)
    for k, v in truth.items():
        assert getattr(fit, k) == pytest.approx(v, rel=0.2), (k, getattr(fit, k))
    assert fit.position_alternatives_scale == 1.0  # not fitted (and no sample has the term)
    with pytest.raises(ValueError, match="at least 5"):
        fit_calibration(samples[:3])
