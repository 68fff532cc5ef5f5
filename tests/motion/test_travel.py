"""The motion node's default software limits: the bin, widened to the plan's own stations
(a plan's end stations lie past the section by design, and differ by seed)."""

from __future__ import annotations

import logging

import pytest

from nodes.lib.scan_plan import save_plan
from nodes.motion.__main__ import MotionNode
from sim.scenario import Scenario


@pytest.mark.parametrize("seed", [1, 11, 12])
def test_every_station_of_the_plan_is_inside_the_default_travel(tmp_path, seed):
    plan = Scenario(model=3, seed=seed, scale="medium").plan
    path = save_plan(plan, tmp_path / "plan.json")
    lo, hi = MotionNode._travel({"travel": [], "plan": str(path)}, logging.getLogger("t"))
    assert lo <= 0.0 and hi >= plan.bin_length
    assert all(lo <= x <= hi for x in plan.stations), (lo, hi, plan.stations)


def test_a_given_travel_is_kept_as_given(tmp_path):
    plan = Scenario(model=3, seed=11, scale="medium").plan
    path = save_plan(plan, tmp_path / "plan.json")
    p = {"travel": [0.0, 1.0], "plan": str(path)}
    assert MotionNode._travel(p, logging.getLogger("t")) == (0.0, 1.0)
