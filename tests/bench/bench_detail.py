"""Benchmark of texture to touchdown (issue #17): the last 100 m of a descent over the Kepler
test set with and without procedural detail below the 0.3 m cell.

    .venv/bin/python tests/bench/bench_detail.py [--site-m 300] [--detail-m 120] [--size 512]

Prints the cost (scene build, frame render) with detail against the scene without it in the
same run, the ratio, and the fine structure each frame shows (mean absolute difference of
neighbouring pixels, a measure of the texture; the 0.3 m bilinear grid gives little below
~50 m); writes out/bench/texture_to_touchdown.jpg (top: without, bottom: with detail).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from nodes.lander_camera.camera import PinholeCamera, look_at  # noqa: E402
from nodes.lander_camera.descent import strip  # noqa: E402
from nodes.lander_camera.render import Renderer  # noqa: E402
from nodes.lander_camera.scene import load_scene  # noqa: E402
from nodes.lander_camera.testset import make_tileset  # noqa: E402

OUT = ROOT / "out" / "bench"
SUN = (120.0, 20.0)
ALTITUDES = (100.0, 40.0, 15.0, 5.0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--site-m", type=float, default=300.0)
    ap.add_argument("--detail-m", type=float, default=120.0)
    ap.add_argument("--size", type=int, default=512)
    a = ap.parse_args()
    d = OUT / f"detail_tiles_{int(a.site_m)}"
    idx = d / "index.json"
    if not idx.is_file():
        make_tileset(d, "kepler", site_size_m=a.site_m, base10_size_m=3000.0)
    load_scene(idx, *SUN)  # compiled and read once: both timings warm
    t = time.perf_counter()
    plain = load_scene(idx, *SUN)
    t_plain = time.perf_counter() - t
    t = time.perf_counter()
    fine = load_scene(idx, *SUN, detail={"size_m": a.detail_m, "factor": 4, "seed": 0})
    t_fine = time.perf_counter() - t
    cam = PinholeCamera.from_fov(a.size, a.size, 50.0)
    r0, r1 = Renderer(plain, cam), Renderer(fine, cam)
    g = np.array([plain.site["x"], plain.site["y"], 0.0])
    g[2] = float(plain.height(g[0], g[1]))
    rows: list[list[np.ndarray]] = [[], []]
    print(
        f"scene build: {t_plain:.1f} s without detail, {t_fine:.1f} s with a {a.detail_m:g} m "
        f"square at 0.075 m ({fine.layers[0].height.shape}): x{t_fine / t_plain:.2f}"
    )
    print(
        f"{'altitude m':>10} {'render s (off)':>15} {'render s (on)':>14} {'ratio':>6} "
        f"{'texture off':>12} {'texture on':>11}"
    )
    r0.render(look_at(g + [0, -1, 100], g), g + [0, -1, 100])  # compiled, caches warm
    for alt in ALTITUDES:
        C = g + [0.3 * alt, -0.5 * alt, alt]
        R = look_at(C, g)
        ts, imgs, tex = [], [], []
        for r in (r0, r1):
            best = 1e9
            for _ in range(3):
                t = time.perf_counter()
                f = r.render(R, C, 1.0)
                best = min(best, time.perf_counter() - t)
            ts.append(best)
            imgs.append(f.image)
            rad = f.radiance
            tex.append(
                float(np.mean(np.abs(np.diff(rad, axis=1)))) / max(float(np.mean(rad)), 1e-9)
            )
        rows[0].append(imgs[0])
        rows[1].append(imgs[1])
        print(
            f"{alt:10.0f} {ts[0]:15.3f} {ts[1]:14.3f} {ts[1] / ts[0]:6.2f} "
            f"{tex[0]:12.4f} {tex[1]:11.4f}"
        )
    labels = [[f"{x:g} m, 0.3 m grid" for x in ALTITUDES], [f"{x:g} m, detail" for x in ALTITUDES]]
    img = strip(rows, labels, tile=256)
    OUT.mkdir(parents=True, exist_ok=True)
    out = OUT / "texture_to_touchdown.jpg"
    cv2.imwrite(str(out), img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
