"""``python -m sim.testbed``: writes a simulated scan's setup (calibration.json, plan.json)
and truth files under ``out`` with ``sim.scenario.Scenario``, reports ready, and stays up
until the run ends (so that the launcher starts the drives and the chain after it)."""

from __future__ import annotations

import sys
from pathlib import Path

from nodes.runtime import Node, Param
from sim.rig import SCALES
from sim.scenario import RELIEF

# the DEM cell for the gray the camera node makes (its ``gray``): about one ground pixel
DEM_RES = {"half": 0.003, "full": 0.0015}

PARAMS = {
    "model": Param(
        int, 3, "terrain model of the soil bin (sim/terrain.py)", choices=sorted(RELIEF)
    ),
    "seed": Param(int, 1, "seed of the terrain, the rig's errors and the noise"),
    "scale": Param(str, "small", "size of the bin and the rig (sim/rig.py)", choices=list(SCALES)),
    "out": Param(str, None, "the run's folder: setup/ and truth/ go there"),
    "truth": Param(bool, True, "also write the truth files (truth/: heights, poses)"),
    "cache_dir": Param(str, "", "terrain cache folder; empty: $REGOLAB_SIM_CACHE or none"),
    "resolution": Param(
        str,
        "half",
        "the plan's DEM cell: half (3 mm, for half-resolution gray) | full (1.5 mm)",
        choices=tuple(DEM_RES),
    ),
}


def main(argv=None) -> int:
    node = Node("testbed", PARAMS, argv)
    p = node.params
    from sim.scenario import Scenario

    sc = Scenario(
        model=p["model"],
        seed=p["seed"],
        scale=p["scale"],
        cache_dir=p["cache_dir"] or None,
        dem_res=DEM_RES[p["resolution"]],
    )
    out = Path(p["out"])
    sc.write_setup(out)
    if p["truth"]:
        sc.write_truth(out)
    node.log.info(
        "setup%s written to %s: %d stations, cameras %s",
        " and truth" if p["truth"] else "",
        out,
        len(sc.plan.stations),
        sc.rig.names,
    )
    node.ready()
    for _ in node.events():
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
