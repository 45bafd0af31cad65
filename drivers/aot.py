"""Kernels compiled ahead of time: a module's numba functions built once into an extension module.

numba compiles or loads a kernel only after its own import and target set-up, about 0.3 s of CPU in
every process that calls one (benchmarks/kernel_load.py): most of ``bench run``'s start-up, twice over
(the bench and its devices' process). A :class:`KernelSet` names a module's kernels; the first process
that wants them and finds no build of the current sources asks for one in the background
(``python -m drivers.aot build MODULE:NAME``, at low priority, in a session of its own) and meanwhile
calls numba's versions; later processes import the build, an extension module made by ``numba.pycc``
(numba's own ahead-of-time compiler, with its runtime linked in), in under a millisecond and without numba.

What decides a build (:meth:`KernelSet.key`): the text of the kernels' source files, the Python ABI and
the installed numba. The build is for a generic x86-64 (pycc's default), and the results equal the
JIT's bit for bit (tests/test_aot.py, on every controller and load kind). A build that failed (no C
compiler, say), or one that would not load, is not retried for the same key: the kernels stay numba's
JIT, as before there were builds, and the reason is in ``__pycache__/aot/NAME-KEY.failed``. ``EMA_BENCH_AOT=0`` turns builds off altogether.

The builder also leaves the project's bytecode (``compileall`` of each package beside the kernels'): where
``PYTHONDONTWRITEBYTECODE`` is set, as on this project's machines, Python reads ``.pyc`` files but never
writes them, and every process would compile every module of ours from its source again (about 0.1 s of
``bench run``'s start-up, docs/PERFORMANCE.md).

A compiled module does not choose among argument types as numba's dispatcher does, so each function
here checks its arguments' types against the build's (a few microseconds a call; each call is a chunk,
a read or a batch) and hands a call that differs to numba's version, counted in :data:`FALLBACKS`.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENV = "EMA_BENCH_AOT"  # "0": numba's JIT only, no builds
BUILD_STALE_S = 600.0  # a build lock older than this, or whose builder is gone, is taken over
FALLBACKS: dict[str, int] = {}  # calls handed to numba's version because their argument types differed
_building = False  # this process is compiling a build: every set is numba's meanwhile
_loaded: dict[str, object] = {}
_chosen: dict[tuple[str, str], object] = {}
_lock = threading.Lock()


def enabled() -> bool:
    return os.environ.get(ENV, "1") != "0"


def _numba_stamp() -> str:
    """The installed numba, without importing it: where it is, and its version file's size and time."""
    spec = importlib.util.find_spec("numba")
    if spec is None or not spec.origin:
        return "no numba"
    version = Path(spec.origin).with_name("_version.py")
    try:
        st = version.stat()
    except OSError:
        return spec.origin
    return f"{spec.origin}:{st.st_size}:{st.st_mtime_ns}"


@dataclass(frozen=True)
class KernelSet:
    """Kernels of one module, from a build when there is a fresh one, else numba's JIT.

    ``home``: the module that declares the set (the builder finds it there); ``module``: where the numba
    functions are; ``functions``: their names; ``warm``: a function of that module that calls each of them
    once, through numba, with the argument types its callers pass (the build's signatures); ``sources``:
    the files, relative to the project's root, whose text the kernels depend on (glob patterns allowed;
    this file is always among them); ``root``: the folder they are relative to, the project's own.
    """

    name: str
    home: str
    module: str
    functions: tuple[str, ...]
    warm: str
    sources: tuple[str, ...]
    root: Path = ROOT

    # --- where and what
    def source_files(self) -> list[Path]:
        files: set[Path] = {Path(__file__).resolve()}
        for pattern in self.sources:
            files.update(self.root.glob(pattern))
        return sorted(files)

    def key(self) -> str:
        digest = hashlib.sha256()
        digest.update(f"{self.name}|{self.module}|{','.join(self.functions)}|{self.warm}".encode())
        digest.update(f"|{sys.implementation.cache_tag}|{sys.platform}|{_numba_stamp()}".encode())
        for path in self.source_files():
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        return digest.hexdigest()[:20]

    def folder(self) -> Path:
        return self.root / Path(self.sources[0]).parts[0] / "__pycache__" / "aot"

    def module_name(self, key: str) -> str:
        return f"_aot_{self.name}_{key}"

    def path(self, key: str | None = None) -> Path:
        key = key or self.key()
        return self.folder() / (self.module_name(key) + importlib.machinery.EXTENSION_SUFFIXES[0])

    # --- loading
    def load(self, *, request: bool = True):
        """The build's functions (a namespace, each checking its arguments), or None: then use numba's.

        With no build of the current sources, asks for one in the background (``request``)."""
        if not enabled() or _building:
            return None
        with _lock:
            if self.name in _loaded:
                return _loaded[self.name]
            key = self.key()
            path = self.path(key)
            built = None
            if path.exists():
                try:
                    built = _Built(self, _import(self.module_name(key), path))
                except Exception as exc:  # a damaged file: removed, and noted as these sources' failed build
                    _note_failure(self, key, f"the build at {path} would not load: {exc!r}")
                    with contextlib.suppress(OSError):
                        path.unlink()
            elif request:
                request_build(self, key)
            _loaded[self.name] = built
            return built

    def choose(self, name: str, jit):
        """The function ``name``: the build's when there is one (kept for the process), else ``jit``."""
        chosen = _chosen.get((self.name, name))
        if chosen is None:
            built = self.load()
            if built is None and _building:
                return jit  # the build's own warm-up: numba's, and nothing kept
            chosen = _chosen[(self.name, name)] = jit if built is None else getattr(built, name)
        return chosen

    def build(self) -> Path:
        """Compile the kernels now, in this process (numba's JIT first, for their signatures); the build's path."""
        return _build(self)


def _import(module_name: str, path: Path):
    loader = importlib.machinery.ExtensionFileLoader(module_name, str(path))
    spec = importlib.util.spec_from_file_location(module_name, path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


class _Built:
    """The compiled functions by name, each checking its arguments against the build's types."""

    def __init__(self, kernels: KernelSet, module):
        self._kernels = kernels
        types = json.loads(module.ARGUMENT_TYPES())
        for name in kernels.functions:
            setattr(self, name, _Checked(kernels, name, getattr(module, name), [_checker(t) for t in types[name]]))


class _Checked:
    def __init__(self, kernels: KernelSet, name: str, compiled, checks):
        self._kernels, self._name, self._compiled, self._checks = kernels, name, compiled, checks
        self._n = len(checks)

    def __call__(self, *args):
        if len(args) == self._n and all(check(a) for check, a in zip(self._checks, args)):
            return self._compiled(*args)
        FALLBACKS[self._name] = FALLBACKS.get(self._name, 0) + 1
        module = importlib.import_module(self._kernels.module)
        return getattr(module, self._name)(*args)


def _checker(t: dict):
    """A test of one argument against its type in the build (see :func:`_describe`)."""
    import numpy as np

    kind = t["kind"]
    if kind == "array":
        dtype, ndim = np.dtype(t["dtype"]), t["ndim"]
        writable = not t["readonly"]

        def array(a) -> bool:
            return (type(a) is np.ndarray and a.dtype == dtype and a.ndim == ndim and a.flags.c_contiguous
                    and (a.flags.writeable or not writable))

        return array
    if kind == "int":
        return lambda a: isinstance(a, (int, np.integer)) and not isinstance(a, bool)
    if kind == "float":
        return lambda a: isinstance(a, (float, int, np.floating, np.integer)) and not isinstance(a, bool)
    if kind == "namedtuple":
        size, cls = t["size"], t["class"]
        return lambda a: isinstance(a, tuple) and len(a) == size and type(a).__name__ == cls and all(
            type(v) is float for v in a)
    return lambda a: False  # nothing else is built; _describe refuses it at build time


def _describe(numba_type) -> dict:
    """An argument's type in the build, in terms a process without numba can check."""
    from numba import types

    if isinstance(numba_type, types.Array):
        if numba_type.layout != "C":
            raise TypeError(f"only C-contiguous arrays are built, not {numba_type}")
        return {"kind": "array", "dtype": str(numba_type.dtype), "ndim": numba_type.ndim,
                "readonly": not numba_type.mutable}
    if isinstance(numba_type, types.Integer):
        return {"kind": "int"}
    if isinstance(numba_type, types.Float):
        return {"kind": "float"}
    if isinstance(numba_type, types.NamedUniTuple) and isinstance(numba_type.dtype, types.Float):
        return {"kind": "namedtuple", "size": numba_type.count, "class": numba_type.instance_class.__name__}
    raise TypeError(f"no ahead-of-time build for an argument of type {numba_type}")


# --- building
def _lock_path(kernels: KernelSet, key: str) -> Path:
    return kernels.folder() / f"{kernels.name}-{key}.building"


def _failed_path(kernels: KernelSet, key: str) -> Path:
    return kernels.folder() / f"{kernels.name}-{key}.failed"


def _note_failure(kernels: KernelSet, key: str, text: str) -> None:
    with contextlib.suppress(OSError):
        kernels.folder().mkdir(parents=True, exist_ok=True)
        _failed_path(kernels, key).write_text(text)


def _take_lock(kernels: KernelSet, key: str) -> bool:
    """This process's claim to build ``key`` (False: another is building it, or it failed before)."""
    if _failed_path(kernels, key).exists():
        return False
    lock = _lock_path(kernels, key)
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False  # a read-only install: numba's JIT, as before
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if not _stale(lock):
                return False
            with contextlib.suppress(OSError):
                lock.unlink()
            continue
        except OSError:
            return False
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def _stale(lock: Path) -> bool:
    try:
        pid = int(lock.read_text() or "0")
        age = time.time() - lock.stat().st_mtime
    except (OSError, ValueError):
        return True
    if age > BUILD_STALE_S:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:
        pass
    return False


def request_build(kernels: KernelSet, key: str) -> bool:
    """Start a builder of ``key`` in the background, unless one runs or it failed before; True if started."""
    if not _take_lock(kernels, key):
        return False
    log = kernels.folder() / f"{kernels.name}-build.log"
    try:
        with open(log, "w") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "drivers.aot", "build", f"{kernels.home}:{kernels.name}", "--locked"],
                cwd=kernels.root, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                start_new_session=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                    [str(ROOT), str(kernels.root), os.environ.get("PYTHONPATH", "")])})
    except OSError as exc:
        _note_failure(kernels, key, f"could not start the builder: {exc!r}")
        with contextlib.suppress(OSError):
            _lock_path(kernels, key).unlink()
        return False
    del proc  # it runs on after this process; it writes its own pid into the lock
    return True


def _build(kernels: KernelSet, locked: bool = False) -> Path:
    key = kernels.key()
    path = kernels.path(key)
    if not locked and not _take_lock(kernels, key):
        if _failed_path(kernels, key).exists():
            raise RuntimeError(_failed_path(kernels, key).read_text())
        deadline = time.monotonic() + BUILD_STALE_S  # another process builds it: wait for its result
        lock = _lock_path(kernels, key)
        while lock.exists() and not _stale(lock) and time.monotonic() < deadline:
            time.sleep(0.2)
        if path.exists():
            return path
        return _build(kernels)
    try:
        if path.exists():
            return path
        _compile(kernels, key, path)
        for old in kernels.folder().glob(f"_aot_{kernels.name}_*"):
            if old != path:
                with contextlib.suppress(OSError):
                    old.unlink()
        _loaded.pop(kernels.name, None)  # a load before the build found none
        for chosen in [k for k in _chosen if k[0] == kernels.name]:
            del _chosen[chosen]
        return path
    except Exception:  # an interrupted build (Ctrl-C, SystemExit) is not a failed one: it may be tried again
        _note_failure(kernels, key, traceback.format_exc())
        raise
    finally:
        with contextlib.suppress(OSError):
            _lock_path(kernels, key).unlink()


def _compile(kernels: KernelSet, key: str, path: Path) -> None:
    import tempfile
    import warnings

    global _building
    _building = True  # the warm-up calls numba's versions, for their signatures
    try:
        module = importlib.import_module(kernels.module)
        getattr(module, kernels.warm)()
    finally:
        _building = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending deprecation
        from numba import njit
        from numba.pycc import CC

    name = kernels.module_name(key)
    cc = CC(name, source_module=module)
    described = {}
    for fname in kernels.functions:
        dispatcher = getattr(module, fname)
        dispatcher = getattr(dispatcher, "dispatcher", lambda d=dispatcher: d)()  # profiles/jit.py's lazy one
        signatures = dispatcher.nopython_signatures
        if len(signatures) != 1:
            raise RuntimeError(f"{kernels.module}.{fname}: {len(signatures)} signatures after {kernels.warm}(), "
                               "expected exactly one to build")
        described[fname] = [_describe(t) for t in signatures[0].args]
        cc.export(fname, signatures[0])(dispatcher.py_func)
    text = json.dumps(described)
    cc.export("ARGUMENT_TYPES", "unicode_type()")(njit(lambda: text))
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build-") as tmp:
        cc.output_dir = tmp
        cc.output_file = path.name
        cc.compile()
        os.replace(Path(tmp) / path.name, path)


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m drivers.aot", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="compile a kernel set now: MODULE:NAME (the module declares it)")
    build.add_argument("spec")
    build.add_argument("--locked", action="store_true", help=argparse.SUPPRESS)  # started by request_build
    args = parser.parse_args(argv)
    module_name, _, attr = args.spec.partition(":")
    kernels = find(module_name, attr)
    if args.locked:  # started by request_build: the lock is this process's now
        _lock_path(kernels, kernels.key()).write_text(str(os.getpid()))
        with contextlib.suppress(OSError):
            os.nice(10)
    started = time.perf_counter()
    path = _build(kernels, locked=args.locked)
    print(f"{kernels.name}: {path} ({time.perf_counter() - started:.1f} s)")
    compile_bytecode(kernels.root)
    return 0


def compile_bytecode(root: Path = ROOT) -> None:
    """Each package's ``.pyc`` files under ``root`` that are missing or older than their source (see above)."""
    import compileall

    for package in sorted(p for p in root.iterdir() if (p / "__init__.py").is_file()):
        with contextlib.suppress(OSError):
            compileall.compile_dir(package, quiet=2, workers=1)


def find(module_name: str, name: str) -> KernelSet:
    """The kernel set called ``name`` that module ``module_name`` declares (a module-level KernelSet)."""
    module = importlib.import_module(module_name)
    for value in vars(module).values():
        if isinstance(value, KernelSet) and value.name == name:
            return value
    raise SystemExit(f"{module_name} declares no kernel set '{name}'")


if __name__ == "__main__":  # run as drivers.aot, not __main__: the kernel sets are that module's KernelSet
    from drivers import aot

    sys.exit(aot.main())
