"""numba's BLAS probe without importing scipy.linalg: a third of a second off every process that loads a kernel.

When numba sets up its CPU target (the first kernel compiled or loaded from its cache), it imports
``numba.np.arraymath``, which asks whether scipy's BLAS is there by importing ``scipy.linalg.cython_blas``:
that imports all of ``scipy.linalg`` (and numpy.f2py through scipy's array API layer), about 0.3 s here
(benchmarks/startup_phases.py: ``import scipy.linalg`` in the bench and in its devices' process), for an
answer that only numba's ``np.dot`` and ``np.linalg`` need, and none of our kernels use them. While that
module runs, :func:`install` puts in a probe that gives the same answer from the file system (is scipy's
compiled ``cython_blas`` installed?), then restores numba's own ``ensure_blas``, which the compilation of a
BLAS call still runs in full. Installed by the CLI (bench/cli/__init__.py) before anything imports numba.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys

TARGET = "numba.np.arraymath"


def scipy_blas_installed() -> bool:
    """scipy's compiled ``scipy.linalg.cython_blas`` is on the path, found without importing scipy."""
    try:
        spec = importlib.util.find_spec("scipy")
    except (ImportError, ValueError):
        return False
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        linalg = os.path.join(folder, "linalg")
        if any(os.path.isfile(os.path.join(linalg, "cython_blas" + suffix))
               for suffix in importlib.machinery.EXTENSION_SUFFIXES):
            return True
    return False


def _probe() -> None:
    if not scipy_blas_installed():  # as numba's own probe fails: no BLAS, np.dot falls back to a loop
        raise ImportError("scipy 0.16+ is required for linear algebra")


class _Finder(importlib.abc.MetaPathFinder):
    """Finds nothing itself: when numba's arraymath is about to be imported, wraps its loader so that the
    module runs with the probe above in numba's ``ensure_blas``; then takes itself off ``sys.meta_path``."""

    def find_spec(self, fullname, path, target=None):
        if fullname != TARGET:
            return None
        sys.meta_path.remove(self)  # once: the module is being imported now
        spec = importlib.util.find_spec(fullname)
        if spec is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_with_probe(module) -> None:
            from numba.np import linalg  # imported before arraymath, which takes ensure_blas from it

            ensure_blas = getattr(linalg, "ensure_blas", None)
            if ensure_blas is None:  # a numba that probes otherwise: left to itself
                exec_module(module)
                return
            linalg.ensure_blas = _probe
            try:
                exec_module(module)
            finally:
                linalg.ensure_blas = ensure_blas
            module.ensure_blas = ensure_blas  # arraymath's own name for it, as numba has it

        spec.loader.exec_module = exec_with_probe
        return spec


def install() -> None:
    """Before numba's target is set up (a no-op once it is, or if installed already)."""
    if TARGET in sys.modules or any(isinstance(f, _Finder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _Finder())
