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

from nodes.geotiff import read_raster

from .runs import Run, free_port
from .test_pel_scan import SMALL

pytestmark = pytest.mark.timeout(700)      # without the live run of test_pel_scan.py, its own


@pytest.fixture(scope="module")
def record(request, tmp_path_factory):
    out = getattr(request.config, "_regolab_live_small", None)
    if out is None:
        out = tmp_path_factory.mktemp("pel_rec")
        run = Run("launch/pel_scan.toml", out / ".run", f"out={out}", f"can_port={free_port()}", *SMALL)
        try:
            assert run.wait(600) == 0, run.tail()
        finally:
            run.kill()
    return out, out / "pel_scan.mcap"


def test_every_view_channel_of_a_pel_scan_record_decodes(record):
    out, path = record
    assert path.is_file(), sorted(p.name for p in out.iterdir())
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        proto = sorted({c.topic for c in summary.channels.values() if c.message_encoding == "protobuf"})
        raw = {c.topic for c in summary.channels.values() if c.message_encoding == "regolab-frames"}
        assert {"camera/frames", "orientation/poses", "fusion/tiles", "lander/events", "motion/events"} <= raw
        assert {"/tf", "/camera/cam0/gray", "/fusion/dem/refined", "/lander/image"} <= set(proto), proto
        decoded: dict[str, list] = {}
        for schema, ch, msg, m in reader.iter_decoded_messages(topics=proto):
            decoded.setdefault(ch.topic, []).append(m)
        counts = summary.statistics.channel_message_counts
        for c in summary.channels.values():
            if c.message_encoding == "protobuf":
                assert len(decoded.get(c.topic, [])) == counts[c.id] > 0, c.topic
            elif c.message_encoding == "json":
                for _, _, m in reader.iter_messages(topics=[c.topic]):
                    assert set(json.loads(summary.schemas[c.schema_id].data)["required"]) <= set(json.loads(m.data))
    children = {t.child_frame_id for ft in decoded["/tf"] for t in ft.transforms}
    assert "beam" in children and "lander_camera" in children
    assert any(c.startswith("refined/") for c in children) and any(c.startswith("preview/") for c in children)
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
        assert read_raster(out / "tiles" / t["path"]).crs == index["crs"]     # the lunar CRS kept
