"""Shared fixtures; hardware tests are opt-in with --hardware and skip otherwise."""

import threading
import time

import pytest
from hypothesis import settings

# compiled kernels load on first call; that one-time cost is not a slow example
settings.register_profile("bench", deadline=None)
settings.load_profile("bench")


@pytest.fixture(scope="session", autouse=True)
def kernels_built():
    """Every kernel set built ahead of time before the first test (drivers/aot.py): each run of the suite takes
    the same path, and no builder starts in the background meanwhile."""
    from bench import kernel_sets

    kernel_sets.build_all()


@pytest.fixture(autouse=True)
def no_leaked_threads():
    """Fail a test that leaves a link, heartbeat or device thread running (python-can's conftest habit)."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked, f"threads left running: {[t.name for t in leaked]}"


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", default=False, help="run tests that need the real bench")
    parser.addoption("--bench-config", default=None, metavar="FILE",
                     help="the bench's bench.toml for the --hardware tests (else $EMA_BENCH_CONFIG)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs the real bench: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
