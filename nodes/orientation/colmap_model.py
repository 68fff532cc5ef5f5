"""The refined block as a COLMAP model, for photogrammetry tools (COLMAP, pycolmap, Metashape's
and RealityCapture's COLMAP import, OpenMVS, nerfstudio): ``cameras``, ``images`` (named
``<station>_<camera>``, with their tie-point observations), ``points3D``, ``rigs`` and
``frames`` (one per station), in the bin frame (metres), binary and text.

Conventions: COLMAP's (``cam_from_world``, pixel centres at +0.5, ``FULL_OPENCV`` cameras
of the half-resolution images the adjustment measured on); the rig's reference sensor is
the calibration's first camera, the others held at their calibrated place on the beam.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from nodes.lib.calibration import CameraModel
from nodes.orientation.bundle import rig_reconstruction, sensor_from_rig


@dataclass
class TieBlock:
    """What the final adjustment measured: ``cameras`` (half-resolution models, indexed by
    ``frame_camera``), per adjusted frame its index into the scan's frames (``frames``),
    station and camera; per observation its tie point, adjusted frame (index into
    ``frames``) and pixel (OpenCV's convention), and ``inlier``; ``X`` (P, 3) the adjusted
    tie points and ``R`` (Fb, 3, 3) bin -> camera, ``C`` (Fb, 3) the adjusted poses, metres,
    bin frame."""

    cameras: list[CameraModel]
    frames: np.ndarray  # (Fb,) int
    frame_station: np.ndarray  # (Fb,) int
    frame_camera: np.ndarray  # (Fb,) int
    obs_point: np.ndarray  # (N,) int
    obs_frame: np.ndarray  # (N,) int, 0..Fb-1
    obs_xy: np.ndarray  # (N, 2) px
    inlier: np.ndarray  # (N,) bool
    X: np.ndarray  # (P, 3) m
    R: np.ndarray  # (Fb, 3, 3)
    C: np.ndarray  # (Fb, 3) m


def block_reconstruction(block: TieBlock, keys: list[str]) -> pycolmap.Reconstruction:
    """The COLMAP model of ``block``; ``keys`` the scan's frames (``"<station>/<camera>"``)."""
    fs, fc = np.asarray(block.frame_station, int), np.asarray(block.frame_camera, int)
    rig_R, rig_t = {}, {}
    for s in np.unique(fs):
        # the rig pose of a station from its first image: (sensor_from_rig)^-1 o cam_from_world
        i = np.flatnonzero(fs == s)[0]
        Rs, ts = sensor_from_rig(block.cameras, int(fc[i]))
        Rc = np.asarray(block.R[i], np.float64)
        tc = -Rc @ np.asarray(block.C[i], np.float64)
        rig_R[s], rig_t[s] = Rs.T @ Rc, Rs.T @ (tc - ts)
    names = [keys[int(g)].replace("/", "_") for g in block.frames]
    rec, _ = rig_reconstruction(
        block.cameras,
        fs,
        fc,
        rig_R,
        rig_t,
        names,
        np.asarray(block.obs_xy),
        np.asarray(block.obs_point, int),
        np.asarray(block.obs_frame, int),
        np.asarray(block.inlier, bool),
        np.asarray(block.X, np.float64),
    )
    return rec


def write_colmap(rec: pycolmap.Reconstruction, folder: str | os.PathLike) -> Path:
    """Write ``rec`` to ``folder/sparse`` (binary) and ``folder/text``, each written beside
    and renamed when complete; returns ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, write in (("sparse", rec.write_binary), ("text", rec.write_text)):
        tmp = folder / f".{name}.part"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        write(str(tmp))
        shutil.rmtree(folder / name, ignore_errors=True)
        os.replace(tmp, folder / name)
    return folder
