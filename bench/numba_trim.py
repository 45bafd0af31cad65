"""numba's set-up without three optional pieces our kernels never use: 50-60 ms off each process that loads one.

numba imports, whatever the kernels need: PyYAML (for a ``.numba_config.yaml`` in the current folder),
cffi with its C parser (to call cffi functions from compiled code), and the metadata of every installed
distribution (for third-party ``numba_extensions`` entry points). Measured alone on this machine:
20 ms, 25 ms and 17 ms (``python -X importtime``; benchmarks/startup_phases.py shows them in the
devices' process, the critical path of ``bench run``'s start). :func:`install` keeps each out only when
numba could not have used it, exactly as numba behaves when the package is absent, and only while
numba's own module runs:

- PyYAML, when there is no ``.numba_config.yaml`` here (numba reads it only at its import);
- cffi, always: none of our kernels calls a cffi function (numba then types no cffi object, as
  without cffi installed);
- the distributions' metadata, when no installed distribution declares a ``numba_extensions`` entry
  point (read from the ``entry_points.txt`` files directly, which is quick); otherwise numba scans
  them itself and loads the extensions.

Anything else importing PyYAML or cffi later gets them as usual. Installed by the CLI
(bench/cli/__init__.py) before anything imports numba, beside bench/blas_probe.py.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.abc
import importlib.util
import os
import sys

CONFIG_FILE = ".numba_config.yaml"  # numba.core.config's _config_fname
# numba's module -> what it imports only for the optional piece, kept out while that module runs
WITHOUT = {"numba.core.config": ("yaml",), "numba.core.typing.cffi_utils": ("cffi",)}
ENTRYPOINTS = "numba.core.entrypoints"


@contextlib.contextmanager
def _absent(names: tuple[str, ...]):
    """``import NAME`` raises ImportError inside, for each name not imported already (Python's None sentinel)."""
    blocked = [name for name in names if name not in sys.modules]
    for name in blocked:
        sys.modules[name] = None
    try:
        yield
    finally:
        for name in blocked:
            if sys.modules.get(name, ...) is None:
                del sys.modules[name]


def numba_extensions_declared() -> bool:
    """Does any distribution on the path declare a ``numba_extensions`` entry point? (its entry_points.txt in
    its .dist-info or .egg-info folder, where importlib.metadata reads it)"""
    for folder in sys.path:
        for path in glob.glob(os.path.join(glob.escape(folder or "."), "*.*-info", "entry_points.txt")):
            try:
                with open(path, encoding="utf-8") as f:
                    if "[numba_extensions]" in f.read():
                        return True
            except OSError:
                continue
    return False


def _keep_out(fullname: str) -> tuple[str, ...] | None:
    """What to keep out of ``fullname``'s import, or None to leave it alone."""
    if fullname == "numba.core.config":
        return () if os.path.isfile(CONFIG_FILE) else WITHOUT[fullname]
    return WITHOUT.get(fullname)


class _Finder(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps the loader of the numba modules above so that they run without the optional
    package (or, for the entry points, marked as done when there is nothing to load); off ``sys.meta_path``
    once each has been seen."""

    def __init__(self):
        self.pending = {*WITHOUT, ENTRYPOINTS}

    def find_spec(self, fullname, path, target=None):
        if fullname not in self.pending:
            return None
        self.pending.discard(fullname)
        if not self.pending:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        if spec is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module
        if fullname == ENTRYPOINTS:
            def exec_entrypoints(module) -> None:
                exec_module(module)
                if hasattr(module, "_already_initialized") and not numba_extensions_declared():
                    module._already_initialized = True  # what init_all would find: nothing to load

            spec.loader.exec_module = exec_entrypoints
            return spec
        names = _keep_out(fullname)
        if names:
            def exec_without(module) -> None:
                with _absent(names):
                    exec_module(module)

            spec.loader.exec_module = exec_without
        return spec


def install() -> None:
    """Before numba is imported (a no-op once it is, or if installed already)."""
    if "numba" in sys.modules or any(isinstance(f, _Finder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _Finder())
