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

from nodes.calibration import CameraModel
from nodes.orientation.bundle import _colmap_camera, _rigid


@dataclass
class TieBlock:
    """What the final adjustment measured: ``cameras`` (half-resolution models, indexed by
    ``frame_camera``), per adjusted frame its index into the scan's frames (``frames``),
    station and camera; per observation its tie point, adjusted frame (index into
    ``frames``) and pixel (OpenCV's convention), and ``inlier``; ``X`` (P, 3) the adjusted
    tie points and ``R`` (Fb, 3, 3) bin -> camera, ``C`` (Fb, 3) the adjusted poses, metres,
    bin frame."""
    cameras: list[CameraModel]
    frames: np.ndarray          # (Fb,) int
    frame_station: np.ndarray   # (Fb,) int
    frame_camera: np.ndarray    # (Fb,) int
    obs_point: np.ndarray       # (N,) int
    obs_frame: np.ndarray       # (N,) int, 0..Fb-1
    obs_xy: np.ndarray          # (N, 2) px
    inlier: np.ndarray          # (N,) bool
    X: np.ndarray               # (P, 3) m
    R: np.ndarray               # (Fb, 3, 3)
    C: np.ndarray               # (Fb, 3) m


def _sensor_from_rig(cams: list[CameraModel], k: int) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of camera k in the frame of camera 0, from their poses on the beam."""
    R0, t0 = cams[0].R_beam, -cams[0].R_beam @ cams[0].C_beam
    Rk, tk = cams[k].R_beam, -cams[k].R_beam @ cams[k].C_beam
    R = Rk @ R0.T
    return R, tk - R @ t0


def block_reconstruction(block: TieBlock, keys: list[str]) -> pycolmap.Reconstruction:
    """The COLMAP model of ``block``; ``keys`` the scan's frames (``"<station>/<camera>"``)."""
    cams = block.cameras
    rec = pycolmap.Reconstruction()
    for k, cam in enumerate(cams):
        rec.add_camera(_colmap_camera(cam, k + 1))
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
    for k in range(1, len(cams)):
        Rs, ts = _sensor_from_rig(cams, k)
        rig.add_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, k + 1),
                       pycolmap.Rigid3d(np.column_stack([Rs, ts])))
    rec.add_rig(rig)
    fs, fc = np.asarray(block.frame_station, int), np.asarray(block.frame_camera, int)
    for s in np.unique(fs):
        i = np.flatnonzero(fs == s)[0]
        Rs, ts = _sensor_from_rig(cams, int(fc[i]))
        Rc = np.asarray(block.R[i], np.float64)
        tc = -Rc @ np.asarray(block.C[i], np.float64)
        fr = pycolmap.Frame(frame_id=int(s) + 1, rig_id=1)
        fr.rig_from_world = pycolmap.Rigid3d(np.column_stack([Rs.T @ Rc, Rs.T @ (tc - ts)]))
        for j in np.flatnonzero(fs == s):
            fr.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, int(fc[j]) + 1),
                                           int(j) + 1))
        rec.add_frame(fr)
    op, of, xy = np.asarray(block.obs_point, int), np.asarray(block.obs_frame, int), np.asarray(block.obs_xy)
    used = np.asarray(block.inlier, bool)
    p2d = np.empty(len(op), int)
    for j in range(len(fs)):
        idx = np.flatnonzero(used & (of == j))
        p2d[idx] = np.arange(len(idx))
        name = keys[int(block.frames[j])].replace("/", "_")
        im = pycolmap.Image(name=name, keypoints=xy[idx] + 0.5, camera_id=int(fc[j]) + 1, image_id=j + 1)
        im.frame_id = int(fs[j]) + 1
        rec.add_image(im)
    for s in np.unique(fs):
        rec.register_frame(int(s) + 1)
    uidx = np.flatnonzero(used)
    order = uidx[np.argsort(op[uidx], kind="stable")]
    pts, starts = np.unique(op[order], return_index=True)
    for p, a, b in zip(pts, starts, np.append(starts[1:], len(order))):
        sel = order[a:b]
        if len(np.unique(of[sel])) < 2:
            continue
        tr = pycolmap.Track()
        for o in sel:
            tr.add_element(int(of[o]) + 1, int(p2d[o]))
        rec.add_point3D(np.asarray(block.X[p], np.float64), tr)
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
