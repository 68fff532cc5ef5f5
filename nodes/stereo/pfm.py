"""PFM (portable float map) images, the format of the Middlebury benchmark's disparities.

Header ``Pf`` (grey), ``width height``, the scale (negative: little-endian), then float32
rows bottom to top. Middlebury marks unknown disparities as infinity.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nodes.runtime.atomic import write_bytes


def write_pfm(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write a (H, W) float image (NaN written as +inf) atomically."""
    a = np.asarray(image, np.float32)
    if a.ndim != 2:
        raise ValueError(f"write_pfm: a grey PFM needs a 2-D image, got shape {a.shape}")
    a = np.where(np.isnan(a), np.float32(np.inf), a)
    header = f"Pf\n{a.shape[1]} {a.shape[0]}\n-1.0\n".encode("ascii")
    return write_bytes(path, header + np.ascontiguousarray(a[::-1]).astype("<f4").tobytes())


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a grey PFM as (H, W) float32 (infinity kept)."""
    path = Path(path)
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file (header {kind!r})")
        dims = f.readline().split()
        scale = float(f.readline())
        w, h = int(dims[0]), int(dims[1])
        ch = 3 if kind == b"PF" else 1
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4")
    if data.size != w * h * ch:
        raise ValueError(f"{path}: {data.size} values for a {w}x{h}x{ch} PFM")
    img = data.reshape(h, w, ch)[::-1].astype(np.float32)
    return img[:, :, 0] if ch == 1 else img
