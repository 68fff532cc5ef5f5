"""Rectification maps corresponding points to one row; depth of a known plane from a pair."""

import cv2
import numpy as np
import pytest

from nodes.lib.calibration import project
from nodes.stereo.matcher import match_pair
from nodes.stereo.rectify import rectify_pair
from tests.stereo import synthetic as S

DIST = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])


def rectified_points(rect, K, dist, R, C, X):
    uv = project(K, dist, R, C, X)
    return cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, R=rect.R @ R.T, P=rect.K).reshape(
        -1, 2
    )


@pytest.mark.parametrize("along_y", [False, True])
def test_corresponding_points_share_a_row(along_y):
    Rl, Cl = S.down_camera(0.0, along_y, (0.004, -0.006, 0.01))
    Rr, Cr = S.down_camera(0.15, along_y, (-0.005, 0.003, -0.008))
    Cr = Cr + np.array([0.0, 0.004, 0.003])  # the beam does not move quite straight
    rect = rectify_pair(S.K, DIST, Rl, Cl, Rr, Cr, (S.W, S.H))
    rng = np.random.default_rng(0)
    X = np.column_stack(
        [rng.uniform(-0.2, 0.35, 200), rng.uniform(-0.1, 0.3, 200), rng.uniform(-0.3, 0.3, 200)]
    )
    pl = rectified_points(rect, S.K, DIST, Rl, Cl, X)
    pr = rectified_points(rect, S.K, DIST, Rr, Cr, X)
    assert np.abs(pl[:, 1] - pr[:, 1]).max() < 1e-3  # pixels
    Z = (rect.R @ (X - rect.C_left).T)[2]
    d = pl[:, 0] - pr[:, 0]
    np.testing.assert_allclose(d, rect.focal * rect.baseline / Z, rtol=1e-6)
    d0, n = rect.disparity_range(-0.3, 0.3, margin_px=0)
    assert d0 <= d.min() and d.max() <= d0 + n - 1 and n % 16 == 0
    assert np.allclose(rect.R @ rect.R.T, np.eye(3)) and np.isclose(np.linalg.det(rect.R), 1)
    # the left image falls inside the rectified frame
    inside = (pl >= 0).all(1) & (pl[:, 0] <= rect.size[0] - 1) & (pl[:, 1] <= rect.size[1] - 1)
    uvl = project(S.K, DIST, Rl, Cl, X)
    seen = (uvl >= 0).all(1) & (uvl[:, 0] < S.W) & (uvl[:, 1] < S.H)
    assert inside[seen].all()


def test_degenerate_pairs_named():
    R, C = S.down_camera(0.0)
    with pytest.raises(ValueError, match="coincide"):
        rectify_pair(S.K, DIST, R, C, R, C, (S.W, S.H))
    with pytest.raises(ValueError, match="shape"):
        rectify_pair(S.K[:2], DIST, R, C, R, C + 1, (S.W, S.H))


@pytest.mark.parametrize("along_y,step", [(False, 0.15), (True, 0.15), (False, 0.3)])
def test_plane_depth_from_a_pair(along_y, step):
    tex = S.texture(4)
    Rl, Cl = S.down_camera(0.0, along_y, (0.003, -0.004, 0.006))
    Rr, Cr = S.down_camera(step, along_y, (-0.004, 0.002, -0.005))
    left, right = S.render(tex, Rl, Cl), S.render(tex, Rr, Cr)
    res = match_pair(left, right, S.K, np.zeros(5), Rl, Cl, Rr, Cr, (-0.1, 0.1))
    a = res.arrays
    truth = S.plane_depth(a["K"], a["R"], a["C"], res.rect.size)
    v = a["valid"]
    assert v.mean() > (0.45 if step > 0.2 else 0.6)
    err = np.abs(a["depth"] - truth)[v]
    px = 2.5**2 / (400 * step)  # metres of depth per pixel of disparity (0.1 m at B 0.15 m)
    assert np.median(err) < 0.1 * px and np.percentile(err, 90) < 0.25 * px
    assert res.fields["n_disparities"] % 16 == 0 and set(a) == {
        "depth",
        "valid",
        "K",
        "dist",
        "R",
        "C",
    }
    assert np.isnan(a["depth"][~v]).all() and a["depth"].dtype == np.float32
