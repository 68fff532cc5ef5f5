"""Project-wide pytest set-up: ``@pytest.mark.slow`` tests run only with ``--runslow``; the
whole-chain tests (``tests/e2e``, ``tests/hosts``) run after the tests that compile their
kernels, or on two workers beside them (``_turn``); the simulation's cache
(``$REGOLAB_SIM_CACHE``: terrains, lunar sites) is one folder for the session.

``make test`` runs two pytest-xdist workers (``-n 2 --dist loadgroup
--no-loadscope-reorder``; ``TEST_WORKERS=0`` one process): the whole-chain tests and the
motion tests are one group, run in this order by one worker, so that a master under test
never shares the cores with a chain's dozen processes; each folder of the tests that compile
the chain's kernels is a group too (``COMPILE_FIRST``); every other test goes to whichever
worker is free, but tests that share something of the machine are a group of their own
(``xdist_group``, in their module); each worker has its own folder of run directories
(``$XDG_RUNTIME_DIR``), so a command that finds "the newest live run" finds its own
worker's."""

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
# A motion test's master runs at the default priority against drives at nice -10
# (tests/motion/mo_helpers.py), while a chain run's drives and master run at nice -10 too:
# beside a chain run the master under test was late and a scan test failed, so these run
# on the chain's worker, before the chain.
BESIDE_CHAIN = ("motion",)
# the unit tests of the packages whose numba kernels the chain's processes load, in the order
# a run first calls them (the testbed's cameras, the matcher, fusion, the bundle, the lander
# camera); each folder is one worker's (two workers running one folder's tests would each
# compile the same kernels, both before the cache has them)
COMPILE_FIRST = ("sim", "stereo", "fusion", "orientation", "lander_camera")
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
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker:
        config._regolab_runtime_dir = tempfile.mkdtemp(prefix=f"regolab-{worker}-")
        os.environ["XDG_RUNTIME_DIR"] = config._regolab_runtime_dir


def pytest_unconfigure(config):
    cache = getattr(config, "_regolab_sim_cache", None)
    if cache:
        shutil.rmtree(cache, ignore_errors=True)
        del os.environ["REGOLAB_SIM_CACHE"]
    runtime = getattr(config, "_regolab_runtime_dir", None)
    if runtime:
        shutil.rmtree(runtime, ignore_errors=True)


def _folder(item) -> str:
    try:
        return Path(str(item.path)).resolve().relative_to(TESTS).parts[0]
    except ValueError:
        return ""


def _turn(item) -> tuple[int, int]:
    """In one process: (0, k) compiles the chain's kernels, (1, 0) the motion tests, (1, 1)
    the chain, (2, 0) the rest. On workers the chain's group comes first: the first worker
    takes it (its motion tests need no kernel), the other one compiles the kernels meanwhile
    and then runs the rest, so neither waits long for the other at the end."""
    folder = _folder(item)
    first = -1 if os.environ.get("PYTEST_XDIST_WORKER") else 1
    if folder in COMPILE_FIRST:
        return 0, COMPILE_FIRST.index(folder)
    if folder in BESIDE_CHAIN:
        return first, 0
    return (first, 1) if folder in CHAIN_TESTS else (2, 0)


def pytest_collection_modifyitems(config, items):
    items.sort(key=_turn)  # stable: each folder keeps its own order
    for item in items:
        folder = _folder(item)
        if folder in CHAIN_TESTS or folder in BESIDE_CHAIN:
            # a dozen processes each, and runs that share one out folder between modules
            item.add_marker(pytest.mark.xdist_group("chain"))
        elif folder in COMPILE_FIRST:
            item.add_marker(pytest.mark.xdist_group(f"compile-{folder}"))
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
