"""The scan plan: overlaps of the full testbed, file round trip, clear errors."""

import itertools
import json

import numpy as np
import pytest

from nodes.lib.scan_plan import (
    PlanError,
    camera_footprint,
    inner_interval,
    load_plan,
    make_plan,
    save_plan,
)
from sim.rig import make_rig


@pytest.fixture(scope="module")
def full():
    rig, _ = make_rig("full", seed=1)
    return rig, make_plan(rig, 6.0, 5.0, 0.8, extra_stations=2)


def _interval(cam, x, axis):
    R, C = cam.nominal_pose(x)
    return inner_interval(camera_footprint(cam.K, cam.dist, R, C, cam.width, cam.height, 0.0), axis)


def test_full_plan_has_the_papers_overlaps_and_gsd(full):
    rig, plan = full
    assert len(rig.cameras) == 5 and 18 <= plan.n_stations <= 22
    for cam in rig.cameras:
        a = [_interval(cam, x, 0) for x in plan.stations]
        for (lo0, hi0), (lo1, _) in itertools.pairwise(a):
            assert (hi0 - lo1) / (hi0 - lo0) == pytest.approx(0.8, abs=0.005)
    across = sorted(_interval(c, 0.0, 1) for c in rig.cameras)
    for (lo0, hi0), (lo1, _) in itertools.pairwise(across):
        assert 0.45 < (hi0 - lo1) / (hi0 - lo0) < 0.55
    # 3 mm at half resolution: a half-res pixel covers 3 mm of sand in the image centre
    cam = rig.cameras[2]
    assert cam.C_beam[2] / cam.half().K[0, 0] == pytest.approx(0.003, rel=0.01)
    # the whole section is usable and on the 3 mm DEM grid
    assert plan.usable_area == pytest.approx((0.0, 0.0, 6.0, 5.0), abs=0.003)
    g = plan.dem_grid
    assert g.res == 0.003 and g.cols * g.res >= 6.0 and g.rows * g.res >= 5.0


def test_every_usable_point_is_seen_from_three_stations(full):
    rig, plan = full
    cam = rig.cameras[0]
    lo, hi = _interval(cam, 0.0, 0)
    ua = plan.usable_area
    n = np.array(
        [sum(lo + s <= x <= hi + s for s in plan.stations) for x in np.linspace(ua[0], ua[2], 200)]
    )
    assert n.min() >= 3 and np.median(n) >= 4.5  # 80 % overlap: 5 views inside


def test_plan_file_round_trip(tmp_path, full):
    _, plan = full
    p = save_plan(plan, tmp_path / "plan.json")
    back = load_plan(p)
    assert back.stations == plan.stations and back.dem_grid == plan.dem_grid
    assert back.usable_area == pytest.approx(plan.usable_area)
    assert back.relief == plan.relief and back.nominal_height == plan.nominal_height


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d.pop("stations"), "stations"),
        (lambda d: d.__setitem__("stations", ["a"]), "stations"),
        (lambda d: d["dem_grid"].pop("res"), "dem_grid"),
        (lambda d: d.__setitem__("usable_area", [1, 0, 0, 1]), "usable_area"),
        (lambda d: d.__setitem__("version", 9), "version"),
        (lambda d: d.__setitem__("relief", "high"), "relief"),
    ],
)
def test_malformed_plan_is_refused_by_name(tmp_path, full, edit, words):
    _, plan = full
    p = save_plan(plan, tmp_path / "plan.json")
    doc = json.loads(p.read_text())
    edit(doc)
    p.write_text(json.dumps(doc))
    with pytest.raises(PlanError, match=words):
        load_plan(p)


def test_unreadable_plan_names_the_file(tmp_path):
    with pytest.raises(PlanError, match="not found"):
        load_plan(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(PlanError, match="bad.json"):
        load_plan(tmp_path / "bad.json")


def test_bad_plan_arguments():
    rig, _ = make_rig("small")
    with pytest.raises(PlanError, match="overlap"):
        make_plan(rig, 1.0, 1.0, overlap_along=1.2)
    with pytest.raises(PlanError, match="positive"):
        make_plan(rig, -1.0, 1.0)
