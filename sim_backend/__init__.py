"""The simulation backend: the paper's plant, the DSP's loops and controllers, and (later) virtual devices."""

from .jit_cache import ensure_fresh as _ensure_fresh

_ensure_fresh()
