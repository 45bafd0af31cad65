"""Output files a command writes after long work (a search's best point): checked writable before the
work starts, written whole or not at all, and a failure said in one line with the option to change."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import BenchError


def _cannot(path: Path, err: OSError, option: str) -> BenchError:
    return BenchError(f"cannot write '{path}': {err.strerror or err}; give a writable place with {option}")


def check_writable(path: Path, option: str) -> None:
    """Refuse, before anything runs, a place the file could not be written to (no folder, read-only,
    not a folder). Creates and removes a scratch file beside it: the test the write itself would make."""
    try:
        fd, scratch = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as err:
        raise _cannot(path, err, option) from err
    os.close(fd)
    os.unlink(scratch)


def write_text(path: Path, text: str, option: str) -> None:
    """``text`` into ``path`` whole (a scratch file renamed over it), or nothing left behind and a BenchError."""
    scratch = None
    try:
        fd, scratch = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(scratch, path)
        scratch = None
    except OSError as err:
        raise _cannot(path, err, option) from err
    finally:
        if scratch is not None:
            try:
                os.unlink(scratch)
            except OSError:
                pass
