"""One frame of the lander camera: pose -> 16-bit image, range image, true pose."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba
import numpy as np

from .camera import PinholeCamera
from .photometry import AMBIENT, Sensor, auto_exposure, expose
from .raycast import phase_table, render_kernel
from .scene import Scene


@dataclass
class Frame:
    t: float  # s, the time of the pose
    R: np.ndarray  # 3x3 scene -> camera
    C: np.ndarray  # (3,) m, scene frame
    image: np.ndarray  # (H, W) uint16
    range: np.ndarray  # (H, W) float32 m along each pixel's ray, NaN = sky
    layer: np.ndarray  # (H, W) int8 index into scene.layers hit, -1 = sky
    radiance: np.ndarray  # (H, W) float32 I/F before exposure and noise
    altitude_m: float  # above the surface under the camera
    full_scale: float  # I/F that fills the full well (the largest count by default)
    render_s: float
    exposure_s: float = float("nan")  # the exposure time of full_scale (Sensor.e_per_if_s)


class Renderer:
    """Renders a ``Scene`` through a ``PinholeCamera``.

    albedo: normal albedo A of the lunar-Lambert law; exposure: "auto" (per frame, the
    99.5th percentile of the lit pixels at 85 % of full scale) or the I/F at full scale;
    lod_bias: multiplies the pixel footprint that picks the level of detail (1 = one
    level-L cell per pixel footprint; 0 = always the finest level, aliasing at altitude);
    ambient: diffuse irradiance in the shadows, a fraction of the solar irradiance
    (earthshine and sunlight scattered by the terrain; ``photometry.AMBIENT``, 0 = black
    umbra); sensor: the detector (``photometry.Sensor``: noise, gain, bit depth, point
    spread; its ``noise`` is ``noise`` here).
    """

    def __init__(
        self,
        scene: Scene,
        camera: PinholeCamera,
        albedo: float = 0.12,
        exposure: str | float = "auto",
        noise: bool = True,
        seed: int = 0,
        lod_bias: float = 1.0,
        block: int = 16,
        tile: int = 32,
        ambient: float = AMBIENT,
        sensor: Sensor | None = None,
    ):
        self.scene = scene
        self.camera = camera
        self.albedo = float(albedo)
        if exposure != "auto" and not (isinstance(exposure, (int, float)) and exposure > 0):
            raise ValueError(f"exposure must be 'auto' or a positive I/F, got {exposure!r}")
        self.exposure = exposure
        self.noise = bool(noise)
        self.sensor = Sensor(noise=self.noise) if sensor is None else sensor
        self.seed = int(seed)
        self.lod_bias = float(lod_bias)
        self.block = int(block)  # pixel blocks with a common free distance (0: off)
        self.rays = camera.rays()
        self.phase = phase_table()
        self.tile = int(tile)  # pixel tiles handed out to the threads one by one
        if self.tile < 1 or self.block < 0:
            raise ValueError(f"tile must be >= 1 and block >= 0, got {tile}, {block}")
        if not (0.0 <= ambient < 1.0):
            raise ValueError(
                f"ambient must be in [0, 1) (a fraction of the sunlight), got {ambient}"
            )
        self.ambient = float(ambient)
        # per-frame scratch, reused (what a Frame holds is allocated per frame)
        self.steps = np.empty((camera.height, camera.width), np.int32)
        self._queue = np.zeros(numba.get_num_threads() + 1, np.int64)

    def trace(self, R: np.ndarray, C: np.ndarray):
        """(radiance I/F, range, layer) for the pose, no exposure or noise."""
        R = np.asarray(R, dtype=np.float64)
        C = np.asarray(C, dtype=np.float64).reshape(3)
        if R.shape != (3, 3) or abs(np.linalg.det(R) - 1.0) > 1e-6 or not np.all(np.isfinite(C)):
            raise ValueError("pose: R must be a 3x3 rotation and C a finite 3-vector")
        s = self.scene
        H, W = self.camera.height, self.camera.width
        rad = np.empty((H, W), np.float32)
        rng = np.empty((H, W), np.float32)
        lay = np.empty((H, W), np.int8)
        n = numba.get_num_threads()
        if self._queue.shape[0] != n + 1:
            self._queue = np.zeros(n + 1, np.int64)
        self._queue[:] = 0
        render_kernel(
            self.rays,
            np.ascontiguousarray(R.T),
            C,
            self.camera.pixel_angle * self.lod_bias,
            s.hflat,
            s.lflat,
            s.mflat,
            s.gflat,
            s.hoff,
            s.hshape,
            s.moff,
            s.nlev,
            s.lp,
            s.sun_vector,
            self.albedo,
            self.phase,
            self.ambient,
            self.tile,
            self.block,
            self._queue,
            rad,
            rng,
            lay,
            self.steps,
        )
        return rad, rng, lay

    def render(
        self, R: np.ndarray, C: np.ndarray, t: float = 0.0, exposure_s: float | None = None
    ) -> Frame:
        """The frame of pose (R, C) at time t (s); ``exposure_s``: an exposure time for this
        frame instead of the renderer's exposure (full scale = full well / (e_per_if_s t))."""
        t0 = time.perf_counter()
        rad, rng, lay = self.trace(R, C)
        sen = self.sensor
        if exposure_s is not None:
            if not exposure_s > 0:
                raise ValueError(f"exposure_s must be > 0, got {exposure_s}")
            fs = sen.full_well_e / (sen.e_per_if_s * float(exposure_s))
        elif self.exposure == "auto":
            # metering on the sunlit pixels (above the ambient light of the shadows)
            fs = auto_exposure(rad, floor=self.albedo * self.ambient * 1.001)
        else:
            fs = float(self.exposure)
        img = expose(rad, fs, t=t, seed=self.seed, sensor=sen)
        C = np.asarray(C, dtype=np.float64).reshape(3)
        ground = float(self.scene.height(C[0], C[1]))
        alt = float(C[2] - ground) if np.isfinite(ground) else float("nan")
        return Frame(
            float(t),
            np.asarray(R, float),
            C,
            img,
            rng,
            lay,
            rad,
            alt,
            fs,
            time.perf_counter() - t0,
            sen.full_well_e / (sen.e_per_if_s * fs),
        )
