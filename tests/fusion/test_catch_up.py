"""Fusion catching up from the depth files after a respawn (nodes.lib.depth_files)."""

import json
import logging

import numpy as np
import pytest

from nodes.fusion.dem import DemGrid
from nodes.fusion.metrics import dem_metrics
from nodes.fusion.session import FusionSession
from nodes.lib import depth_files as df
from nodes.lib.geotiff import read_raster

from .test_node import GRID, depth_messages

LOG = logging.getLogger("t")


def test_depth_file_round_trip_and_bad_names(tmp_path):
    ((f, a),) = depth_messages("preview")[0][:1]
    f = {**f, "pair_id": "cam0/3-4"}
    path = df.write_depth_file(tmp_path, f, a)
    assert path == tmp_path / "depth" / "preview" / "cam0" / "3-4.npz"
    f2, a2 = df.read_depth_file(path)
    assert f2 == f and np.array_equal(a2["depth"], a["depth"], equal_nan=True)
    assert list(df.pair_files(path.parents[1])) == ["cam0/3-4"]
    assert not list(tmp_path.rglob("*.part*"))
    with pytest.raises(df.DepthFileError, match="pair_id"):
        df.write_depth_file(tmp_path, {**f, "pair_id": "../x"}, a)
    path.write_bytes(b"garbage")
    with pytest.raises(df.DepthFileError, match="3-4.npz"):
        df.read_depth_file(path)


def test_a_restarted_session_fuses_every_file_once_and_skips_finished_passes(tmp_path):
    grid = DemGrid.from_dict(GRID)
    prev, truth = depth_messages("preview")
    first = FusionSession(grid, tmp_path, log=LOG)
    for f, a in prev:  # written by the matchers, before sending
        df.write_depth_file(tmp_path, f, a)
    for f, a in prev[:2]:  # the first session saw two, then died
        first.add_depth(f, a)
    df.write_pass_complete(tmp_path, "preview", [f["pair_id"] for f, _ in prev])
    second = FusionSession(grid, tmp_path, log=LOG)
    assert second.ingest_files() == ["preview"]
    second.finish("preview")
    second.record_inputs("preview")
    rec = json.loads((tmp_path / "dem" / "pel_dem_inputs.json").read_text())["passes"]["preview"]
    assert sorted(rec["pair_ids"]) == sorted(f["pair_id"] for f, _ in prev)
    assert rec["n_fused"] == len(prev) == rec["from_files"] == rec["n_expected"]
    dem = read_raster(tmp_path / "dem" / "pel_dem_preview.tif")
    assert int(dem.tags["n_fused"]) == len(prev)
    assert dem_metrics(dem, truth)["rmse_plane"] < 3e-3
    third = FusionSession(grid, tmp_path, log=LOG)  # the pass is done: not redone
    assert third.ingest_files() == [] and third.add_depth(*prev[0]) is None
    assert third.progress("preview") == (len(prev), len(prev))


def test_files_of_an_earlier_run_into_the_same_folder_are_ignored(tmp_path):
    import os
    import time

    grid = DemGrid.from_dict(GRID)
    prev, _ = depth_messages("preview")
    old = FusionSession(grid, tmp_path, log=LOG)
    for f, a in prev:
        df.write_depth_file(tmp_path, f, a)
        old.add_depth(f, a)
    df.write_pass_complete(tmp_path, "preview", [f["pair_id"] for f, _ in prev])
    old.finish("preview")
    old.record_inputs("preview")
    t = time.time() - 3600  # that run was an hour ago
    for p in tmp_path.rglob("*"):
        os.utime(p, (t, t))
    new = FusionSession(grid, tmp_path, log=LOG, since=time.time() - 1.0)
    assert new.ingest_files() == [] and new.progress("preview") == (0, -1)
    df.write_depth_file(tmp_path, *prev[0])  # this run's first map
    assert new.ingest_files() == [] and new.progress("preview") == (1, -1)


def test_an_unreadable_depth_file_is_a_failure_and_the_pass_completes_without_it(tmp_path):
    from nodes.lib.failures import read_failures

    grid = DemGrid.from_dict(GRID)
    prev, truth = depth_messages("preview")
    paths = [df.write_depth_file(tmp_path, f, a) for f, a in prev]
    paths[1].write_bytes(paths[1].read_bytes()[:200])  # cut short on the disk
    df.write_pass_complete(tmp_path, "preview", [f["pair_id"] for f, _ in prev])
    s = FusionSession(grid, tmp_path, log=LOG)
    assert s.ingest_files() == ["preview"]
    assert s.ingest_files(everything=False) == []  # not read (nor reported) again
    bad = prev[1][0]["pair_id"]
    fails = read_failures(tmp_path)
    assert [(f["stage"], f["pass_id"], f["item"]) for f in fails] == [("fusion", "preview", bad)]
    assert str(paths[1]) in fails[0]["reason"]
    assert [r["item"] for r in s.failed("preview")] == [bad]
    s.finish("preview")
    dem = read_raster(tmp_path / "dem" / "pel_dem_preview.tif")
    assert int(dem.tags["n_fused"]) == len(prev) - 1
    assert dem_metrics(dem, truth)["coverage"] > 0


def test_a_refused_live_map_of_an_announced_pass_counts_as_failed(tmp_path):
    grid = DemGrid.from_dict(GRID)
    prev, _ = depth_messages("preview")
    df.write_pass_complete(tmp_path, "preview", [f["pair_id"] for f, _ in prev])
    s = FusionSession(grid, tmp_path, log=LOG)
    for f, a in prev[:-1]:
        assert s.add_depth(f, a) is None
    assert s.pass_complete({"pass_id": "preview", "n_items": len(prev)}) is None
    f, a = prev[-1]
    assert s.add_depth(f, {**a, "K": np.eye(2)}) == "preview"  # refused: the pass is done
    assert "refused" in s.failed("preview")[0]["reason"]
    # a refused map of a pair the pass does not hold is listed but does not count
    t = FusionSession(grid, tmp_path / "other", log=LOG)
    t.pass_complete({"pass_id": "preview", "n_items": 1})
    assert t.add_depth({**f, "pair_id": "injected/0-1"}, {**a, "K": np.eye(2)}) is None
    assert t.failed("preview") == [] and t.failures.of_pass("preview")


def test_maps_announced_and_never_received_are_failed_by_name_when_the_pass_goes_stale(tmp_path):
    grid = DemGrid.from_dict(GRID)
    prev, _ = depth_messages("preview")
    df.write_pass_complete(tmp_path, "preview", [f["pair_id"] for f, _ in prev])
    s = FusionSession(grid, tmp_path, log=LOG)
    for f, a in prev[:-2]:
        s.add_depth(f, a)
    s.pass_complete({"pass_id": "preview", "n_items": len(prev)})
    assert s.stale(10.0, now=1e12) == ["preview"]
    assert s.give_up_missing("preview", "not received") == 2
    assert sorted(r["item"] for r in s.failed("preview")) == sorted(
        f["pair_id"] for f, _ in prev[-2:]
    )
    assert s.stale(10.0, now=1e12) == []  # complete now: nothing more to wait for
