"""A Ctrl-C while the CLI is still importing is one line and exit 130, nothing opened, no traceback.

The SIGINT is real (os.kill of the process itself), sent from an import hook at the moment a given
module is first imported: at the CLI's own start-up, and inside a command before it opens anything.
"""

import os
import subprocess
import sys

import pytest

ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}

# what the console script and `python -m bench` do, with a hook that interrupts one import
INTERRUPTED_AT = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever the test runner inherited
target = sys.argv.pop(1)
bench_pid = os.getpid()  # a Ctrl-C to the bench: not to the devices' process forked from it (in its own session)

class Interrupt:
    def find_spec(self, name, path=None, module=None):
        if name == target and os.getpid() == bench_pid:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, Interrupt())
sys.argv[0] = "bench"
from bench.__main__ import main
main()
"""


@pytest.mark.parametrize("module", [
    "click",  # the CLI's first import
    "numpy",
    "bench.recorder",  # bench run's, imported by the command or with the CLI: either way before anything opens
    "cantools",  # the catalogue's, as bench run builds its codec
])
def test_ctrl_c_during_start_up_is_one_line_and_moves_nothing(tmp_path, module):
    out = tmp_path / "runs"
    res = subprocess.run([sys.executable, "-c", INTERRUPTED_AT, module, "run", "step", "--duration", "0.2",
                          "--output-dir", str(out)], env=ENV, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    if res.returncode == 3:  # the run's own signal handling had started: an abort before the devices started
        assert lines[0].startswith("aborted: interrupted (Ctrl-C, SIGINT)") and "nothing moved" in lines[0], lines
    else:
        assert res.returncode == 130 and lines[0].startswith("error: interrupted (Ctrl-C)"), (res.returncode, lines)
    assert not out.exists() or not any(out.glob("*.mcap")), "nothing was started, so no log was written"


def test_ctrl_c_inside_a_command_outside_a_run_is_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-c", INTERRUPTED_AT, "cantools", "dbc", "c-source", str(tmp_path)],
                         env=ENV, capture_output=True, text=True, timeout=120)
    assert res.returncode == 130 and res.stderr.strip() in ("error: interrupted (Ctrl-C)",
                                                             "error: interrupted (Ctrl-C) while starting; nothing was run"), res.stderr
    assert not list(tmp_path.iterdir())
