"""The full chain on small simulated scans against the simulation's truth."""

import numpy as np
import pytest

from nodes.orientation.evaluate import pose_errors
from nodes.orientation.pipeline import Frame, OrientParams, orient_frames


def _params(sc):
    return OrientParams(z_ref=sc.plan.nominal_height, relief=sc.plan.relief)


@pytest.mark.parametrize("model", [1, 3])
def test_orientation_beats_nominal_and_reprojects_below_a_tenth_pixel(small_scan, model):
    sc, frames, Rt, Ct, cams = small_scan(model)
    res = orient_frames(frames, cams, _params(sc))
    assert res.oriented.all(), res.n_points
    assert res.total_rms_px < 0.1
    assert res.n_points.min() >= 200
    # the plane is explained by homographies, the craters by essential matrices
    if model == 1:
        assert res.stats["pairs_H"] > 0.8 * res.stats["pairs"]
    else:
        assert res.stats["pairs_E"] > 0.8 * res.stats["pairs"]
    e = pose_errors(res.R, res.C, Rt, Ct)
    n = pose_errors([f.R for f in frames], [f.C for f in frames], Rt, Ct)
    assert e["centre_rms_mm_aligned"] < 0.6 < n["centre_rms_mm_aligned"]
    assert e["centre_rms_mm"] < 0.75 * n["centre_rms_mm"]
    assert e["rot_rms_deg"] < 0.75 * n["rot_rms_deg"]
    assert abs(e["scale"] - 1) < 2e-3


def test_a_frame_without_texture_is_reported_not_oriented(small_scan):
    sc, frames, Rt, Ct, cams = small_scan(3)
    blank = frames[3]
    bad = Frame(
        blank.key, blank.station, blank.camera, np.full_like(blank.gray, 90), blank.R, blank.C
    )
    fl = frames[:3] + [bad] + frames[4:]
    res = orient_frames(fl, cams, _params(sc))
    assert not res.oriented[3]
    np.testing.assert_array_equal(res.R[3], blank.R)  # the nominal pose, not a guess
    np.testing.assert_array_equal(res.C[3], blank.C)
    assert res.oriented.sum() == len(fl) - 1


def test_bad_frames_are_named(small_scan):
    sc, frames, Rt, Ct, cams = small_scan(3)
    f = frames[0]
    with pytest.raises(ValueError, match="half resolution"):
        orient_frames([Frame(f.key, 0, f.camera, np.zeros((10, 10), np.uint8), f.R, f.C)], cams)
    with pytest.raises(ValueError, match="not in the calibration"):
        orient_frames([Frame(f.key, 0, "camX", f.gray, f.R, f.C)], cams)


def test_a_station_tied_to_no_other_is_not_oriented(small_scan):
    """Its own cameras overlap, but nothing ties it to the rest: it would float freely."""
    sc, frames, Rt, Ct, cams = small_scan(3)
    last = max(f.station for f in frames)
    fl = [
        Frame(f.key, f.station, f.camera, f.gray, f.R, f.C + [5.0, 0, 0])
        if f.station == last
        else f
        for f in frames
    ]
    res = orient_frames(fl, cams, _params(sc))
    lone = np.array([f.station == last for f in fl])
    assert not res.oriented[lone].any()
    assert res.oriented[~lone].all()
    np.testing.assert_array_equal(res.C[lone], np.array([f.C for f in fl])[lone])
