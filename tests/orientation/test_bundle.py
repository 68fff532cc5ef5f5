"""The rig bundle adjustment on exact synthetic observations (no images): it must recover the
stations' poses from the nominal start, keep the calibration's scale and drop outliers."""

import numpy as np

from nodes.lib.calibration import project
from nodes.orientation.bundle import bundle_adjust
from nodes.orientation.evaluate import pose_errors


def _synthetic(noise_px=0.02, outliers=0.02, seed=0):
    from sim.rig import make_perturbations, make_rig

    rig, _ = make_rig("medium", seed=seed)
    cams = [c.half() for c in rig.cameras]
    rng = np.random.default_rng(seed)
    step = cams[0].height * 0.003 * 0.2
    xs = np.arange(0.3, 0.3 + 6 * step, step)
    per = make_perturbations(len(xs), rig, seed)
    fs, fc, Rt, Ct, Rn, Cn = [], [], [], [], [], []
    for s, x in enumerate(xs):
        for k, c in enumerate(rig.cameras):
            R, C = per[s].apply(c, x)
            Rt.append(R)
            Ct.append(C)
            R0, C0 = c.nominal_pose(x)
            Rn.append(R0)
            Cn.append(C0)
            fs.append(s)
            fc.append(k)
    Rt, Ct, Rn, Cn = map(np.array, (Rt, Ct, Rn, Cn))
    P = 3000
    X = np.column_stack([rng.uniform(-0.5, 2.8, P), rng.uniform(0, 3, P), rng.normal(0, 0.1, P)])
    op, of, xy = [], [], []
    for i in range(len(fs)):
        c = cams[fc[i]]
        uv = project(c.K, c.dist, Rt[i], Ct[i], X)
        m = (uv[:, 0] > 5) & (uv[:, 0] < c.width - 6) & (uv[:, 1] > 5) & (uv[:, 1] < c.height - 6)
        op.append(np.flatnonzero(m))
        of.append(np.full(m.sum(), i))
        xy.append(uv[m] + rng.normal(0, noise_px, (m.sum(), 2)))
    op, of, xy = np.concatenate(op), np.concatenate(of), np.concatenate(xy)
    bad = rng.random(len(op)) < outliers
    xy[bad] += rng.normal(0, 8, (bad.sum(), 2))
    return cams, np.array(fs), np.array(fc), Rt, Ct, Rn, Cn, op, of, xy, X, bad, rng


def test_bundle_recovers_poses_keeps_scale_and_rejects_outliers():
    cams, fs, fc, Rt, Ct, Rn, Cn, op, of, xy, X, bad, rng = _synthetic()
    r = bundle_adjust(
        cams, fs, fc, Rn, Cn, op, of, xy, X + rng.normal(0, 0.005, X.shape), covariance=False
    )
    assert r.usable
    e = pose_errors(r.R, r.C, Rt, Ct)
    n = pose_errors(Rn, Cn, Rt, Ct)
    assert e["centre_rms_mm_aligned"] < 0.1 < n["centre_rms_mm_aligned"]
    assert e["rot_rms_deg_aligned"] < 0.002
    assert abs(e["scale"] - 1) < 1e-4  # the rig's baselines hold the scale
    assert r.rms_px < 0.03
    far = bad & (np.linalg.norm(r.residuals, axis=1) > 1.5)
    assert not (r.inlier & far).any()  # gross errors are out of the final adjustment
    assert (r.inlier & ~bad).sum() > 0.98 * (~bad).sum()
    # the datum comes from the nominal poses: better than them before alignment, too
    assert e["centre_rms_mm"] < n["centre_rms_mm"] and e["rot_rms_deg"] < n["rot_rms_deg"]


def test_bundle_names_inconsistent_input():
    import pytest

    from sim.rig import make_rig

    cams = [c.half() for c in make_rig("small")[0].cameras]
    fs, fc = np.array([0, 0]), np.array([0, 1])
    Rn, Cn = np.stack([np.eye(3)] * 2), np.zeros((2, 3))
    op, of, xy, X = np.array([0, 0]), np.array([0, 1]), np.zeros((2, 2)), np.zeros((1, 3))
    with pytest.raises(ValueError, match="frame arrays"):
        bundle_adjust(cams, fs, fc[:-1], Rn, Cn, op, of, xy, X)
    with pytest.raises(ValueError, match="X_init"):
        bundle_adjust(cams, fs, fc, Rn, Cn, op, of, xy, X[:0])
