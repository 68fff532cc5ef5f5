"""Reading the JSON files regolab's packages share (calibration, plan, tile index)."""

from __future__ import annotations

import json
import os
from pathlib import Path


def read_document(
    path: str | os.PathLike,
    what: str,
    error: type[Exception],
    fmt: str | None = None,
    version: int | None = None,
) -> dict:
    """The JSON object in ``path``; ``error`` (naming the file) if it is missing, unreadable,
    not an object, or not of format ``fmt`` and ``version`` when those are given.

    what: how the file is called in messages ("calibration file", "tile index")."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: not a readable JSON {what} ({e})") from None
    if not isinstance(doc, dict):
        raise error(f"{path}: a {what} must hold a JSON object")
    if fmt is not None and doc.get("format") != fmt:
        raise error(f"{path}: not a {fmt} document (format key missing)")
    if version is not None and doc.get("version") != version:
        raise error(f"{path}: unsupported {what} version {doc.get('version')!r}")
    return doc
