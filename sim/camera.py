"""The simulated cameras, a camera backend (``backend = "sim.camera:SimCamera"`` on the
camera node, launch/pel_scan.toml): each capture rendered by ``sim.scenario.Scenario``."""

from __future__ import annotations

from nodes.lib.cameras import CameraTimeout
from sim.scenario import Scenario


class SimCamera:
    """Renders through ``sim.scenario.Scenario``: the TRUE pose of the station, i.e. with
    the beam's perturbation and the measured axis positions, as the real rig would see."""

    def __init__(self, params: dict):
        self.scenario = Scenario(
            model=params["model"],
            seed=params["seed"],
            scale=params["scale"],
            cache_dir=params.get("cache_dir") or None,
        )
        self.rig = self.scenario.rig
        self.cameras = list(self.rig.names)
        # test hook: the first n captures time out
        self._timeouts_left = int(params.get("inject_timeouts", 0))

    def capture(self, camera: str, station: int, x_measured) -> dict:
        if self._timeouts_left > 0:
            self._timeouts_left -= 1
            raise CameraTimeout(f"{camera}: simulated capture timeout")
        f = self.scenario.render(camera, station, x_measured)
        return {
            "bayer": f["bayer"],
            "exposure_us": float(f["exposure_us"]),
            "gain": float(f["gain"]),
        }
