"""Shared fixtures; hardware tests are opt-in with --hardware and skip otherwise."""


import pytest
from hypothesis import settings

# compiled kernels load on first call; that one-time cost is not a slow example
settings.register_profile("bench", deadline=None)
settings.load_profile("bench")



def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", default=False, help="run tests that need the real bench")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs the real bench: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
