"""The record and the products of launch/pel_scan.toml at the small scale: every view channel
of its record (``record`` on by default) decodes with the mcap reader's protobuf decoder,
from the frames to the DEM grids and the descent, the DEM grid being the fused DEM; the
refined block is a COLMAP model; the final DEM and the tiles are COGs. Uses the live small
run of test_pel_scan.py when this session ran it, else runs its own."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from nodes.lib.geotiff import read_raster

from .test_pel_scan import live_small_run

pytestmark = pytest.mark.timeout(700)  # without the live run of test_pel_scan.py, its own


@pytest.fixture(scope="module")
def record(request, tmp_path_factory):
    out = live_small_run(request, tmp_path_factory, "pel_rec")
    return out, out / "pel_scan.mcap"


def test_every_view_channel_of_a_pel_scan_record_decodes(record):
    out, path = record
    assert path.is_file(), sorted(p.name for p in out.iterdir())
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        proto = sorted(
            {c.topic for c in summary.channels.values() if c.message_encoding == "protobuf"}
        )
        raw = {c.topic for c in summary.channels.values() if c.message_encoding == "regolab-frames"}
        assert {
            "camera/frames",
            "orientation/poses",
            "fusion/tiles",
            "lander/events",
            "motion/events",
        } <= raw
        assert {"/tf", "/camera/cam0/gray", "/fusion/dem/refined", "/lander/image"} <= set(proto), (
            proto
        )
        decoded: dict[str, list] = {}
        for _schema, ch, _msg, m in reader.iter_decoded_messages(topics=proto):
            decoded.setdefault(ch.topic, []).append(m)
        counts = summary.statistics.channel_message_counts
        for c in summary.channels.values():
            if c.message_encoding == "protobuf":
                assert len(decoded.get(c.topic, [])) == counts[c.id] > 0, c.topic
            elif c.message_encoding == "json":
                for _, _, m in reader.iter_messages(topics=[c.topic]):
                    assert set(json.loads(summary.schemas[c.schema_id].data)["required"]) <= set(
                        json.loads(m.data)
                    )
    children = {t.child_frame_id for ft in decoded["/tf"] for t in ft.transforms}
    assert "beam" in children and "lander_camera" in children
    assert any(c.startswith("refined/") for c in children) and any(
        c.startswith("preview/") for c in children
    )
    lander = decoded["/lander/image"][-1]
    assert lander.encoding == "mono16" and lander.width == lander.height == 256
    # the final DEM's grid is the fused DEM (every 4th cell, rows south first)
    g = decoded["/fusion/dem/refined"][-1]
    dem = read_raster(out / "dem" / "pel_dem.tif")
    h = np.frombuffer(g.data, np.float32).reshape(-1, g.column_count)
    d = np.flipud(np.asarray(dem.data, np.float32)[::4, ::4])
    assert h.shape == d.shape
    assert np.allclose(h, d, equal_nan=True, atol=1e-6)


def test_the_layout_in_the_repository_names_topics_a_record_has(record):
    """nodes/viewer/regolab.layout.json: every topic its panels show is a channel of the record."""
    from .runs import ROOT

    _, path = record
    layout = json.loads((ROOT / "nodes" / "viewer" / "regolab.layout.json").read_text())
    named = set()
    for panel in layout["configById"].values():
        named |= set(panel.get("topics", {}))
        mode = panel.get("imageMode", {})
        named |= {mode[k] for k in ("imageTopic", "calibrationTopic") if k in mode}
        named |= {p["value"].split(".")[0] for p in panel.get("paths", [])}
        if "topicPath" in panel:
            named.add(panel["topicPath"])
    with open(path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert named and named <= topics, named - topics


def test_the_refined_block_is_a_colmap_model_of_the_refined_poses(record):
    import pycolmap

    out, _ = record
    refined = json.loads((out / "poses" / "refined.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "poses" / "colmap" / "sparse"))
    by_name = {im.name: im for im in rec.images.values()}
    assert set(by_name) == {k.replace("/", "_") for k in refined}
    for k, pose in refined.items():
        M = by_name[k.replace("/", "_")].cam_from_world().matrix()
        assert np.allclose(M[:, :3], pose["R"], atol=1e-9)
        assert np.allclose(-M[:, :3].T @ M[:, 3], pose["C"], atol=1e-9)
    assert rec.num_points3D() > 100 and rec.compute_mean_reprojection_error() < 0.2
    assert (out / "poses" / "colmap" / "text" / "images.txt").is_file()


def test_the_final_dem_and_every_tile_are_cloud_optimized_geotiffs(record):
    from rio_cogeo.cogeo import cog_validate

    out, _ = record
    index = json.loads((out / "tiles" / "index.json").read_text())
    paths = [out / "dem" / "pel_dem.tif"] + [out / "tiles" / t["path"] for t in index["tiles"]]
    for p in paths:
        valid, errors, _ = cog_validate(str(p))
        assert valid, (p.name, errors)
    for t in index["tiles"]:
        assert read_raster(out / "tiles" / t["path"]).crs == index["crs"]  # the lunar CRS kept


def test_a_depth_maps_point_cloud_lies_on_the_true_terrain(record):
    from nodes.report.products import depth_points

    out, _ = record
    truth = read_raster(out / "truth" / "height.tif")
    errs = []
    for f in sorted((out / "depth" / "refined").rglob("*.npz"))[:3]:
        P, _ = depth_points(f)
        col = np.floor((P[:, 0] - truth.x0) / truth.res).astype(int)
        row = np.floor((truth.y_top - P[:, 1]) / truth.res).astype(int)
        ok = (row >= 0) & (row < truth.shape[0]) & (col >= 0) & (col < truth.shape[1])
        z = truth.data[row[ok], col[ok]]
        dz = P[ok, 2] - z
        errs.append(np.nanmedian(np.abs(dz)))
        print(f"{f.name}: {len(P)} points, median |z - truth| {errs[-1] * 1e3:.2f} mm")
    # the truth grid's 3 mm cells on a relief of centimetres: a few mm at most
    assert errs and max(errs) < 3e-3, errs


def test_the_report_stands_alone_with_its_pictures_embedded(record):
    import base64
    import re

    import cv2

    out, _ = record
    rep = json.loads((out / "report.json").read_text())
    page = (out / "report.html").read_text()
    srcs = re.findall(r"<img[^>]* src='([^']*)'", page)
    assert len(srcs) == len(rep["pictures"]) > 0
    for s in srcs:
        assert s.startswith("data:image/"), s[:80]
        img = cv2.imdecode(
            np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_UNCHANGED
        )
        assert img is not None and img.size > 0


def test_chromium_shows_every_picture_of_the_report(record, tmp_path):
    """Headless Chromium (Debian's, installed by make setup) opens a copy of report.html moved
    away from its run (so only what is embedded can load) and counts the pictures it decoded."""
    import re
    import shutil
    import subprocess

    import cv2

    chromium = shutil.which("chromium")
    assert chromium, "Debian's chromium is not installed (make setup installs it)"
    out, _ = record
    n = len(json.loads((out / "report.json").read_text())["pictures"])
    probe = (
        "<script>window.addEventListener('load', () => { const i = [...document.images]; "
        "document.body.insertAdjacentHTML('beforeend', "
        "`<p id=probe>loaded ${i.filter(x => x.complete && x.naturalWidth > 0).length} "
        "of ${i.length}</p>`); });</script>"
    )
    page = tmp_path / "mailed" / "report.html"
    page.parent.mkdir()
    page.write_text((out / "report.html").read_text() + probe)
    base = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=10000",
    ]
    dom = subprocess.run(
        base + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120
    )
    m = re.search(r"loaded (\d+) of (\d+)", dom.stdout)
    assert m, dom.stderr[-2000:]
    assert int(m.group(1)) == int(m.group(2)) == n > 0
    shot = tmp_path / "report.png"
    subprocess.run(
        base + ["--window-size=1280,1600", f"--screenshot={shot}", page.as_uri()],
        capture_output=True,
        timeout=120,
    )
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1600, 1280) and img.std() > 10
