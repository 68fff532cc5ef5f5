"""The recorder's options that the launch file gives: the folders a player copies
(``copy``) and the module of the view channels (``views``)."""

import logging

import pytest

from nodes.runtime.record import copy_folders, load_views

log = logging.getLogger("test")


def test_the_player_copies_the_named_folders_that_the_acquisition_has(tmp_path):
    src, out = tmp_path / "acq", tmp_path / "re"
    (src / "setup").mkdir(parents=True)
    (src / "setup" / "plan.json").write_text("{}")
    (src / "other").mkdir()
    (src / "other" / "x").write_text("x")
    out.mkdir()
    assert copy_folders(src, out, ["setup", "truth"]) == ["setup"]
    assert (out / "setup" / "plan.json").read_text() == "{}"
    assert not (out / "other").exists() and not (out / "truth").exists()
    assert not list(out.glob(".*.part"))


def test_a_player_with_none_of_the_folders_names_them(tmp_path):
    (tmp_path / "acq").mkdir()
    with pytest.raises(FileNotFoundError, match="setup, truth"):
        copy_folders(tmp_path / "acq", tmp_path / "re", ["setup", "truth"])


def test_views_that_cannot_be_loaded_are_named():
    with pytest.raises(ValueError, match="no_such_views_module"):
        load_views("no_such_views_module", {}, log)
    with pytest.raises(ValueError, match="calibrashun"):
        load_views("nodes.viewer.views", {"calibrashun": "x"}, log)
    views = load_views("nodes.viewer.views", {"calibration": ""}, log)
    encoding, schema = views.schema_data("axis_state", "json")
    assert encoding == "jsonschema" and b'"axis_state"' in schema
