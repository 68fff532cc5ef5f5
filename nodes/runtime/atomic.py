"""Files written under a temporary name and renamed when complete.

A reader sees the old file or the whole new one, never half of one; a write that fails (a
full disk, a killed writer's exception) leaves nothing behind. Every file regolab writes for
another process or for the user goes through ``replaced_when_complete``."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path


def part_path(path: str | os.PathLike, keep_suffix: bool = False) -> Path:
    """The temporary name of ``path`` while it is written: ``.NAME.part-PID-TID`` beside it
    (the rename stays on one file system: atomic), hidden, unique per process and thread (two
    writers of one file do not share a part), and not matched by a reader's ``*.json`` or
    ``*.npz``. ``keep_suffix``: ``.STEM.part-PID-TID.SUFFIX``, for the writers that choose the
    format by the suffix (OpenCV, matplotlib, open3d, numpy's ``savez``)."""
    path = Path(path)
    tag = f"part-{os.getpid()}-{threading.get_native_id()}"
    if keep_suffix:
        return path.with_name(f".{path.stem}.{tag}{path.suffix}")
    return path.with_name(f".{path.name}.{tag}")


@contextlib.contextmanager
def replaced_when_complete(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """The temporary path (``part_path``) to write ``path`` through, its folder made: renamed
    over ``path`` when the block ends, removed when the block (or the rename) raises, the
    error passed on."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``text`` into ``path`` (UTF-8) through ``replaced_when_complete``."""
    with replaced_when_complete(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` into ``path`` through ``replaced_when_complete``."""
    with replaced_when_complete(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)
