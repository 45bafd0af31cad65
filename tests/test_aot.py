"""drivers/aot.py: the kernels built ahead of time give numba's JIT results bit for bit, load without numba,
hand a call of other argument types to numba, and are built once per change of their sources."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bench import pbencode
from drivers import _blockkernels, aot, blockcodec
from drivers.framing import encode_frame
from drivers.link import default_codec
from profiles import waveforms
from sim_backend import engine
from sim_backend.engine import Scenario, Simulation
from sim_backend.params import SimParams

ROOT = Path(__file__).resolve().parent.parent


def _both(sim_args):
    """The same call through the build and through numba, on copies of every state array."""
    built = engine.KERNELS.load(request=False)
    assert built is not None, "the simulation's kernel set is not built (tests/conftest.py builds it)"
    out = []
    for run in (built._run, engine._run):
        args = [a.copy() if isinstance(a, np.ndarray) else a for a in sim_args]
        rows = run(*args)
        out.append((rows, [a for a in args if isinstance(a, np.ndarray)]))
    return out


@pytest.mark.parametrize("controller", ["pid", "cnftsmc", "binv"])
@pytest.mark.parametrize("load", ["none", "spring", "damper", "table", "ramp"])
def test_the_build_gives_the_jit_results_bit_for_bit(controller, load):
    params = SimParams()
    ref = np.zeros(waveforms.MAX_PARAMS)
    ref[0], ref[1] = 0.1, 0.01
    load_p = np.zeros(waveforms.MAX_PARAMS)
    if load == "table":
        scenario = Scenario.with_recorded_load(0, ref, np.linspace(0.0, 3.0, 500), 1000.0)
    else:
        kind = {"none": 0, "spring": waveforms.LOAD_SPRING, "damper": waveforms.LOAD_DAMPER, "ramp": 1}[load]
        load_p[0] = {"none": 0.0, "spring": 40.0, "damper": 5.0, "ramp": 2.0}[load]
        scenario = Scenario(0, ref, kind, load_p)
    sim = Simulation(params, controller, scenario, log_every=3)
    (rows_a, arrays_a), (rows_b, arrays_b) = _both(sim._args(0, 6000, np.empty((engine.N_LOG, 2000))))
    assert rows_a == rows_b == 2000
    for a, b in zip(arrays_a, arrays_b):
        assert a.tobytes() == b.tobytes()  # every state and the log, NaN and signed zero included


def test_a_simulation_uses_the_build_and_advances_as_the_jit_does():
    """In chunks or at once, through :class:`Simulation` (the build) or numba's ``_run`` directly."""
    ref = np.zeros(waveforms.MAX_PARAMS)
    ref[0] = 0.05
    sim = Simulation(SimParams(), "cnftsmc", Scenario(1, ref))
    assert isinstance(engine._kernel(), aot._Checked)
    chunks = np.hstack([sim.advance(n) for n in (1, 999, 3000)])
    jit = Simulation(SimParams(), "cnftsmc", Scenario(1, ref))
    log = np.empty((engine.N_LOG, 4000))
    rows = engine._run(*jit._args(0, 4000, log))
    assert rows == 4000 and chunks.tobytes() == log.tobytes()


def test_a_call_of_other_argument_types_goes_to_numba_and_is_counted():
    built = engine.KERNELS.load(request=False)
    sim = Simulation(SimParams(), "pid", Scenario(0, np.zeros(waveforms.MAX_PARAMS)))
    args = list(sim._args(0, 100, np.empty((engine.N_LOG, 100))))
    args[8] = np.zeros(waveforms.MAX_PARAMS, np.float32)  # the reference's parameters in float32
    before = aot.FALLBACKS.get("_run", 0)
    assert built._run(*args) == 100
    assert aot.FALLBACKS["_run"] == before + 1
    args[8] = np.zeros(waveforms.MAX_PARAMS)
    built._run(*args)
    assert aot.FALLBACKS["_run"] == before + 1


def test_the_block_loops_built_give_numbas_bytes_and_values():
    built = blockcodec.KERNELS.load(request=False)
    assert built is not None and blockcodec.kernels() is built
    codec = default_codec()
    names = ("EMA_TLM_A", "EMA_TLM_B", "EMA_TLM_C")
    rng = np.random.default_rng(5)
    frames = [(codec[n].frame_id, rng.integers(0, 256, codec[n].length, np.uint8).tobytes())
              for k in range(50) for n in names]
    stream = np.frombuffer(b"".join(encode_frame(i, d) for i, d in frames), np.uint8)
    t = blockcodec.tables(codec)
    results = []
    for loops in (built, _blockkernels):
        ids, data, lens = np.zeros(200, np.int64), np.zeros((200, 8), np.uint8), np.zeros(200, np.int64)
        body_length = np.where(t.length > 0, t.length + 4, 0)  # as drivers/framing.py's Deframer has it
        n, stop = loops.deframe(stream, body_length, ids, data, lens, 0)
        values, ok = np.zeros((n, blockcodec.MAX_SIGNALS)), np.zeros(n, np.bool_)
        loops.decode(ids[:n], data[:n], lens[:n], t.length, t.count, t.start, t.bits, t.kind, t.scale, t.offset,
                     t.scaled, values, ok)
        out = np.zeros(len(frames) * 16, np.uint8)
        datas = b"".join(d for _, d in frames)
        offsets = np.zeros(len(frames) + 1, np.int64)
        np.cumsum([len(d) for _, d in frames], out=offsets[1:])
        size = loops.enframe(np.array([i for i, _ in frames], np.int64), np.frombuffer(datas, np.uint8), offsets, out)
        results.append((n, stop, ids[:n].tobytes(), values.tobytes(), ok.tobytes(), out[:size].tobytes()))
    assert results[0] == results[1]
    assert results[0][0] == len(frames) and results[0][5] == stream.tobytes()


def test_the_writers_records_built_are_numbas():
    built = pbencode.KERNELS.load(request=False)
    assert built is not None and isinstance(pbencode._kernel(), aot._Checked)
    lay = pbencode.Layout(("x",), np.array([[0x09, 0]], np.uint8), np.ones(1, np.int64), np.ones(1, np.int64),
                          np.zeros(1, np.int64), ("x",), ())
    floats = np.array([[1.5], [0.0], [-0.0], [np.nan]])
    got = []
    for records in (built._records, pbencode._records):
        out = np.empty(400, np.uint8)
        starts = np.empty(4, np.int64)
        size = records(floats, np.zeros((4, 0), np.int64), lay.tags, lay.tag_len, lay.wire, lay.column, 3,
                       np.arange(4, dtype=np.int64), np.arange(4, dtype=np.int64), out, starts)
        got.append((out[:size].tobytes(), starts.tobytes()))
    assert got[0] == got[1]


def test_a_process_that_runs_the_devices_imports_no_numba():
    """What ``bench sim-device`` constructs, and a chunk simulated: numba stays out (its import and set-up are
    most of a process's start otherwise)."""
    code = textwrap.dedent("""
        import os, sys
        from drivers.pty import PtyPort
        from drivers.serial_transport import SerialTransport
        from sim_backend.params import SimParams
        from sim_backend.virtual_bench import VirtualBench
        from sim_backend.engine import Scenario, Simulation
        import numpy as np
        m, s = os.openpty()
        bench = VirtualBench(SerialTransport(PtyPort(m, s, os.ttyname(s))), None, SimParams())
        Simulation(SimParams(), "binv", Scenario(0, np.full(8, 0.01))).advance(500)
        bench.close()
        from drivers import aot
        print(sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "llvmlite")), aot.FALLBACKS)
    """)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] {}"


def test_with_builds_off_the_kernels_are_numbas():
    code = ("import numpy as np\nfrom sim_backend.engine import Scenario, Simulation, _kernel\n"
            "from sim_backend.params import SimParams\n"
            "Simulation(SimParams(), 'pid', Scenario(0, np.zeros(8))).advance(10)\n"
            "import sys\nprint(type(_kernel()).__name__, 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**os.environ, aot.ENV: "0"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["LazyDispatcher", "True"]  # profiles/jit.py's, numba's dispatcher inside


# --- building, on a kernel set of a project of its own
TINY = '''
from pathlib import Path
import numpy as np
from drivers import aot
from profiles.jit import njit

KERNELS = aot.KernelSet("tiny", home=__name__, module=__name__, functions=("scaled",), warm="warm",
                        sources=("tiny/*.py",), root=Path(__file__).resolve().parent.parent)


@njit(cache=False)
def scaled(x, k):
    return (x * k + OFFSET).sum()


OFFSET = 1.0


def warm():
    scaled(np.zeros(3), 2.0)
'''


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    (tmp_path / "tiny").mkdir()
    (tmp_path / "tiny" / "__init__.py").write_text("")
    (tmp_path / "tiny" / "k.py").write_text(TINY)
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m.split(".")[0] == "tiny"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(aot, "_loaded", {})
    monkeypatch.setattr(aot, "_chosen", {})
    import tiny.k

    return tmp_path, tiny.k


def _wait_for(predicate, timeout_s=120.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.2)
    return predicate()


def test_a_missing_build_is_asked_for_once_built_in_the_background_and_then_loaded(tiny):
    root, module = tiny
    kernels = module.KERNELS
    assert kernels.load() is None  # numba's meanwhile; a builder started
    assert kernels.choose("scaled", module.scaled) is module.scaled
    key = kernels.key()
    assert aot._lock_path(kernels, key).exists()
    assert not aot.request_build(kernels, key), "a second builder while one runs"
    assert _wait_for(lambda: kernels.path(key).exists() and not aot._lock_path(kernels, key).exists()), (
        (kernels.folder() / "tiny-build.log").read_text())
    # and the bytecode, which Python does not write itself under PYTHONDONTWRITEBYTECODE
    assert _wait_for(lambda: list((root / "tiny" / "__pycache__").glob(f"k.{sys.implementation.cache_tag}.pyc")))
    out = subprocess.run(
        [sys.executable, "-c", "import sys, numpy as np\nimport tiny.k as k\nb = k.KERNELS.load()\n"
         "print(b.scaled(np.arange(3.0), 2.0), 'numba' in sys.modules)"],
        cwd=root, capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(root), str(ROOT)])})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["9.0", "False"]


def test_an_edit_of_a_source_is_a_new_build_and_the_old_one_goes(tiny):
    root, module = tiny
    kernels = module.KERNELS
    first = kernels.build()
    (root / "tiny" / "k.py").write_text(TINY.replace("OFFSET = 1.0", "OFFSET = 2.0"))
    assert kernels.key() != first.name.split("_")[3].split(".")[0]
    for name in [m for m in sys.modules if m.split(".")[0] == "tiny"]:
        del sys.modules[name]
    import tiny.k as edited

    second = edited.KERNELS.build()
    assert second != first and second.exists() and not first.exists()
    aot._loaded.clear()
    assert edited.KERNELS.load(request=False).scaled(np.arange(3.0), 2.0) == 12.0


def test_a_failed_build_is_not_tried_again_for_the_same_sources(tiny):
    root, module = tiny
    kernels = module.KERNELS
    key = kernels.key()
    aot._note_failure(kernels, key, "no C compiler")
    assert not aot.request_build(kernels, key)
    assert kernels.load() is None and not aot._lock_path(kernels, key).exists()
    with pytest.raises(RuntimeError, match="no C compiler"):
        kernels.build()


def test_a_builders_lock_left_by_a_dead_process_is_taken_over(tiny):
    root, module = tiny
    kernels = module.KERNELS
    key = kernels.key()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    kernels.folder().mkdir(parents=True, exist_ok=True)
    aot._lock_path(kernels, key).write_text(dead.stdout.strip())
    assert aot._take_lock(kernels, key)
    aot._lock_path(kernels, key).write_text(str(os.getpid()))  # this process, alive: not stale
    assert not aot._take_lock(kernels, key)


def test_a_damaged_build_is_noted_and_removed(tiny):
    root, module = tiny
    kernels = module.KERNELS
    path = kernels.path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not an ELF file")
    assert kernels.load(request=False) is None
    assert not path.exists()
    assert "would not load" in aot._failed_path(kernels, kernels.key()).read_text()


def test_the_builds_argument_types_are_what_a_simulation_passes():
    built = engine.KERNELS.load(request=False)
    module = sys.modules.get(engine.KERNELS.module_name(engine.KERNELS.key())) or aot._import(
        engine.KERNELS.module_name(engine.KERNELS.key()), engine.KERNELS.path())
    types = json.loads(module.ARGUMENT_TYPES())["_run"]
    assert [t["kind"] for t in types[:3]] == ["namedtuple", "namedtuple", "array"]
    assert len(built._run._checks) == len(types) == 18
    sim = Simulation(SimParams(), "pid", Scenario(0, np.zeros(waveforms.MAX_PARAMS)))
    assert all(check(a) for check, a in zip(built._run._checks, sim._args(0, 1, np.empty((engine.N_LOG, 1)))))


def test_an_interrupted_build_is_not_noted_as_failed(tiny, monkeypatch):
    root, module = tiny
    kernels = module.KERNELS

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(aot, "_compile", interrupted)
    with pytest.raises(KeyboardInterrupt):
        kernels.build()
    key = kernels.key()
    assert not aot._failed_path(kernels, key).exists() and not aot._lock_path(kernels, key).exists()
    assert aot._take_lock(kernels, key)  # it may be tried again
