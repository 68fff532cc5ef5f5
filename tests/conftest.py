"""Project-wide pytest set-up: ``@pytest.mark.slow`` tests run only with ``--runslow``; the
whole-chain tests (``tests/e2e``, ``tests/hosts``) run after the others."""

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
