"""One simulated scan: rig, plan, terrain, beam perturbations, rendering and truth files.

    from sim.scenario import Scenario
    sc = Scenario(model=3, seed=1, scale="small")       # "small" | "medium" | "full"
    frame = sc.render("cam0", 2)                         # Bayer RGGB uint8, full resolution
    R, C = sc.true_pose(2, "cam0", sc.plan.stations[2])  # what the images really saw
    sc.write_setup("out/run"); sc.write_truth("out/run")

Everything is seeded by (model, seed, scale): the same arguments give the same terrain,
perturbations and noise. The terrain is built on first use (``sc.terrain``), which takes
a while at "full" scale (tests/bench/bench_sim.py); with ``cache_dir`` (or the environment
variable ``REGOLAB_SIM_CACHE``) it is built once and memory-mapped after.

Truth files (``write_truth``):
- ``truth/height.tif``: the true surface height at the centres of the plan's DEM grid
  (bin frame, 3 mm), nodata outside ``plan.usable_area``;
- ``truth/height_fine.tif``: the terrain grid itself (the renderer's heightfield; each
  sample written as the centre of a cell);
- ``truth/poses.json``: ``{"<station>/<camera>": {"R": 3x3, "C": [x, y, z]}}``, the true
  pose of every camera at every station with the beam at the planned axis position;
- ``truth/perturbations.json``: ``{"stations": [{"station", "t": [m], "rvec": [rad],
  "pivot_beam"}]}``, the beam's error at each station (rotation about the pivot);
- ``truth/landing_sites.json``: ``{"sites": [{"centre", "semi_axes", "angle_deg", "height",
  "outline": [[x, y], ...]}]}``, metres in the bin frame;
- ``truth/features.json``: ``{"frame": "bin", "features": [...]}``, every crater and stone
  the terrain generator placed, in order (``sim.terrain.add_crater`` / ``add_stone``):
  ``kind`` (crater | stone), ``group`` (scattered; bowl and wall: model 3's large bowls and
  the craters on them; plateau, ridge: model 4), ``centre`` [x, y]; craters ``diameter``,
  ``depth`` (below the surface dug into), ``rim``; stones ``size``, ``semi_axes``,
  ``angle_deg``, ``sharp``, ``base`` (ground level), ``height`` (top above ``base``). A later
  feature may cover an earlier one: the truth rasters are what was left.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nodes.lib.calibration import CameraModel, save_calibration
from nodes.lib.run_folder import RunFolder
from nodes.lib.scan_plan import camera_footprint, make_plan, save_plan
from nodes.runtime.atomic import folder_made_once, write_text
from sim.rig import SCALES, make_perturbations, make_rig

if TYPE_CHECKING:  # compiled with numba: imported where it renders
    from sim.render import HeightfieldCaster

#: expected height range of each model (what the operator enters into the plan), metres
RELIEF = {1: 0.02, 2: 0.12, 3: 0.35, 4: 0.4, 5: 0.4}
GRID_RES = {"small": 0.001, "medium": 0.0015, "full": 0.0015}
TERRAIN_VERSION = 5  # bump when the terrain generator changes (invalidates caches)


class Scenario:
    """A seeded simulated testbed run (see the module docstring)."""

    def __init__(
        self,
        model: int = 3,
        seed: int = 1,
        scale: str = "small",
        res: float | None = None,
        dem_path: str | None = None,
        dem_scale: float = 0.5,
        sigma_t: float = 0.002,
        sigma_r_deg: float = 0.02,
        supersample: int = 2,
        cache_dir: str | os.PathLike | None = None,
        dem_res: float = 0.003,
    ):
        if model not in RELIEF:
            raise ValueError(f"model must be one of {sorted(RELIEF)}, got {model!r}")
        if scale not in SCALES:
            raise ValueError(f"scale must be one of {sorted(SCALES)}, got {scale!r}")
        self.model, self.seed, self.scale = model, seed, scale
        sp = SCALES[scale]
        self.rig, self.sensors = make_rig(scale, seed)
        self.plan = make_plan(
            self.rig,
            sp["bin_length"],
            sp["bin_width"],
            0.8,
            nominal_height=0.0,
            relief=RELIEF[model],
            dem_res=dem_res,
            extra_stations=sp["extra"],
        )
        self.perturbations = make_perturbations(
            len(self.plan.stations), self.rig, seed, sigma_t, sigma_r_deg
        )
        self.res = res or GRID_RES[scale]
        self.dem_path, self.dem_scale = dem_path, dem_scale
        self.supersample = supersample
        self.section = (0.0, 0.0, sp["bin_length"], sp["bin_width"])
        self._terrain = None
        self._caster: HeightfieldCaster | None = None
        # several processes of a run (camera node, tests) may share one built terrain
        cd = cache_dir or os.environ.get("REGOLAB_SIM_CACHE")
        self.cache_dir = Path(cd) if cd else None

    # ------------------------------------------------------------------ terrain
    def terrain_extent(self, margin: float = 0.05) -> tuple[float, float, float, float]:
        """Bounds (xmin, ymin, xmax, ymax) that every camera sees at every station."""
        pts = []
        z = -RELIEF[self.model]  # the lowest ground is the farthest and widest
        for k, x in enumerate(self.plan.stations):
            for cam in self.rig.cameras:
                R, C = self.true_pose(k, cam.name, x)
                pts.append(camera_footprint(cam.K, cam.dist, R, C, cam.width, cam.height, z))
        p = np.concatenate(pts)
        return (
            float(p[:, 0].min() - margin),
            float(p[:, 1].min() - margin),
            float(p[:, 0].max() + margin),
            float(p[:, 1].max() + margin),
        )

    @property
    def terrain(self):
        if self._terrain is None:
            self._terrain = self._cached_terrain() if self.cache_dir else self._make_terrain()
        return self._terrain

    def _make_terrain(self):
        from sim.terrain import make_terrain

        ua = self.plan.usable_area
        return make_terrain(
            self.model,
            self.seed,
            self.terrain_extent(),
            self.section,
            self.res,
            dem_path=self.dem_path,
            dem_scale=self.dem_scale,
            site_box=(ua[0] + 0.01, ua[1] + 0.01, ua[2] - 0.01, ua[3] - 0.01),
        )

    def _cached_terrain(self):
        """The terrain from ``cache_dir`` (``.npy`` files, memory-mapped), built once."""
        import hashlib
        import pickle

        key = hashlib.sha1(
            repr(
                (
                    TERRAIN_VERSION,
                    self.model,
                    self.seed,
                    self.scale,
                    self.res,
                    self.dem_path,
                    self.dem_scale,
                )
            ).encode()
        ).hexdigest()[:12]
        d = self.cache_dir / f"terrain_m{self.model}_s{self.seed}_{self.scale}_{key}"
        if (d / "meta.pkl").is_file():
            meta = pickle.loads((d / "meta.pkl").read_bytes())
            t = meta["terrain"]
            for k in ("height", "albedo", "radiance"):
                setattr(t, k, np.load(d / f"{k}.npy", mmap_mode="r"))
            return t
        t = self._make_terrain()

        def save(tmp: Path) -> None:
            for k in ("height", "albedo", "radiance"):
                np.save(tmp / f"{k}.npy", getattr(t, k))
            from copy import copy

            meta = copy(t)
            meta.height = meta.albedo = meta.radiance = None
            (tmp / "meta.pkl").write_bytes(pickle.dumps({"terrain": meta}))

        folder_made_once(d, save)
        return t

    @property
    def caster(self) -> HeightfieldCaster:
        if self._caster is None:
            t = self.terrain
            from sim.render import HeightfieldCaster

            self._caster = HeightfieldCaster(t.height, t.x0, t.y0, t.res, t.radiance)
        return self._caster

    # ------------------------------------------------------------------ poses
    def _camera(self, camera) -> tuple[int, CameraModel]:
        if isinstance(camera, (int, np.integer)):
            if not 0 <= camera < len(self.rig.cameras):
                raise ValueError(
                    f"camera index {camera} out of range 0..{len(self.rig.cameras) - 1}"
                )
            return int(camera), self.rig.cameras[camera]
        for i, c in enumerate(self.rig.cameras):
            if c.name == camera:
                return i, c
        raise ValueError(f"no camera {camera!r} (have {self.rig.names})")

    def _axis(self, station: int, x_measured):
        """Mean axis position and the beam's yaw from the two axes' difference."""
        if x_measured is None:
            return float(self.plan.stations[station]), 0.0
        xm = np.atleast_1d(np.asarray(x_measured, np.float64))
        if xm.size == 1:
            return float(xm[0]), 0.0
        if xm.size != 2:
            raise ValueError(f"x_measured must be one position or one per axis (2), got {xm}")
        # axis 0 carries the beam's y = 0 end, axis 1 the y = bin_width end: the far end
        # ahead turns the beam clockwise seen from above (negative about +z)
        return float(xm.mean()), -float(np.arctan2(xm[1] - xm[0], self.plan.bin_width))

    def true_pose(self, station: int, camera, x_measured=None) -> tuple[np.ndarray, np.ndarray]:
        """(R bin->camera, C metres) of ``camera`` (name or index) at ``station`` with the
        beam at ``x_measured`` (one value, or one per axis; default the planned position),
        including the station's seeded beam perturbation."""
        if not 0 <= station < len(self.perturbations):
            raise ValueError(f"station {station} out of range 0..{len(self.perturbations) - 1}")
        _, cam = self._camera(camera)
        x, yaw = self._axis(station, x_measured)
        return self.perturbations[station].apply(cam, x, yaw)

    def nominal_pose(self, camera, x_measured) -> tuple[np.ndarray, np.ndarray]:
        """(R, C) from the calibration and the (mean) axis position alone."""
        _, cam = self._camera(camera)
        xm = float(np.mean(np.atleast_1d(np.asarray(x_measured, np.float64))))
        return cam.nominal_pose(xm)

    # ------------------------------------------------------------------ images
    def render(
        self,
        camera,
        station: int,
        x_measured=None,
        exposure_us: float | None = None,
        gain: float | None = None,
    ) -> dict:
        """One full-resolution frame: dict(bayer=(H, W) uint8 RGGB, exposure_us, gain).

        exposure_us, gain: override the camera's own (seeded) settings."""
        i, cam = self._camera(camera)
        R, C = self.true_pose(station, camera, x_measured)
        rad = self.caster.radiance_image(
            cam.K, cam.dist, R, C, cam.width, cam.height, self.supersample
        )
        rng = np.random.default_rng([self.seed, self.model, station, i, 99])
        s = self.sensors[i]
        exp = s.exposure_us if exposure_us is None else float(exposure_us)
        g = s.gain if gain is None else float(gain)
        from sim.render import sensor_image

        return {"bayer": sensor_image(rad, cam.K, s, rng, exp, g), "exposure_us": exp, "gain": g}

    def true_depth(self, K, dist, R, C, width: int, height: int) -> np.ndarray:
        """(height, width) float32 z-depth (metres) at pixel centres for any camera; NaN on miss."""
        return self.caster.depth_image(K, dist, R, C, width, height)

    # ------------------------------------------------------------------ files
    def write_setup(self, out_dir) -> None:
        """``setup/calibration.json`` and ``setup/plan.json`` under ``out_dir``."""
        run = RunFolder(out_dir)
        run.setup.mkdir(parents=True, exist_ok=True)
        save_calibration(self.rig, run.calibration)
        save_plan(self.plan, run.plan)

    def truth_dem(self, grid=None) -> np.ndarray:
        """(rows, cols) float32 true heights at the DEM grid's cell centres, NaN outside the
        usable area (row 0 at the grid's y_top); ``grid``: another one (``DemGrid`` of
        ``nodes.lib.scan_plan``, e.g. of a finer cell) instead of the plan's."""
        g = self.plan.dem_grid if grid is None else grid
        xc, yc = g.cell_centres()
        X, Y = np.meshgrid(xc, yc)
        h = self.terrain.height_at(X, Y).astype(np.float32)
        ua = self.plan.usable_area
        h[(X < ua[0]) | (X > ua[2]) | (Y < ua[1]) | (Y > ua[3])] = np.nan
        return h

    def write_truth(self, out_dir) -> None:
        """The truth files listed in the module docstring, under ``out_dir/truth``."""
        from nodes.lib.geotiff import Raster, write_raster

        run = RunFolder(out_dir)
        run.truth.mkdir(parents=True, exist_ok=True)
        g = self.plan.dem_grid
        tags = {"model": self.model, "seed": self.seed, "scale": self.scale}
        write_raster(run.truth_height, Raster(self.truth_dem(), g.x0, g.y_top, g.res, "bin", tags))
        t = self.terrain
        r = t.res
        write_raster(
            run.truth_height_fine,
            Raster(t.height[::-1].copy(), t.x0 - r / 2, t.extent[3] + r / 2, r, "bin", tags),
        )
        poses = {}
        for k, x in enumerate(self.plan.stations):
            for cam in self.rig.cameras:
                R, C = self.true_pose(k, cam.name, x)
                poses[f"{k}/{cam.name}"] = {"R": R.tolist(), "C": C.tolist()}
        import cv2

        _write_json(run.truth_poses, poses)
        _write_json(
            run.truth_perturbations,
            {
                "stations": [
                    {
                        "station": k,
                        "t": p.t.tolist(),
                        "rvec": cv2.Rodrigues(p.R)[0].ravel().tolist(),
                        "pivot_beam": p.pivot.tolist(),
                    }
                    for k, p in enumerate(self.perturbations)
                ]
            },
        )
        _write_json(
            run.truth_landing_sites,
            {"frame": "bin", "sites": [s.to_json() for s in t.landing_sites]},
        )
        _write_json(run.truth_features, {"frame": "bin", "features": t.features})


def _write_json(path: Path, doc) -> None:
    write_text(path, json.dumps(doc, indent=1))
