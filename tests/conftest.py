"""Project-wide pytest set-up: ``@pytest.mark.slow`` tests run only with ``--runslow``; the
whole-chain tests (``tests/e2e``, ``tests/hosts``) run after the others; the simulation's
cache (``$REGOLAB_SIM_CACHE``: terrains, lunar sites) is one folder for the session."""

import os
import shutil
import tempfile
from pathlib import Path

import pytest

# Whole-chain runs start a dozen processes that, on a fresh clone's cold cache, would each
# JIT-compile the same numba kernels at once (two stereo replicas the same matcher) while
# the run's timeouts count; the unit tests before them compile each kernel once, into the
# cache (cache=True) the chain's processes then load.
CHAIN_TESTS = ("e2e", "hosts")
TESTS = Path(__file__).resolve().parent


def pytest_addoption(parser):
    parser.addoption(
        "--runslow",
        action="store_true",
        default=False,
        help="also run tests marked @pytest.mark.slow",
    )


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: slow test, skipped unless --runslow is given")
    # a dozen chain runs of the same small scene: each would make the same terrain and the
    # same lunar site again (seconds each, before the scan can start)
    if "REGOLAB_SIM_CACHE" not in os.environ:
        config._regolab_sim_cache = tempfile.mkdtemp(prefix="regolab-sim-cache-")
        os.environ["REGOLAB_SIM_CACHE"] = config._regolab_sim_cache


def pytest_unconfigure(config):
    cache = getattr(config, "_regolab_sim_cache", None)
    if cache:
        shutil.rmtree(cache, ignore_errors=True)
        del os.environ["REGOLAB_SIM_CACHE"]


def _runs_the_chain(item) -> bool:
    try:
        rel = Path(str(item.path)).resolve().relative_to(TESTS)
    except ValueError:
        return False
    return rel.parts[0] in CHAIN_TESTS


def pytest_collection_modifyitems(config, items):
    items.sort(key=_runs_the_chain)  # stable: each group keeps its own order
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
