"""The fusion node: passes, deduplication, files of a run; and the real process on topics."""

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from nodes.fusion import synthetic as S
from nodes.fusion.__main__ import make_include
from nodes.fusion.dem import DemGrid
from nodes.fusion.metrics import dem_metrics
from nodes.fusion.session import FusionSession
from nodes.lib import datasets
from nodes.lib.geotiff import read_raster
from nodes.runtime.launch import node_argv, node_env
from nodes.runtime.params import defaults

ROOT = Path(__file__).resolve().parents[2]
BX, BY = 0.45, 0.36
GRID = {"x0": 0.0, "y_top": BY, "res": 0.003, "rows": 120, "cols": 150}
BLEND = {
    "blend_size_m": 600.0,
    "a_margin_m": 30.0,
    "a_taper_m": 150.0,
    "taper_m": 5.0,
    "tiles_radius_m": 2500.0,
    "base_kind": "synthetic",
}


def depth_messages(pass_id, seed=0, rot_sigma=0.0):
    terrain = S.Terrain.random(BX, BY, seed=1)
    views = S.beam_views(BX, BY, 110, 90, 500.0, 1.5)
    poses = S.beam_views(BX, BY, 110, 90, 500.0, 1.5, seed=seed, rot_sigma=rot_sigma)
    out = []
    for i, (v, p) in enumerate(zip(views, poses, strict=True)):
        d = S.corrupt(S.true_depth(terrain, v), 0.0005, 0.01, i)
        fields = {
            "pair_id": f"{v.name}+{i}",
            "pass_id": pass_id,
            "frame_id": v.name,
            "camera": v.name.split("/")[1],
            "min_disparity": 0.0,
            "n_disparities": 64,
            "valid_fraction": 1.0,
            "compute_s": 0.0,
        }
        arrays = {
            "depth": d,
            "valid": np.isfinite(d),
            "R": p.R,
            "C": p.C,
            "K": p.K,
            "dist": np.zeros(5),
        }
        out.append((fields, arrays))
    return out, S.truth_raster(terrain, DemGrid.from_dict(GRID))


def params():
    from nodes.fusion.__main__ import PARAMS

    p = defaults(PARAMS)
    p.update(BLEND)
    return p


def test_session_passes_dedupe_and_files(tmp_path):
    grid = DemGrid.from_dict(GRID)
    import logging

    s = FusionSession(
        grid,
        tmp_path,
        preview_period_s=0.0,
        include=make_include(params(), tmp_path, None, logging.getLogger("t")),
    )
    prev, truth = depth_messages("preview", seed=3, rot_sigma=np.radians(0.3))
    assert s.pass_complete({"pass_id": "preview", "n_items": len(prev)}) is None
    for f, a in prev[:3]:
        assert s.add_depth(f, a) is None
    assert s.add_depth(*prev[0]) is None  # a repeat is not fused twice
    assert s.progress("preview") == (3, len(prev))
    assert s.stale(60.0) == [] and s.stale(60.0, now=1e12) == ["preview"]
    assert s.preview_due(now=1e12)
    path, fused = s.write_preview()
    assert fused.n_fused == 3 and path.name == "pel_dem_preview.tif"
    assert (tmp_path / "dem" / "pel_dem_preview.png").is_file()
    # growing: what no map has seen yet is left NaN, not a membrane
    growing = read_raster(path).data
    assert 0.05 < np.isnan(growing).mean() < 0.95
    assert not fused.filled[np.isnan(fused.height)].any()
    done = [s.add_depth(f, a) for f, a in prev[3:]]
    assert done[-1] == "preview" and not any(done[:-1])
    s.finish("preview")
    assert np.isfinite(read_raster(path).data).all()  # complete: every hole filled
    ref, _ = depth_messages("refined")
    for f, a in ref:  # the refined pass's size comes last here
        assert s.add_depth(f, a) is None
    assert s.pass_complete({"pass_id": "refined", "n_items": len(ref)}) == "refined"
    assert s.stale(0.0, now=1e12) == []  # complete: nothing to time out
    s.finish("refined")
    dem = read_raster(tmp_path / "dem" / "pel_dem.tif")
    assert dem.crs == "bin" and dem.tags["REGOLAB_FRAME"] == "bin"
    for layer in ("count", "mad", "filled", "edges"):
        assert (tmp_path / "dem" / f"pel_dem_{layer}.tif").is_file()
    final = dem_metrics(dem, truth)
    preview = dem_metrics(read_raster(tmp_path / "dem" / "pel_dem_preview.tif"), truth)
    assert final["rmse_plane"] <= 1.5e-3 and preview["rmse_plane"] > 2 * final["rmse_plane"]
    assert int(read_raster(tmp_path / "dem" / "pel_dem.tif").tags["n_fused"]) == len(ref)
    idx = json.loads((tmp_path / "tiles" / "index.json").read_text())
    assert {t["priority"] for t in idx["tiles"]} == {1, 2}
    m = json.loads((tmp_path / "tiles" / "blend_metrics.json").read_text())
    assert m["noise_reduction"] >= 0.9


def test_node_process_end_to_end(tmp_path):
    from nodes.runtime import Publisher, Subscriber

    run = tmp_path / "run"
    run.mkdir()
    p = {"grid": GRID, "out": str(tmp_path / "out"), "preview_period_s": 0.5, **BLEND}
    p.pop("tiles_radius_m")
    argv = node_argv(
        "nodes.fusion",
        "fusion",
        p,
        inputs={"depth": "stereo/depth"},
        outputs={"dem": "fusion/dem", "tiles": "fusion/tiles"},
        policies={"fusion/dem": "latest"},
        run_dir=run,
    )
    proc = subprocess.Popen(argv, cwd=ROOT, env=node_env())
    try:
        tiles = Subscriber(run, "fusion/tiles", node="test-tiles")
        dems = Subscriber(run, "fusion/dem", "latest", node="test-dem")
        pub = Publisher(run, "stereo/depth", node="test-stereo")
        assert pub.wait_for_subscribers(1, timeout=60), "the fusion node never subscribed"
        prev, _ = depth_messages("preview")
        ref, truth = depth_messages("refined")
        for f, a in prev + prev[:2]:  # two repeats
            pub.send("depth_map", f, a)
        pub.send("pass_complete", {"pass_id": "preview", "n_items": len(prev), "what": "depth"})
        for f, a in ref:
            pub.send("depth_map", f, a)
        pub.send("pass_complete", {"pass_id": "refined", "n_items": len(ref), "what": "depth"})
        msg = upd = None
        deadline = time.monotonic() + 120
        while msg is None and time.monotonic() < deadline and proc.poll() is None:
            # a subscriber connects to new publishers while it receives: poll both topics
            upd = dems.recv(timeout=0.2) or upd
            msg = tiles.recv(timeout=0.2)
        assert msg is not None and msg.type == "tiles_ready", "no tiles_ready arrived"
        idx = json.loads(Path(msg.fields["index_path"]).read_text())
        assert msg.fields["n_tiles"] == len(idx["tiles"]) >= 3
        while (m := dems.recv(timeout=1.0)) is not None:  # the latest is the final DEM's
            upd = m
        assert upd is not None and upd.fields["final"] and upd.fields["n_fused"] == len(ref)
        dem = read_raster(tmp_path / "out" / "dem" / "pel_dem.tif")
        assert int(dem.tags["n_fused"]) == len(ref)
        assert dem_metrics(dem, truth)["rmse_plane"] <= 1.5e-3
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert proc.returncode == 0


def test_inclusion_failure_keeps_the_dem(tmp_path):
    import logging

    p = params()
    p["site_lat"] = 10.0  # far from the synthetic base around the pole
    p["base_kind"] = "file"
    p["base"] = str(datasets.KEPLER)
    p["base_scale"] = 0.5
    s = FusionSession(
        DemGrid.from_dict(GRID),
        tmp_path,
        include=make_include(p, tmp_path, None, logging.getLogger("t")),
    )
    ref, _ = depth_messages("refined")
    s.pass_complete({"pass_id": "refined", "n_items": len(ref)})
    done = [s.add_depth(f, a) for f, a in ref]
    assert done[-1] == "refined"
    s.finish("refined")
    assert (tmp_path / "dem" / "pel_dem.tif").is_file() and s.index_path is None


def test_a_final_dem_that_cannot_be_included_ends_the_run_naming_it(tmp_path):
    """No tiles would come, and the descent waits for them: the node ends the run."""
    from nodes.runtime import Publisher, watchdog

    run = tmp_path / "run"
    run.mkdir()
    p = {
        "grid": GRID,
        "out": str(tmp_path / "out"),
        **BLEND,
        "site_lat": 10.0,
        "base_kind": "file",
        "base": str(datasets.KEPLER),
        "base_scale": 0.5,
    }  # the site is not on this base
    argv = node_argv("nodes.fusion", "fusion", p, inputs={"depth": "stereo/depth"}, run_dir=run)
    proc = subprocess.Popen(argv, cwd=ROOT, env=node_env())
    try:
        pub = Publisher(run, "stereo/depth", node="test-stereo")
        assert pub.wait_for_subscribers(1, timeout=60), "the fusion node never subscribed"
        ref, _ = depth_messages("refined")
        for f, a in ref:
            pub.send("depth_map", f, a)
        pub.send("pass_complete", {"pass_id": "refined", "n_items": len(ref), "what": "depth"})
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 1
    why = watchdog.ended(run, "fusion", proc.pid)
    assert why and "could not be included into the base, no tiles" in why, why
    assert (tmp_path / "out" / "dem" / "pel_dem.tif").is_file()  # the DEM is kept
