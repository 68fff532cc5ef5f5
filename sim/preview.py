"""PNG previews of the simulated testbed: ``python -m sim.preview OUT_DIR``.

Writes ``terrain_model<N>.png`` (hillshade with landing-site outlines, x to the right,
y up) for each terrain model and ``station_<k>_frames.png``, a contact sheet of one
station's frames (gray half resolution, cameras left to right in bin +y order).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def hillshade(
    height: np.ndarray,
    res: float,
    azimuth_deg: float = 315.0,
    altitude_deg: float = 35.0,
    exaggeration: float = 1.0,
) -> np.ndarray:
    """(rows, cols) uint8 hillshade of a height grid (metres, row index growing with y)."""
    gy, gx = np.gradient(height.astype(np.float64) * exaggeration, res)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    L = np.array([np.sin(az) * np.cos(alt), np.cos(az) * np.cos(alt), np.sin(alt)])
    n = np.stack([-gx, -gy, np.ones_like(gx)])
    s = np.tensordot(L, n, 1) / np.linalg.norm(n, axis=0)
    return (np.clip(s, 0, 1) * 255).astype(np.uint8)


def _write_png(img: np.ndarray, path, width: int | None) -> Path:
    import cv2

    if width and img.shape[1] > width:
        img = cv2.resize(
            img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA
        )
    path = Path(path)
    tmp = path.with_name("." + path.name + ".part.png")
    cv2.imwrite(str(tmp), img)
    tmp.replace(path)
    return path


def terrain_png(terrain, path, step: int = 3, width: int | None = None) -> Path:
    """Hillshade of ``terrain`` (every ``step``-th sample) with the site outlines, as PNG
    (shrunk to ``width`` pixels if given)."""
    import cv2

    if width:
        step = max(step, int(np.ceil(terrain.height.shape[1] / width)))
    # area-average the heights first: shading the sand grains only adds noise at this scale
    rows_c, cols_c = terrain.height.shape[0] // step, terrain.height.shape[1] // step
    h = cv2.resize(
        np.asarray(terrain.height, np.float32), (cols_c, rows_c), interpolation=cv2.INTER_AREA
    )
    res = terrain.res * step
    img = cv2.cvtColor(hillshade(h, res)[::-1].copy(), cv2.COLOR_GRAY2BGR)
    rows = img.shape[0]
    for s in terrain.landing_sites:
        o = s.outline(96)
        px = np.column_stack(
            [(o[:, 0] - terrain.x0) / res, rows - 1 - (o[:, 1] - terrain.y0) / res]
        )
        cv2.polylines(img, [np.round(px).astype(np.int32)], True, (40, 200, 40), 2)
    sx0, sy0, sx1, sy1 = terrain.section
    p0 = (int((sx0 - terrain.x0) / res), int(rows - 1 - (sy1 - terrain.y0) / res))
    p1 = (int((sx1 - terrain.x0) / res), int(rows - 1 - (sy0 - terrain.y0) / res))
    cv2.rectangle(img, p0, p1, (200, 120, 40), 2)
    return _write_png(img, path, width)


def contact_sheet(frames: list[np.ndarray], path, gap: int = 8, width: int | None = None) -> Path:
    """Frames (gray uint8, same size) side by side, as PNG."""
    h, w = frames[0].shape
    sheet = np.full((h, len(frames) * (w + gap) - gap), 255, np.uint8)
    for i, f in enumerate(frames):
        sheet[:, i * (w + gap) : i * (w + gap) + w] = f
    return _write_png(sheet, path, width)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.preview", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--scale", default="full", choices=["small", "medium", "full"])
    ap.add_argument("--models", default="1,2,3,4,5")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames-model", type=int, default=3, help="model of the contact sheet")
    ap.add_argument("--station", type=int, default=None, help="default: the middle one")
    ap.add_argument("--width", type=int, default=None, help="shrink the hillshades to this width")
    a = ap.parse_args(argv)
    from nodes.lib.debayer import bayer_to_gray_half
    from sim.scenario import Scenario

    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for m in [int(v) for v in a.models.split(",") if v]:
        sc = Scenario(model=m, seed=a.seed, scale=a.scale)
        print(terrain_png(sc.terrain, out / f"terrain_model{m}.png", width=a.width), flush=True)
        if m == a.frames_model:
            k = len(sc.plan.stations) // 2 if a.station is None else a.station
            frames = [bayer_to_gray_half(sc.render(c.name, k)["bayer"]) for c in sc.rig.cameras]
            # image x runs along bin +y, so cameras side by side read as the beam
            print(contact_sheet(frames, out / f"station_{k}_frames.png"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
