"""Keep numba's on-disk cache honest across source edits and upgrades.

numba checks only the source file of the function it compiled, so an edit in a callee's module
(the controller, the plant) would leave a stale compiled kernel in use. On import we hash every
kernel source file and drop the cached machine code when the hash differs from the last one.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

KERNEL_DIRS = ("sim_backend", "profiles")
KERNEL_FILES = ("drivers/dsp_params.py",)  # the DSP's fields lead the kernel's parameter tuple


def _kernel_sources(root: Path) -> list[Path]:
    return sorted([p for d in KERNEL_DIRS for p in (root / d).glob("*.py")] + [root / f for f in KERNEL_FILES])


def ensure_fresh(root: Path | None = None) -> bool:
    """Delete cached kernels if any kernel source changed since they were built; True if it did."""
    root = root or Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in _kernel_sources(root):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    stamp = root / "sim_backend" / "__pycache__" / "kernel-sources.sha256"
    current = digest.hexdigest()
    try:
        if stamp.read_text() == current:
            return False
    except OSError:
        pass
    for d in KERNEL_DIRS:
        for cached in (root / d / "__pycache__").glob("*.nb[ic]"):
            cached.unlink(missing_ok=True)
    try:
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(current)
    except OSError:  # a read-only install still works, it only compiles every time
        pass
    return True


ensure_fresh()
