"""Depth intervals: fitted quantiles of the disparity error hold their coverage on fresh draws, scale
with z^2 / (f b), and travel through the metadata (geometry/pipeline/depth_interval.py)."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.calib import KITTI_P2, KITTI_P3, RectifiedStereo
from geometry.eval.depth_interval_fit import MIN_CELL, coverage_by_bucket, fit_depth_intervals
from geometry.pipeline.depth_interval import DepthIntervalModel, network_fb


def _draw(rng, n, fb):
    """Boxes at 5-60 m whose disparity is off by a normal error of 0.3 px (0.6 px when unconfident)."""
    z_true = rng.uniform(5, 60, n)
    score_3d = rng.uniform(0, 1, n)
    sigma = np.where(score_3d < 0.3, 0.6, 0.3)
    disparity = fb / z_true + rng.normal(0, sigma)
    return fb / disparity, z_true, score_3d


def test_fitted_intervals_cover_90_percent_of_fresh_boxes_in_every_bucket() -> None:
    rng = np.random.default_rng(0)
    fb = np.full(6000, 390.0)
    z, z_true, s3 = _draw(rng, fb.size, fb[0])
    model = fit_depth_intervals(z, z_true, s3, fb)
    z2, zt2, s32 = _draw(rng, 6000, 390.0)
    cov = coverage_by_bucket(model.interval(z2, s32, 390.0), zt2, z2)
    assert all(0.86 <= b["coverage"] <= 0.94 for b in cov), cov
    # the unconfident band is twice as wide, and a rig with half the f b twice as wide again
    near = np.array([10.0, 10.0])
    widths = np.diff(model.interval(near, np.array([0.9, 0.1]), 390.0), axis=1).ravel()
    assert widths[1] == pytest.approx(2 * widths[0], rel=0.25)
    half = np.diff(model.interval(near[:1], np.array([0.9]), 195.0), axis=1).ravel()
    assert half[0] == pytest.approx(2 * widths[0], rel=1e-9)


def test_network_fb_is_the_network_inputs_focal_times_the_baseline() -> None:
    stereo = RectifiedStereo(KITTI_P2, KITTI_P3)
    assert network_fb(stereo, 0.6) == pytest.approx(0.6 * stereo.fx * stereo.baseline_m)


def test_metadata_round_trip_and_refusals() -> None:
    rng = np.random.default_rng(1)
    z, z_true, s3 = _draw(rng, 2000, 390.0)
    model = fit_depth_intervals(z, z_true, s3, np.full(z.size, 390.0))
    again = DepthIntervalModel.from_json(model.to_json())
    assert again.quantiles == model.quantiles and again.coverage == model.coverage
    with pytest.raises(ValueError, match="basis"):
        DepthIntervalModel.from_json(model.to_json().replace('"network_input_px"', '"image_px"'))
    with pytest.raises(ValueError, match="at least"):
        fit_depth_intervals(z[: MIN_CELL - 1], z_true[: MIN_CELL - 1], None, np.full(MIN_CELL - 1, 390.0))
