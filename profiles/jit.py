"""numba's ``njit``, set up when a kernel is first called or compiled, not when its module is imported.

A process that runs the kernels from an ahead-of-time build (drivers/aot.py) imports their modules for
their constants and plain functions, and never calls the numba versions: with numba's ``njit`` those
modules would cost it numba's import and set-up (about 0.3 s, most of ``bench run``'s start-up). Here
``@njit`` keeps the function and its options; the first call, attribute (``.py_func``, ``.signatures``)
or compilation of a caller that names it makes numba's dispatcher, with the same function and options,
so the same on-disk cache entries. A caller being compiled finds the dispatcher through ``_numba_type_``,
which numba's ``typeof`` asks of any object, and inlines it through ``targetoptions``, as it would the
dispatcher itself.

The layers: ``profiles`` is the lowest package that has kernels (the waveforms), so this is here for
``sim_backend`` and ``bench`` too. drivers/_blockkernels.py is imported only when its kernels are
wanted, so it uses numba's own.
"""

from __future__ import annotations

import sys


class LazyDispatcher:
    """A function to compile with ``numba.njit(**options)`` when it is first needed; then that dispatcher."""

    def __init__(self, func, options: dict):
        self.py_func = func
        self._options = options
        self._dispatcher = None
        self.__name__ = func.__name__
        self.__qualname__ = func.__qualname__
        self.__module__ = func.__module__
        self.__doc__ = func.__doc__
        self.__wrapped__ = func

    def dispatcher(self):
        """numba's dispatcher of this function (made, and put in its module's namespace, on first use)."""
        if self._dispatcher is None:
            import numba

            self._dispatcher = numba.njit(**self._options)(self.py_func)
            # later lookups through the module (other kernels, ``module.f(...)``) get the dispatcher itself
            module = sys.modules.get(self.__module__)
            if module is not None and getattr(module, self.__name__, None) is self:
                setattr(module, self.__name__, self._dispatcher)
        return self._dispatcher

    def __call__(self, *args, **kwargs):
        return self.dispatcher()(*args, **kwargs)

    def __getattr__(self, name: str):
        # only for what this object does not have: numba's _numba_type_, targetoptions, signatures, ...
        if name.startswith("__") and name.endswith("__"):
            raise AttributeError(name)
        return getattr(self.dispatcher(), name)

    def __repr__(self) -> str:
        state = "compiled" if self._dispatcher is not None else "not set up"
        return f"<LazyDispatcher {self.__module__}.{self.__qualname__} ({state})>"


def njit(func=None, **options):
    """``@njit`` or ``@njit(cache=True, inline="always", ...)``, as numba's, set up on first use."""
    if func is None:
        return lambda f: LazyDispatcher(f, options)
    return LazyDispatcher(func, options)
