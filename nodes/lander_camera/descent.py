"""Render a descent to files: 16-bit PNG frames, float32 range TIFFs, poses as JSON and CSV.

Layout of ``out_dir`` (``${out}/descent/`` in a run): ``00000.png`` ... (the frames, which the
report node picks up), ``range/00000.tiff`` ..., ``poses.json`` (camera, sun, frame
conventions and one record per frame) and ``poses.csv`` (t, centre, quaternion w x y z, the
pose frame), the poses in the site's tangent frame or the Moon's body-fixed one (``frames``);
with truth layers asked for, ``truth/00000.npz`` ... (``truth.LAYERS``, one array each).
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np

from nodes.runtime.atomic import replaced_when_complete, write_text

from .frames import MOON_BODY_FIXED, SITE_ENU, FrameError, SiteFrame, check_frame
from .render import Frame, Renderer
from .trajectory import Pose

FRAME_TEXT = {
    SITE_ENU: "site_enu: x east, y north of the tile CRS, z up above the site's tangent plane (m)",
    MOON_BODY_FIXED: "moon_body_fixed: IAU_2015 Moon body-fixed Cartesian (m from the centre, "
    "X to lat 0 lon 0, Z to the north pole)",
}


def _atomic_imwrite(path: Path, img: np.ndarray) -> None:
    with replaced_when_complete(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"could not write {path}")


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation matrix R (scene -> camera)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(w), float(x), float(y), float(z)


def write_frame(
    out: Path,
    k: int,
    f: Frame,
    write_range: bool = True,
    frame: str = SITE_ENU,
    site_frame: SiteFrame | None = None,
    layers: dict | None = None,
) -> dict:
    _atomic_imwrite(out / f"{k:05d}.png", f.image)
    if frame != SITE_ENU and site_frame is None:
        raise ValueError(f"poses in {frame} need the site's frame")
    R, C = (
        (f.R, f.C)
        if site_frame is None or frame == SITE_ENU
        else site_frame.pose_to(frame, f.R, f.C)
    )
    rec = {
        "frame": k,
        "t": f.t,
        "image": f"{k:05d}.png",
        "R": R.tolist(),
        "C": C.tolist(),
        "altitude_m": f.altitude_m,
        "full_scale_if": f.full_scale,
        "render_s": f.render_s,
    }
    if write_range:
        _atomic_imwrite(out / "range" / f"{k:05d}.tiff", f.range)
        rec["range"] = f"range/{k:05d}.tiff"
    if layers:
        with replaced_when_complete(out / "truth" / f"{k:05d}.npz", keep_suffix=True) as tmp:
            np.savez_compressed(tmp, **layers)
        rec["truth"] = f"truth/{k:05d}.npz"
    return rec


def write_poses(out: Path, records: list[dict], meta: dict) -> None:
    write_text(out / "poses.json", json.dumps({**meta, "frames": records}, indent=1))
    with replaced_when_complete(out / "poses.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "frame",
                "t",
                "x",
                "y",
                "z",
                "qw",
                "qx",
                "qy",
                "qz",
                "altitude_m",
                "image",
                "pose_frame",
            ]
        )
        for r in records:
            w.writerow(
                [
                    r["frame"],
                    f"{r['t']:.6f}",
                    *(f"{c:.4f}" for c in r["C"]),
                    *(f"{q:.9f}" for q in quaternion(np.array(r["R"]))),
                    f"{r['altitude_m']:.3f}",
                    r["image"],
                    meta.get("pose_frame", SITE_ENU),
                ]
            )


def render_descent(
    renderer: Renderer,
    poses: Iterable[Pose],
    out_dir: str | os.PathLike,
    progress: Callable[[int, int, Frame], None] | None = None,
    write_range: bool = True,
    stop: Callable[[], bool] | None = None,
    frame: str = SITE_ENU,
    layers: tuple = (),
    stones=None,
    landing_sites=None,
) -> list[dict]:
    """Render ``poses`` (scene frame) into ``out_dir`` (NNNNN.png, range/NNNNN.tiff,
    poses.json, poses.csv), the poses written in ``frame`` ("site_enu" or
    "moon_body_fixed"); poses.json also holds the transform between the two
    (``site_frame``) when the tile set places the site on the Moon.

    The pose files are rewritten after every frame, so an interrupted run leaves a
    consistent prefix. ``progress(k, n, frame)`` is called after each frame; ``stop()``
    returning true ends the run early. ``layers``: names of ``truth.LAYERS`` written per
    frame to truth/NNNNN.npz (vectors in ``frame``; ``stones``, ``landing_sites`` as
    ``truth.truth_layers``).
    Returns the per-frame records.
    """
    check_frame(frame)
    from .truth import LAYERS, truth_layers

    bad = [x for x in layers if x not in LAYERS]
    if bad:
        raise ValueError(f"unknown truth layers {bad} (known: {', '.join(LAYERS)})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if write_range:
        (out / "range").mkdir(parents=True, exist_ok=True)
    if layers:
        (out / "truth").mkdir(parents=True, exist_ok=True)
    poses = list(poses)
    cam = renderer.camera
    s = renderer.scene
    try:
        sf = s.site_frame
    except FrameError:
        if frame != SITE_ENU:
            raise
        sf = None
    meta = {
        "format": "regolab-descent",
        "version": 1,
        "pose_frame": frame,
        "frame": FRAME_TEXT[frame],
        "pose": "R rotates frame vectors into the camera (x right, y down, z forward); C centre",
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "K": cam.K.tolist(),
            "dist": cam.dist.tolist(),
        },
        "sun": {"azimuth_deg": s.sun_az_deg, "elevation_deg": s.sun_el_deg},
        "crs": s.crs,
        "site": s.site,
        "range": "float32 TIFF, metres along each pixel's ray, NaN = sky",
        "image": "16-bit PNG, 65535 = full_scale_if (I/F)",
    }
    if sf is not None:
        meta["site_frame"] = sf.describe()
    records = []
    for k, p in enumerate(poses):
        if stop is not None and stop():
            break
        f = renderer.render(p.R, p.C, p.t)
        tl = (
            truth_layers(
                renderer,
                f,
                layers,
                sf if frame != SITE_ENU else None,
                stones=stones,
                landing_sites=landing_sites,
            )
            if layers
            else None
        )
        records.append(write_frame(out, k, f, write_range, frame, sf, tl))
        write_poses(out, records, meta)
        if progress is not None:
            progress(k, len(poses), f)
    return records


def to_8bit(img: np.ndarray) -> np.ndarray:
    """A 16-bit frame scaled for viewing (0.5 and 99.5 percentiles)."""
    a = img.astype(np.float32)
    lo, hi = np.percentile(a, [0.5, 99.5])
    return np.clip((a - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)


def strip(rows: list[list[np.ndarray]], labels: list[list[str]], tile: int = 256) -> np.ndarray:
    """Rows of frames side by side (uint8 gray, each resized to ``tile``), labelled."""
    out_rows = []
    for imgs, labs in zip(rows, labels, strict=True):
        cells = []
        for img, lab in zip(imgs, labs, strict=True):
            c = cv2.resize(to_8bit(img), (tile, tile), interpolation=cv2.INTER_AREA)
            c = cv2.cvtColor(c, cv2.COLOR_GRAY2BGR)
            cv2.putText(
                c, lab, (6, tile - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA
            )
            cells.append(c)
        out_rows.append(np.concatenate(cells, axis=1))
    return np.concatenate(out_rows, axis=0)
