"""Census, Hamming cost and SGM against ground truth (synthetic pairs and Middlebury teddy)."""

import cv2
import numpy as np
import pytest

from nodes.stereo.census import census_transform, hamming_cost
from nodes.stereo.metrics import TEDDY, bad_pixels, distort, load_teddy
from nodes.stereo.sgm import MatchParams, match, sgm
from tests.stereo.synthetic import texture


def census_reference(img, ww, wh, thr):
    pad = cv2.copyMakeBorder(img, wh // 2, wh // 2, ww // 2, ww // 2, cv2.BORDER_REPLICATE)
    out = np.zeros(img.shape, np.uint64)
    for y in range(img.shape[0]):
        for x in range(img.shape[1]):
            c = int(pad[y + wh // 2, x + ww // 2])
            code = 0
            for dy in range(wh):
                for dx in range(ww):
                    if (dy, dx) != (wh // 2, ww // 2):
                        code = (code << 1) | int(int(pad[y + dy, x + dx]) < c - thr)
            out[y, x] = code
    return out


@pytest.mark.parametrize("window,thr", [((9, 7), 0), ((9, 7), 3), ((5, 5), 1), ((7, 9), 0)])
def test_census_matches_definition(window, thr):
    img = np.random.default_rng(1).integers(0, 256, (17, 23)).astype(np.uint8)
    assert np.array_equal(
        census_transform(img, window, threshold=thr), census_reference(img, *window, thr)
    )


def test_census_mean_variant_ignores_gain_and_offset():
    img = texture(2)[:40, :50]
    a = census_transform(img, variant="mean")
    b = census_transform(
        np.clip(0.5 * img.astype(float) + 60, 0, 255).astype(np.uint8), variant="mean"
    )
    # an affine change of brightness moves only pixels that sit on the mean after rounding
    assert (
        np.mean(a == b) > 0.5 and np.mean([bin(int(v)).count("1") for v in (a ^ b).ravel()]) < 1.5
    )


def test_hamming_cost_layouts_agree():
    rng = np.random.default_rng(3)
    cl = rng.integers(0, 2**63, (6, 30), dtype=np.uint64)
    cr = rng.integers(0, 2**63, (6, 30), dtype=np.uint64)
    asc = hamming_cost(cl, cr, 12, 3)
    desc = hamming_cost(cl, cr, 12, 3, descending=True)
    assert np.array_equal(asc, desc[:, :, ::-1])
    y, x, k = 2, 20, 5
    assert asc[y, x, k] == bin(int(cl[y, x]) ^ int(cr[y, x - 3 - k])).count("1")
    assert asc[0, 2, 0] == 255  # x - d < 0: no right pixel


def slanted_pair(a=14.0, b=0.03, seed=5):
    """Left texture and right view of a slanted plane with left disparity d = a + b x."""
    left = texture(seed, 300)[:200, :300]
    h, w = left.shape
    xr, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    right = cv2.remap(left, (xr + a) / (1 - b), y, cv2.INTER_CUBIC)
    truth = a + b * np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    return left, right, truth


def test_slanted_plane_subpixel_accuracy():
    left, right, truth = slanted_pair()
    disp = match(left, right, 32, 0)
    inner = np.zeros(truth.shape, bool)
    inner[8:-8, 40:-8] = True  # left of x = 40 the right image has nothing
    err = np.abs(disp - truth)[inner]
    assert np.mean(np.isfinite(err)) > 0.97
    assert np.nanmedian(err) < 0.15 and np.nanmean(err > 1.0) < 0.01


def test_subpixel_refinement_on_the_window_cost():
    left, right, truth = slanted_pair()
    inner = (slice(8, -8), slice(40, -8))
    rms = {}
    for r in (0, 3):
        e = (match(left, right, 32, 0, MatchParams(subpixel_radius=r)) - truth)[inner]
        rms[r] = float(np.sqrt(np.nanmean(e**2)))
    # SGM's own parabola/lines lock onto whole pixels; measured 0.14 px against 0.04 px
    assert rms[3] < 0.07 and rms[3] < 0.5 * rms[0], rms


def test_min_disparity_offset_and_ascending_volume_agree():
    left, right, truth = slanted_pair(a=30.0, b=0.0)
    disp = match(left, right, 16, 24)
    inner = disp[8:-8, 60:-8]
    assert np.isfinite(inner).mean() > 0.97 and np.nanpercentile(np.abs(inner - 30.0), 99) < 0.5
    cl, cr = census_transform(left), census_transform(right)
    d1, r1 = sgm(hamming_cost(cl, cr, 16, 24), left, min_disparity=24)
    d2, r2 = sgm(
        hamming_cost(cl, cr, 16, 24, descending=True), left, min_disparity=24, descending=True
    )
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(r1, r2)
    assert np.median(r1[:, 60:-40]) == 30  # the right image's disparity too


def test_two_threads_same_result():
    left, right, _ = slanted_pair()
    ws = {}
    a = match(left, right, 32, 0, workspace=ws)
    b = match(left, right, 32, 0, MatchParams(threads=2), workspace=ws)
    np.testing.assert_array_equal(a, b)


def test_bad_input_named():
    img = np.zeros((20, 30), np.uint8)
    with pytest.raises(ValueError, match="one shape"):
        match(img, img[:, :20], 16)
    with pytest.raises(ValueError, match="uint8"):
        match(img.astype(np.float32), img, 16)
    with pytest.raises(ValueError, match="penalties"):
        sgm(np.zeros((4, 4, 8), np.uint8), np.zeros((4, 4), np.uint8), P1=20, P2=10)
    with pytest.raises(ValueError, match="odd"):
        census_transform(img, (8, 7))


teddy = pytest.mark.skipif(
    not (TEDDY / "im2.png").is_file(), reason="Middlebury teddy not in data/"
)


@teddy
def test_teddy_bad2_regression():
    # the bounds are 8 % clean and 10 % distorted; measured 6.3 % and 9.4 %
    L, R, gt, nocc = load_teddy()
    clean = bad_pixels(match(L, R, 64), gt, nocc)
    dist = bad_pixels(match(L, distort(R, seed=0), 64), gt, nocc)
    assert clean["bad"] <= 7.0, clean
    assert dist["bad"] <= 10.0, dist
    assert clean["bad_valid"] <= 4.0 and clean["invalid"] <= 4.0, clean


@teddy
def test_checks_reject_mostly_wrong_pixels():
    L, R, gt, nocc = load_teddy()
    raw = match(L, R, 64, params=MatchParams(lr_max_diff=-1, speckle_size=0))
    checked = match(L, R, 64)
    gone = nocc & np.isfinite(raw) & ~np.isfinite(checked) & np.isfinite(gt)
    wrong = np.abs(raw - gt) > 2.0
    # occluded pixels are where the left-right check must act
    occl = np.isfinite(gt) & ~nocc
    assert np.mean(~np.isfinite(checked[occl])) > 0.4
    kept = nocc & np.isfinite(checked)
    assert wrong[gone].mean() > 5 * wrong[kept].mean()  # measured 40 % against 3.3 %
