import numpy as np
import pytest

from nodes.camera.debayer import bayer_to_gray_half
from nodes.orientation.pipeline import Frame


def scan(model: int, seed: int = 1, scale: str = "small"):
    """Rendered half-resolution frames of a small simulated scan with nominal and true poses."""
    from sim.scenario import Scenario
    sc = Scenario(model, seed, scale)
    frames, Rt, Ct = [], [], []
    for s, x in enumerate(sc.plan.stations):
        for cam in sc.rig.cameras:
            g = bayer_to_gray_half(sc.render(cam.name, s)["bayer"])
            R, C = sc.nominal_pose(cam.name, x)
            frames.append(Frame(f"{s}/{cam.name}", s, cam.name, g, R, C))
            R, C = sc.true_pose(s, cam.name, x)
            Rt.append(R)
            Ct.append(C)
    cams = {c.name: c.half() for c in sc.rig.cameras}
    return sc, frames, np.array(Rt), np.array(Ct), cams


_cache = {}


@pytest.fixture(scope="session")
def small_scan():
    def get(model):
        if model not in _cache:
            _cache[model] = scan(model)
        return _cache[model]
    return get
