"""Depth maps and pass announcements on disk: what a respawned fusion node catches up from.

A lossless publisher does not wait for a subscriber that is dead, so the depth maps sent while
fusion is down would be lost. The matcher replicas therefore write each depth map, before
publishing it, as ``<out>/depth/<pass_id>/<pair_id>.npz`` (compressed; the ``depth_map``
arrays plus its scalar fields as JSON in ``fields``), and the pair scheduler writes
``<out>/depth/<pass_id>/pass_complete.json`` (``{pass_id, n_items, what, pair_ids}``) before
announcing a pass. Pair ids hold a ``/`` (``cam0/3-4``), so a pair is a file in a camera
folder. Every file is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from nodes.lib.run_folder import RunFolder
from nodes.runtime.atomic import replaced_when_complete

PASS_FILE = "pass_complete.json"
ARRAYS = ("depth", "valid", "K", "dist", "R", "C")
# the pair's frames, when the depth map carries them (the fusion node's final refinement)
FRAME_ARRAYS = ("left", "right", "frame_K", "frame_dist", "R_left", "C_left", "R_right", "C_right")


class DepthFileError(ValueError):
    """A depth file or pass announcement that cannot be read or is malformed."""


def _checked_part(name: str, what: str) -> str:
    parts = name.split("/")
    if not name or any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        raise DepthFileError(f"{what} {name!r} cannot name a file")
    return name


def depth_path(out: str | os.PathLike, pass_id: str, pair_id: str) -> Path:
    """``<out>/depth/<pass_id>/<pair_id>.npz``."""
    return (
        RunFolder(out).depth
        / _checked_part(pass_id, "pass_id")
        / (_checked_part(pair_id, "pair_id") + ".npz")
    )


def _atomic(path: Path, write) -> Path:
    with replaced_when_complete(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    return path


def write_depth_file(out: str | os.PathLike, fields: dict, arrays: dict) -> Path:
    """Write one depth map (``depth_map`` fields incl. ``pass_id``, ``pair_id``; arrays
    ``depth`` (h, w) float32 m, ``valid`` (h, w) bool, ``K``, ``R`` 3x3, ``C`` (3,), ``dist``,
    and the pair's frames ``FRAME_ARRAYS`` when given) to its file; returns the path. Raises
    ``OSError`` (naming the file) when it cannot."""
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise DepthFileError(f"depth map {fields.get('pair_id')!r} lacks array(s) {missing}")
    path = depth_path(out, str(fields["pass_id"]), str(fields["pair_id"]))
    data = {k: np.asarray(arrays[k]) for k in ARRAYS + FRAME_ARRAYS if k in arrays}
    data["fields"] = np.array(json.dumps(dict(fields), default=float))

    def write(f):
        # np.savez_compressed's deflate level 6 is much slower than 1 on noisy float32 depth,
        # for the same size: level 1, in np.load's format
        with zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
            for name, arr in data.items():
                with z.open(name + ".npy", "w", force_zip64=True) as m:
                    np.lib.format.write_array(m, arr, allow_pickle=False)

    try:
        _atomic(path, write)
    except OSError as e:
        raise OSError(e.errno, f"could not write depth file {path}: {e.strerror or e}") from e
    return path


def read_depth_file(path: str | os.PathLike) -> tuple[dict, dict]:
    """(fields, arrays) of a depth file written by ``write_depth_file``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            fields = json.loads(str(z["fields"]))
            arrays = {k: z[k] for k in ARRAYS + FRAME_ARRAYS if k in ARRAYS or k in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        # BadZipFile (a file cut short) is none of the others: it would end the fusion node
        raise DepthFileError(f"depth file {path} is unreadable: {type(e).__name__}: {e}") from e
    if not isinstance(fields, dict) or "pair_id" not in fields:
        raise DepthFileError(f"depth file {path}: fields lack pair_id")
    return fields, arrays


def write_pass_complete(
    out: str | os.PathLike, pass_id: str, pair_ids, what: str = "depth_map"
) -> Path:
    """``<out>/depth/<pass_id>/pass_complete.json`` with the announced pair ids."""
    ids = sorted(str(p) for p in pair_ids)
    path = RunFolder(out).depth / _checked_part(pass_id, "pass_id") / PASS_FILE
    body = json.dumps(
        {"pass_id": pass_id, "n_items": len(ids), "what": what, "pair_ids": ids}, indent=1
    ).encode()
    try:
        return _atomic(path, lambda f: f.write(body))
    except OSError as e:
        raise OSError(e.errno, f"could not write {path}: {e.strerror or e}") from e


def read_pass_complete(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        int(d["n_items"]), str(d["pass_id"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DepthFileError(
            f"pass announcement {path} is unreadable: {type(e).__name__}: {e}"
        ) from e
    return d


def pass_dirs(out: str | os.PathLike) -> list[Path]:
    root = RunFolder(out).depth
    return sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []


def pair_files(pass_dir: Path) -> dict[str, Path]:
    """pair_id -> depth file of the complete (renamed) files in a pass folder."""
    return {
        str(p.relative_to(pass_dir).with_suffix("")).replace(os.sep, "/"): p
        for p in sorted(pass_dir.rglob("*.npz"))
        if not p.name.startswith(".")
    }
