"""Every kernel set of the project (drivers/aot.py) by where it is declared, to build them all at once.

The tests' set-up builds them before the first test (tests/conftest.py), so that every run in the suite
takes the same path and no builder starts in the background meanwhile; the benchmarks do too.
"""

from __future__ import annotations

from drivers import aot

SPECS = ("sim_backend.engine:sim", "drivers.blockcodec:block", "bench.pbencode:pbencode")


def build_all() -> list:
    """Build each set whose sources changed since its last build (a few seconds each; nothing if none did), and
    the project's bytecode."""
    if not aot.enabled():
        return []
    built = [aot.find(*spec.split(":")).build() for spec in SPECS]
    aot.compile_bytecode()  # as the background builder does
    return built
