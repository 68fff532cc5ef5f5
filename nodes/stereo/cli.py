"""``regolab match LEFT RIGHT --disparities N [--min-disparity M] -o OUT.pfm``

Matches one rectified pair with the stereo node's matcher and writes the left disparity as
PFM (Middlebury's format, invalid pixels as infinity), to be scored with the benchmarks' own
tools. Colour images are converted to grey.
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np


def main(argv=None) -> int:
    from nodes.stereo.pfm import write_pfm
    from nodes.stereo.sgm import MatchParams, match

    d = MatchParams()
    ap = argparse.ArgumentParser(prog="regolab match", description=__doc__.split("\n\n")[1])
    ap.add_argument("left")
    ap.add_argument("right")
    ap.add_argument("--disparities", "-n", type=int, required=True, help="number of disparities")
    ap.add_argument("--min-disparity", "-m", type=int, default=0)
    ap.add_argument("-o", "--output", required=True, help="output .pfm")
    ap.add_argument("--P1", type=int, default=d.P1)
    ap.add_argument("--P2", type=int, default=d.P2)
    ap.add_argument("--census-threshold", type=int, default=d.census_threshold)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    imgs = []
    for path in (a.left, a.right):
        im = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if im is None:
            print(f"regolab match: cannot read image {path}", file=sys.stderr)
            return 2
        imgs.append(im)
    if imgs[0].shape != imgs[1].shape:
        print(
            f"regolab match: images differ in size: {imgs[0].shape} and {imgs[1].shape}",
            file=sys.stderr,
        )
        return 2
    p = MatchParams(P1=a.P1, P2=a.P2, census_threshold=a.census_threshold, threads=a.threads)
    t = time.perf_counter()
    try:
        disp = match(imgs[0], imgs[1], a.disparities, a.min_disparity, p)
    except ValueError as e:
        print(f"regolab match: {e}", file=sys.stderr)
        return 2
    write_pfm(a.output, disp)
    print(
        f"{a.output}: {disp.shape[1]}x{disp.shape[0]}, "
        f"{100 * np.isfinite(disp).mean():.1f} % valid, {time.perf_counter() - t:.2f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
