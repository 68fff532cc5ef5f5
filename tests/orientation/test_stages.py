"""Förstner points, NCC + least-squares matching and five-point/GRIC against known truth."""

import cv2
import numpy as np
import pytest

from nodes.orientation.foerstner import foerstner_points
from nodes.orientation.matching import lsm_refine, ncc_match
from nodes.orientation.relative import relative_orientation, rotation_angle_deg

from .synth import affine_pair


def _quadrant(cx, cy, shape=(80, 80), s=16):
    """A dark quadrant x < cx, y < cy rendered by area sampling (pixel centres at integers)."""
    h, w = shape
    yy, xx = np.mgrid[0 : h * s, 0 : w * s] / s - (0.5 - 0.5 / s)
    img = ((xx < cx) & (yy < cy)).astype(float)
    return img.reshape(h, s, w, s).mean(axis=(1, 3)) * 200 + 20


@pytest.mark.parametrize("corner", [(40.3, 35.7), (40.0, 35.0), (37.5, 41.25)])
def test_foerstner_finds_synthetic_corner_subpixel(corner):
    img = _quadrant(*corner)
    xy, w = foerstner_points(img, border=5, subpixel="corner")
    assert len(xy) == 1, xy
    assert np.hypot(*(xy[0] - corner)) < 0.15


def test_foerstner_points_on_texture_are_many_and_spread():
    img, _ = affine_pair(np.eye(2), np.zeros(2))
    xy, w = foerstner_points(img, max_points=100, grid=4)
    assert 80 <= len(xy) <= 100
    assert np.all(np.diff(w) <= 0)
    # every quadrant of the image holds points
    q = (xy[:, 0] > 120).astype(int) + 2 * (xy[:, 1] > 100)
    assert set(q) == {0, 1, 2, 3}


def test_ncc_then_lsm_recover_affine_subpixel_shift():
    M = np.array([[1.02, 0.03], [-0.02, 0.99]])
    c = np.array([7.37, -4.61])
    img1, img2 = affine_pair(M, c)
    xy1, _ = foerstner_points(img1, max_points=200, border=20)
    truth = (xy1 - c) @ np.linalg.inv(M).T
    pred = truth + np.random.default_rng(0).normal(0, 3, truth.shape)
    cand, score, ok = ncc_match(img1, xy1, img2, pred, radius=12)
    assert ok.sum() >= 30
    assert np.median(np.abs(cand[ok] - truth[ok])) < 0.5
    res = lsm_refine(img1, xy1[ok], img2, cand[ok])
    good = res.ok
    assert good.sum() >= 0.7 * ok.sum()
    err = res.xy2[good] - truth[ok][good]
    rms = np.sqrt((err**2).mean())
    assert rms < 0.02, rms
    # the covariance predicts the error: estimated std within a factor 2 of the actual
    sd = np.sqrt(res.cov[good][:, [0, 1], [0, 1]].mean())
    assert 0.5 < sd / rms < 2.0
    # the affine part is recovered too (image 2 -> image 1 map is M^-1)
    assert np.abs(np.median(res.affine[good], axis=0) - np.linalg.inv(M)).max() < 0.01
    # the radiometric model takes up the gain: g1 = r0 + r1 g2 with r1 = 200/180
    assert abs(np.median(res.radiometric[good, 1]) - 200 / 180) < 0.02


def test_lsm_rejects_a_wrong_start():
    img1, img2 = affine_pair(np.eye(2), np.array([2.5, 1.25]))
    xy1, _ = foerstner_points(img1, max_points=50, border=25)
    wrong = xy1 + 9.0  # nowhere near the match
    res = lsm_refine(img1, xy1, img2, wrong)
    assert res.ok.sum() <= 2


def _pair(planar, rng, f=1000.0, n=300, outliers=0.1):
    z = 0.0 if planar else 1.0
    X = np.column_stack(
        [rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), 3 + z * rng.uniform(-0.4, 0.4, n)]
    )
    R = cv2.Rodrigues(np.array([0.02, -0.05, 0.03]))[0]
    t = np.array([-0.5, 0.05, 0.02])
    x1 = X[:, :2] / X[:, 2:]
    Y = X @ R.T + t
    x2 = Y[:, :2] / Y[:, 2:]
    x1 = x1 + rng.normal(0, 0.1 / f, x1.shape)
    x2 = x2 + rng.normal(0, 0.1 / f, x2.shape)
    out = rng.random(n) < outliers
    x2[out] += rng.normal(0, 20 / f, (out.sum(), 2))
    return x1, x2, R, t, out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gric_picks_homography_for_a_plane(seed):
    x1, x2, R, t, out = _pair(True, np.random.default_rng(seed))
    Rn = cv2.Rodrigues(np.array([0.021, -0.049, 0.03]))[0]
    r = relative_orientation(x1, x2, 1000.0, R_nominal=Rn, t_nominal=t)
    assert r.model == "H"
    assert (r.inliers & out).sum() <= 2 and (~r.inliers & ~out).sum() <= 3
    assert rotation_angle_deg(r.R @ R.T) < 0.2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_five_point_on_relief_recovers_pose(seed):
    x1, x2, R, t, out = _pair(False, np.random.default_rng(seed))
    r = relative_orientation(x1, x2, 1000.0)
    assert r.model == "E"
    # an outlier that lands within a pixel of its epipolar line cannot be told from a match
    assert (r.inliers & out).sum() <= 5 and (~r.inliers & ~out).sum() <= 3
    assert rotation_angle_deg(r.R @ R.T) < 0.05
    assert np.degrees(np.arccos(r.t @ t / np.linalg.norm(t))) < 0.2


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="xy1"):
        lsm_refine(np.zeros((50, 50)), np.zeros((3, 3)), np.zeros((50, 50)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="2-D"):
        foerstner_points(np.zeros((5, 5, 3)))
    with pytest.raises(ValueError, match="shape"):
        relative_orientation(np.zeros((10, 2)), np.zeros((9, 2)), 1000.0)
