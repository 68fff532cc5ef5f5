"""Files written under a temporary name and renamed when complete.

A reader sees the old file or the whole new one, never half of one; a write that raises (a
full disk, a writer stopped by a signal) leaves nothing behind. The files regolab writes for
another process or for the user go through ``replaced_when_complete``; the folders of a
cache that several processes may fill at once through ``folder_made_once``. (The MCAP
recorder's ``.part``, streamed and cut at its last whole chunk, is its own.)"""

from __future__ import annotations

import contextlib
import os
import shutil
import threading
from collections.abc import Callable, Iterator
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


def folder_made_once(path: str | os.PathLike, make: Callable[[Path], object]) -> Path:
    """The folder ``path``, made by ``make(tmp)`` in a temporary folder beside it
    (``part_path``) and renamed when complete, unless it is there already. Processes that
    race each make their own; the first rename wins and the others' are removed, so ``make``
    must give the same content every time. A ``make`` that raises leaves nothing."""
    path = Path(path)
    if path.is_dir():
        return path
    tmp = part_path(path)
    try:
        tmp.mkdir(parents=True)
        make(tmp)
        try:
            os.replace(tmp, path)
        except OSError:  # another process's is there already (a folder not empty)
            pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
