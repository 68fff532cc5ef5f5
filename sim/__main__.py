"""``python -m sim OUT_DIR [--model 3] [--seed 1] [--scale small] [--frames]``

Writes a simulated scan's setup (``setup/calibration.json``, ``setup/plan.json``) and
truth (``truth/...``, see ``sim.scenario``) under OUT_DIR; with ``--frames`` also every
station's raw frames as ``frames/<station>_<camera>.png`` (Bayer RGGB, full resolution,
8-bit) and ``frames/index.json`` (frame id, file, exposure_us, gain, x_axis per frame).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim", description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--model", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scale", default="small", choices=["small", "medium", "full"])
    ap.add_argument("--frames", action="store_true", help="also render every frame")
    a = ap.parse_args(argv)
    from nodes.runtime.atomic import replaced_when_complete, write_text
    from sim.scenario import Scenario

    sc = Scenario(model=a.model, seed=a.seed, scale=a.scale)
    out = Path(a.out_dir)
    sc.write_setup(out)
    sc.write_truth(out)
    print(
        f"{out}/setup, {out}/truth: model {a.model}, seed {a.seed}, {a.scale}, "
        f"{len(sc.plan.stations)} stations x {len(sc.rig.cameras)} cameras",
        flush=True,
    )
    if a.frames:
        import cv2

        d = out / "frames"
        d.mkdir(parents=True, exist_ok=True)
        index = []
        for k, x in enumerate(sc.plan.stations):
            for cam in sc.rig.cameras:
                f = sc.render(cam.name, k, x)
                name = f"{k}_{cam.name}.png"
                with replaced_when_complete(d / name, keep_suffix=True) as tmp:
                    if not cv2.imwrite(str(tmp), f["bayer"]):
                        raise OSError(f"could not write {d / name}")
                index.append(
                    {
                        "frame_id": f"{k}/{cam.name}",
                        "station": k,
                        "camera": cam.name,
                        "file": name,
                        "exposure_us": f["exposure_us"],
                        "gain": f["gain"],
                        "x_axis": x,
                    }
                )
        write_text(d / "index.json", json.dumps({"pattern": "RGGB", "frames": index}, indent=1))
        print(f"{d}: {len(index)} frames", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
