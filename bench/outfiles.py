"""Output files a command writes (reports, exports, copies, a search's best point): written whole or
not at all, under a scratch name in the same folder renamed over the target at the end, and a failure
said in one line naming the file and the option that places it."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from pathlib import Path

from .errors import BenchError


def cannot(path: Path, err: OSError, option: str) -> BenchError:
    return BenchError(f"cannot write '{path}': {err.strerror or err}; give a writable place with {option}")


def check_writable(path: Path, option: str) -> None:
    """Refuse, before anything runs, a place the file could not be written to (no folder, read-only,
    not a folder). Creates and removes a scratch file beside it: the test the write itself would make."""
    try:
        fd, scratch = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as err:
        raise cannot(path, err, option) from err
    os.close(fd)
    os.unlink(scratch)


def _remove(scratch: str | None) -> None:
    if scratch is not None:
        try:
            os.unlink(scratch)
        except OSError:
            pass


@contextlib.contextmanager
def scratch_path(path: str | Path, option: str, suffix: str = ""):
    """A scratch file's name beside ``path`` for a writer that wants a name (asammdf, matplotlib):
    renamed over ``path`` when the block ends, removed if it raises (a device or a pipe such as
    /dev/null is written to directly: it cannot be half a file, and must never be replaced). ``suffix``: the ending the
    writer needs to see. An OSError becomes a BenchError naming ``path`` and ``option``."""
    path = Path(path)
    target = Path(os.path.realpath(path))  # through a symlink: the file it names is the one replaced
    scratch = None
    try:
        if _special(target):  # /dev/null, /dev/full, a pipe: written to itself, never replaced
            yield target
            return
        fd, scratch = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or ".part", dir=target.parent)
        os.close(fd)
        yield Path(scratch)
        os.replace(scratch, target)
        scratch = None
    except OSError as err:
        raise cannot(path, err, option) from err
    finally:
        _remove(scratch)


def _special(path: Path) -> bool:
    """Something that exists and is no regular file (a device, a FIFO, a socket)."""
    try:
        return not stat.S_ISREG(os.stat(path).st_mode) and not stat.S_ISDIR(os.stat(path).st_mode)
    except OSError:
        return False


@contextlib.contextmanager
def replacing(path: str | Path, option: str, mode: str = "wb", **open_kwargs):
    """A file object whose contents become ``path`` when the block ends (flushed, then renamed over it);
    if the block raises, nothing is left behind. An OSError becomes a BenchError naming ``path``."""
    with scratch_path(path, option) as scratch:
        with open(scratch, mode, **open_kwargs) as f:
            yield f


def write_bytes(path: str | Path, data: bytes, option: str) -> None:
    """``data`` into ``path`` whole, or nothing left behind and a BenchError."""
    with replacing(path, option) as f:
        f.write(data)


def write_text(path: str | Path, text: str, option: str) -> None:
    """``text`` into ``path`` whole (a scratch file renamed over it), or nothing left behind and a BenchError."""
    with replacing(path, option, "w") as f:
        f.write(text)
