"""Synthetic test images for the orientation stages: an analytic band-limited texture.

The texture is a sum of random plane waves below 0.2 cycles per pixel, evaluated exactly at
any (warped) coordinate, so a second image under a known affine map has no resampling error.
"""

from __future__ import annotations

import numpy as np


class Texture:
    def __init__(self, seed: int = 1, n_waves: int = 300, f_max: float = 0.2):
        rng = np.random.default_rng(seed)
        fr = rng.uniform(0.01, f_max, n_waves)
        th = rng.uniform(0, 2 * np.pi, n_waves)
        self.k = np.stack([np.cos(th), np.sin(th)], 1) * (2 * np.pi * fr)[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, n_waves)
        self.amp = 1.0 / (fr * 30 + 1)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.zeros(x.shape)
        for (kx, ky), p, a in zip(self.k, self.phase, self.amp, strict=True):
            out += a * np.cos(kx * x + ky * y + p)
        return out


def affine_pair(M: np.ndarray, c: np.ndarray, shape=(200, 240), noise: float = 0.5, seed: int = 1):
    """img1(x) = f(x), img2(x') = f(M x' + c): a point x of image 1 is at M^-1 (x - c) in
    image 2."""
    f = Texture(seed)
    rng = np.random.default_rng(seed + 100)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    a = f(xx, yy)
    b = f(M[0, 0] * xx + M[0, 1] * yy + c[0], M[1, 0] * xx + M[1, 1] * yy + c[1])
    lo, hi = a.min(), a.max()
    img1 = (a - lo) / (hi - lo) * 200 + 20 + rng.normal(0, noise, shape)
    img2 = (b - lo) / (hi - lo) * 180 + 30 + rng.normal(0, noise, shape)  # gain and offset differ
    return img1, img2


def render_scan(model: int, seed: int = 1, scale: str = "small"):
    """A simulated scan rendered as the orientation sees it: (scenario, frames with nominal
    poses at half resolution, true R (F, 3, 3), true C (F, 3) metres, axis x (F,) metres,
    half-resolution cameras by name)."""
    from nodes.lib.debayer import bayer_to_gray_half
    from nodes.orientation.pipeline import Frame
    from sim.scenario import Scenario

    sc = Scenario(model, seed, scale)
    frames, Rt, Ct, X = [], [], [], []
    for s, x in enumerate(sc.plan.stations):
        for cam in sc.rig.cameras:
            g = bayer_to_gray_half(sc.render(cam.name, s)["bayer"])
            R, C = sc.nominal_pose(cam.name, x)
            frames.append(Frame(f"{s}/{cam.name}", s, cam.name, g, R, C))
            R, C = sc.true_pose(s, cam.name, x)
            Rt.append(R)
            Ct.append(C)
            X.append(float(x))
    cams = {c.name: c.half() for c in sc.rig.cameras}
    return sc, frames, np.array(Rt), np.array(Ct), np.array(X), cams
