import sys
from pathlib import Path

import pytest

# the helpers module, not "conftest": test directories of other packages have their own
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    return d


@pytest.fixture(autouse=True)
def _no_leftover_processes():
    yield
    from rt_helpers import kill_started

    kill_started()
