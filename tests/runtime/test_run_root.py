"""The folder of the run directories: this user's alone, or refused with a clear error."""

import os
import stat
import subprocess
import tempfile

import pytest
from rt_helpers import PY, env

from nodes.runtime import registry
from nodes.runtime.registry import RunRootError

NOBODY = 65534

as_root = pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")


@pytest.fixture
def no_run_dir(monkeypatch):
    monkeypatch.delenv("REGOLAB_RUN_DIR", raising=False)


@as_root
def test_xdg_runtime_dir_root_is_private_and_a_foreign_one_is_refused(
    tmp_path, monkeypatch, no_run_dir
):
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    root = xdg / "regolab"
    run = registry.resolve_run_dir()  # the default run directory, under the new root
    assert run == root / "default" and run.is_dir()
    st = root.stat()
    assert stat.S_IMODE(st.st_mode) == 0o700 and st.st_uid == os.geteuid()

    os.chmod(root, 0o757)  # others can write it
    with pytest.raises(RunRootError) as e:
        registry.resolve_run_dir()
    msg = str(e.value)
    assert str(root) in msg and "drwxr-xrwx" in msg and "0757" in msg
    assert "group or others can write it" in msg and f"chmod 700 {root}" in msg

    os.chown(root, NOBODY, NOBODY)  # and another user owns it
    with pytest.raises(RunRootError) as e:
        registry.live_runs()
    msg = str(e.value)
    assert f"owner uid {NOBODY}" in msg and "another user owns it" in msg
    assert f"rm -rf {root}" in msg and "XDG_RUNTIME_DIR" in msg

    # a real process refuses it too, before it registers anything
    e2 = env()
    e2["XDG_RUNTIME_DIR"] = str(xdg)
    p = subprocess.run(
        [PY, "-m", "nodes.runtime.cli", "nodes"], env=e2, capture_output=True, text=True
    )
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith(f"regolab: refusing the run folder {root} (owner uid {NOBODY}")
    assert sorted(x.name for x in root.iterdir()) == ["default"]

    # and so does a node started by hand, without a launcher's run directory
    e2.pop("REGOLAB_RUN_DIR", None)
    p = subprocess.run([PY, "-m", "rl_listener"], env=e2, capture_output=True, text=True)
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith(f"listener: refusing the run folder {root}"), p.stderr
    assert "Traceback" not in p.stderr, p.stderr


@as_root
def test_tmp_root_made_0700_and_one_made_by_another_user_is_refused(
    tmp_path, monkeypatch, no_run_dir
):
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # as TMPDIR would
    root = tmp_path / f"regolab-{os.getuid()}"
    assert registry.root_dir() == root
    assert stat.S_IMODE(root.stat().st_mode) == 0o700

    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(other))
    squatted = other / f"regolab-{os.getuid()}"
    squatted.mkdir(mode=0o755)  # made first by another user, readable by all, not writable
    os.chown(squatted, NOBODY, NOBODY)
    with pytest.raises(RunRootError, match=f"refusing the run folder {squatted} .*uid {NOBODY}"):
        registry.root_dir()

    squatted.rmdir()
    squatted.symlink_to(root)  # a link to a folder of ours is not ours to trust either
    with pytest.raises(RunRootError, match="it is not a directory"):
        registry.root_dir()
