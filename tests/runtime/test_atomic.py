"""Files written under a temporary name: the old file or the whole new one, nothing else."""

import errno
import os
import subprocess

import cv2
import numpy as np
import pytest

from nodes.runtime.atomic import folder_made_once, replaced_when_complete, write_text


def test_while_written_a_reader_sees_the_old_file_and_no_part_of_its_kind(tmp_path):
    path = tmp_path / "plan.json"
    write_text(path, '{"v": 1}')
    with replaced_when_complete(path) as tmp:
        tmp.write_text('{"v": 2')  # half written
        assert [p.name for p in tmp_path.glob("*.json")] == ["plan.json"]
        assert path.read_text() == '{"v": 1}'
    assert path.read_text() == '{"v": 2' and sorted(os.listdir(tmp_path)) == ["plan.json"]


def test_a_failing_write_keeps_the_old_file_and_leaves_nothing(tmp_path):
    path = tmp_path / "sub" / "report.json"
    write_text(path, "old")
    with pytest.raises(RuntimeError, match="killed"), replaced_when_complete(path) as tmp:
        tmp.write_text("new, half")
        raise RuntimeError("killed")
    assert path.read_text() == "old" and os.listdir(path.parent) == ["report.json"]


def test_writers_that_choose_the_format_by_the_suffix_get_it(tmp_path):
    path = tmp_path / "hillshade.png"
    with replaced_when_complete(path, keep_suffix=True) as tmp:
        assert tmp.suffix == ".png" and tmp.name.startswith(".")
        assert cv2.imwrite(str(tmp), np.full((4, 5), 7, np.uint8))
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape == (4, 5)
    assert os.listdir(tmp_path) == ["hillshade.png"]


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_on_a_full_disk_the_error_is_no_space_and_the_old_file_stays(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)])
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        path = disk / "index.json"
        write_text(path, "small")
        with pytest.raises(OSError) as e:
            write_text(path, "x" * 1_000_000)
        assert e.value.errno == errno.ENOSPC
        assert path.read_text() == "small" and os.listdir(disk) == ["index.json"]
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_cache_folder_is_made_once_and_a_failed_make_leaves_nothing(tmp_path):
    made = []

    def make(d):
        made.append(d)
        (d / "height.npy").write_bytes(b"h")

    entry = tmp_path / "cache" / "terrain_m3"
    assert folder_made_once(entry, make) == entry and folder_made_once(entry, make) == entry
    assert len(made) == 1 and made[0] != entry and os.listdir(entry) == ["height.npy"]

    def killed(d):
        (d / "half.npy").write_bytes(b"h")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        folder_made_once(tmp_path / "cache" / "site_1", killed)
    assert sorted(os.listdir(tmp_path / "cache")) == ["terrain_m3"]
