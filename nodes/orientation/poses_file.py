"""``poses/preview.json`` and ``poses/refined.json`` (format in nodes/README.md).

``{"<station>/<camera>": {"R": 3x3, "C": [x, y, z], ...}}``; besides R and C each entry
carries ``oriented``, ``reprojection_rms_px`` and ``n_points`` (readers may ignore them).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from nodes.runtime.atomic import write_text


def write_poses(path: str | os.PathLike, poses: dict) -> Path:
    """Write ``{key: {"R", "C", ...}}`` atomically (temporary name, then rename)."""
    doc = {}
    for key, p in poses.items():
        e = {"R": np.asarray(p["R"], float).tolist(), "C": np.asarray(p["C"], float).tolist()}
        for k, v in p.items():
            if k in ("R", "C"):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                v = None  # JSON has no inf/nan
            e[k] = v
        doc[key] = e
    return write_text(path, json.dumps(doc, indent=1))


def read_poses(path: str | os.PathLike) -> dict:
    """``{key: (R (3, 3), C (3,))}`` from a poses file; ValueError naming the file if malformed."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        return {
            k: (np.asarray(v["R"], float).reshape(3, 3), np.asarray(v["C"], float).reshape(3))
            for k, v in doc.items()
        }
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a readable poses file ({e})") from None
