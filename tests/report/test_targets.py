"""The report's targets table, histogram and timeline from a report dict and error maps."""

import numpy as np

from nodes.fusion.figures import error_histogram, timeline
from nodes.report.build import render_html, target_rows


def test_targets_pass_at_the_limit_miss_beyond_and_skip_what_is_missing(tmp_path):
    rep = {
        "out": str(tmp_path),
        "dem": {
            "pel_dem": {
                "rmse_plane": 1.5e-3,
                "median_abs_plane": 0.51e-3,
                "coverage": 1.0,
                "seam_ratio": float("nan"),
            }
        },
        "orientation": {"refined": {"rot_rms_deg_aligned": 0.0021, "centre_rms_mm_aligned": 0.04}},
    }
    rows = {r["what"]: r for r in target_rows(rep)}
    assert rows["DEM RMSE after removing the best plane"]["pass"] is True  # 1.5 mm <= 1.5
    assert rows["DEM median absolute error (after the plane)"]["pass"] is False  # 0.51 > 0.5
    assert rows["DEM coverage"]["value"] == 100.0 and rows["DEM coverage"]["pass"]
    assert rows["camera rotations RMS after a similarity"]["pass"] is False
    assert rows["camera centres RMS after a similarity"]["pass"] is True
    assert "DEM cells filled" not in rows and not any("seam" in k for k in rows)  # absent, NaN
    page = render_html({"out": str(tmp_path), "targets": list(rows.values())})
    assert page.count("&#10003; pass") == 3 and page.count("&#10007; miss") == 2


def test_histogram_and_timeline_are_pictures(tmp_path):
    import cv2

    e = {"final": np.random.default_rng(0).normal(0, 1e-3, (50, 60))}
    h = cv2.imread(str(error_histogram(tmp_path / "h.png", e)))
    t = cv2.imread(str(timeline(tmp_path / "t.png", {"scan done": 20.0, "final DEM": 90.5})))
    assert h is not None and h.std() > 5 and t is not None and t.std() > 5
    assert timeline(tmp_path / "none.png", {}) is None
