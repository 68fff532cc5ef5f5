"""The lander camera on what the chain makes (issue #17), from the live small run of
test_pel_scan.py when this session ran it, else its own run of launch/pel_scan.toml: the
README's HIL example, as written, against its tiles (launch/hil.toml with its defaults, only
the port is the test's), and the navigation check in its report."""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from ..lander_camera.readme_example import run_hil_example
from .runs import Run, free_port
from .test_pel_scan import live_small_run

pytestmark = pytest.mark.timeout(900)  # without the live run of test_pel_scan.py, its own


@pytest.fixture(scope="module")
def pipeline_run(request, tmp_path_factory):
    return live_small_run(request, tmp_path_factory, "pel_lander")


def test_the_readme_hil_example_works_on_the_tiles_of_the_chain(pipeline_run, tmp_path):
    pipeline_tiles = pipeline_run / "tiles" / "index.json"
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    run = Run(
        "launch/hil.toml", tmp_path / "run", f"index={pipeline_tiles}", f"hil_endpoint={endpoint}"
    )
    try:
        run.wait_for("HIL protocol (PROTOCOL.md) on " + endpoint, 300)
        ns = run_hil_example(endpoint)
    finally:
        run.signal(signal.SIGINT)
        rc = run.wait(60)
    assert rc == 130 and "Traceback" not in run.tail(), run.tail()
    assert not run.alive()
    rep, rep_b, rep_c = ns["rep"], ns["rep_b"], ns["rep_c"]
    site, C = ns["site"], ns["C"]
    # the ground under the landing site is the chain's: its tile index's site height
    index = json.loads(pipeline_tiles.read_text())
    assert abs(site[2] - index["site"]["z"]) < 5.0, (site, index["site"])
    # 1.5 km above the site, within the relief of the 500 m between it and the point below C
    assert 1300.0 < rep["altitude_m"] < 1700.0, rep["altitude_m"]
    h, w = rep["image"].shape
    assert (h, w) == (1024, 1024) and rep["image"].dtype == np.uint16  # hil.toml's camera
    assert (rep["image"] > 0).mean() > 0.9 and np.isfinite(rep["range"]).all()
    # the camera looks at the site: the centre pixels see the ground there
    centre = float(np.median(rep["range"][h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1]))
    assert centre == pytest.approx(float(np.linalg.norm(C - site)), rel=0.02)
    assert np.array_equal(rep["image"], rep_b["image"]) and rep_b["frame"] == "moon_body_fixed"
    slope = rep["layers"]["slope_deg"]
    assert slope.shape == (h, w) and 0.0 <= np.nanmin(slope) and np.nanmax(slope) < 90.0
    assert rep["layers"]["shadow"].dtype == np.uint8
    assert rep_c["image"].shape == (512, 512) and 0 < rep_c["image"].max() <= 4095
    assert rep_c["sun"]["el_deg"] == pytest.approx(5.0) and rep_c["exposure_s"] == pytest.approx(
        0.004
    )


def test_the_report_has_the_navigation_check_of_the_descent(pipeline_run):
    """The fused and the true site rendered along the same descent, both tracked: the
    figures of both, their ratios, and the target row in report.json."""
    rep = json.loads((pipeline_run / "report.json").read_text())
    nav = rep["navigation"]
    assert nav["frames"] >= 10 and nav["size"] == 256, nav  # pel_scan.toml's nav_frames
    for name in ("fused", "truth"):
        f = nav[name]
        assert f["klt_tracks"] > 100 and f["orb_matches_mean"] > 10, (name, f)
        assert 0.0 <= f["relative_drift_pct"] < 100.0, (name, f)
    for k, r in nav["ratio"].items():
        assert r == pytest.approx(nav["fused"][k] / nav["truth"][k]), k
    row = next(r for r in rep["targets"] if r["what"].startswith("navigation"))
    assert row["value"] == pytest.approx(nav["worst_deviation_pct"])
    assert (
        pipeline_run / rep["pictures"]["navigation: the fused site against the true one"]
    ).is_file()
    sheet = (
        pipeline_run
        / rep["pictures"]["navigation: the same frames on the fused site and on the true one"]
    )
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
