"""Start-up stays light: the CLI and its help import no heavy package, and commands load when used."""

import json
import os
import subprocess
import sys

import click
import pytest
from click.testing import CliRunner
from click.utils import make_default_short_help

from bench.cli import COMMANDS, cli

# top-level packages that each cost tens to hundreds of milliseconds to import
HEAVY = ("numba", "numpy", "scipy", "cantools", "can", "mcap", "mcap_protobuf", "google", "asammdf", "rerun", "rich")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def imported_after(code: str, top_level: bool = True, cwd: str = ROOT) -> set[str]:
    """The top-level packages (or, not ``top_level``, every module) a fresh interpreter has imported after running
    ``code`` (this worktree first on the path); the CLI's None sentinel for asammdf is no import."""
    name = "m.split('.')[0]" if top_level else "m"
    probe = code + f"\nimport json, sys; print(json.dumps(sorted({{{name} for m, v in sys.modules.items() if v is not None}})))"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True, cwd=cwd)
    return set(json.loads(out.stdout.splitlines()[-1]))


def test_importing_the_cli_imports_no_heavy_package():
    assert imported_after("import bench.cli") & set(HEAVY) == set()


def test_bench_help_imports_no_heavy_package_and_no_command():
    code = ("import sys, contextlib, io\nsys.argv = ['bench', '--help']\nimport bench.cli\n"
            "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n    bench.cli.main()\n"
            "assert not [m for m in sys.modules if m.startswith('bench.cli.')], sorted(sys.modules)")
    assert imported_after(code) & set(HEAVY) == set()


def test_the_help_lists_every_command_with_its_summary():
    out = CliRunner().invoke(cli, ["--help"]).output
    for name in COMMANDS:
        assert f"  {name} " in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_summary_is_the_commands_own_short_help(name):
    """The listing reads the summaries so as not to import the commands; they must say what the commands say."""
    command = cli.get_command(click.Context(cli), name)
    assert command is not None and command.name == name
    for limit in (30, 45, 60, 120, 10_000):
        assert make_default_short_help(COMMANDS[name][2], limit) == command.get_short_help_str(limit)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_commands_help_works(name):
    res = CliRunner().invoke(cli, [name, "--help"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("Usage: ")


def test_a_command_that_cannot_load_is_one_line_and_exit_2(monkeypatch):
    monkeypatch.setitem(COMMANDS, "broken", ("no_such_module", "broken", "A command whose module is missing."))
    res = CliRunner().invoke(cli, ["broken"])
    assert res.exit_code == 2
    assert res.output.count("\n") == 1 and "'bench broken' cannot load" in res.output
    assert "broken" in CliRunner().invoke(cli, ["--help"]).output  # the others still list and run
    assert CliRunner().invoke(cli, ["dbc", "--help"]).exit_code == 0


def test_an_unknown_command_is_one_line_and_exit_2():
    res = CliRunner().invoke(cli, ["nosuch"])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "No such command" in res.output


def test_loading_a_kernel_under_the_cli_answers_numbas_blas_probe_without_scipy_linalg():
    """bench/blas_probe.py: numba's target set-up asks whether scipy's BLAS is there; under the CLI the answer
    comes from the file system, the same as numba's own import of scipy.linalg would give, and numba's probe is
    back in place afterwards for the compilation of a BLAS call."""
    code = ("import sys, numpy as np\nimport bench.cli\nfrom profiles import waveforms\n"
            "waveforms.reference(0, np.zeros(waveforms.MAX_PARAMS), 0.0, np.zeros(4))\n"
            "from numba.np import arraymath, linalg\nfrom bench import blas_probe\n"
            "assert 'scipy.linalg' not in sys.modules\n"
            "assert arraymath._HAVE_BLAS is blas_probe.scipy_blas_installed() is True\n"
            "assert arraymath.ensure_blas is linalg.ensure_blas is not blas_probe._probe\n"
            "assert not [f for f in sys.meta_path if isinstance(f, blas_probe._Finder)]\n"
            "import scipy.linalg.cython_blas  # what numba's own probe imports: there\n")
    imported_after(code)


def test_blas_probe_says_no_without_scipy(monkeypatch):
    from bench import blas_probe

    monkeypatch.setattr(blas_probe.importlib.util, "find_spec", lambda name: None)
    assert not blas_probe.scipy_blas_installed()
    with pytest.raises(ImportError):
        blas_probe._probe()


def test_a_simulated_run_with_its_devices_in_their_own_process_loads_no_simulation_in_the_bench(tmp_path):
    """The devices' process simulates; the bench checks the envelope and the load step with numpy alone. Its
    only compiled code is the wire's block path and the writer's records, and numba is set up for them only
    once the devices' process has started (bench/devices.py ``await_process`` loads them while it waits):
    beside that process's own set-up on the other core rather than before it."""
    code = ("import sys, contextlib, io\n"
            f"sys.argv = ['bench', 'run', 'step', '--duration', '0.05', '--json', '--output-dir', {str(tmp_path)!r}]\n"
            "import bench.cli, bench.device_process\n"
            "started, first = [False], []\n"
            "class Watch:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'numba' and not first:\n            first.append(started[0])\n"
            "sys.meta_path.insert(0, Watch())\n"
            "real = bench.device_process.DeviceProcess.__init__\n"
            "def watched(self, *args, **kwargs):\n    real(self, *args, **kwargs)\n    started[0] = True\n"
            "bench.device_process.DeviceProcess.__init__ = watched\n"
            "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n    bench.cli.main()\n"
            "assert first == [True], ('numba was set up before the devices process started', first)\n")
    imported = imported_after(code, top_level=False, cwd=str(tmp_path))
    assert "bench.runner" in imported and "profiles.envelope" in imported  # it did run, and check the envelope
    # numba looks for scipy (its top level, a few ms); its BLAS, 0.3 s, stays out (bench/blas_probe.py)
    simulation = {"scipy.linalg", "profiles.waveforms", "sim_backend.engine", "sim_backend.virtual_bench"}
    assert imported & simulation == set()
    assert list(tmp_path.glob("*.mcap")), "the run wrote no log"


KERNEL = ("import numpy as np\nfrom profiles import waveforms\n"
          "waveforms.reference(0, np.zeros(waveforms.MAX_PARAMS), 0.0, np.zeros(4))\n")


def test_loading_a_kernel_under_the_cli_imports_neither_yaml_nor_cffi_and_scans_no_entry_points():
    """bench/numba_trim.py: what numba would import for a config file, cffi calls and extensions that are not
    there is kept out of its set-up, exactly as if the packages were absent; they still import afterwards."""
    code = ("import sys\nimport bench.cli\n" + KERNEL +
            "assert not {'yaml', 'cffi', 'pycparser'} & set(sys.modules), sorted(sys.modules)\n"
            "from numba.core import config, entrypoints\nfrom numba.core.typing import cffi_utils\n"
            "assert entrypoints._already_initialized and not cffi_utils.SUPPORTED and not config._HAVE_YAML\n"
            "from bench import numba_trim\nassert not [f for f in sys.meta_path if isinstance(f, numba_trim._Finder)]\n"
            "import yaml, cffi  # anything else that wants them has them\n")
    imported_after(code)


def test_a_numba_config_file_and_a_numba_extension_are_still_honoured(tmp_path):
    """With a .numba_config.yaml in the working folder numba reads it (with PyYAML); with a distribution that
    declares a numba_extensions entry point numba finds and runs it itself."""
    (tmp_path / ".numba_config.yaml").write_text("disable_performance_warnings: 1\n")
    info = tmp_path / "site" / "fake_ext-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-ext\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[numba_extensions]\ninit = fake_ext:init\n")
    (tmp_path / "site" / "fake_ext.py").write_text("CALLED = []\ndef init():\n    CALLED.append(1)\n")
    code = (f"import sys\nsys.path.insert(0, {str(tmp_path / 'site')!r})\nimport bench.cli\n" + KERNEL +
            "from numba.core import config\nimport fake_ext\n"
            "assert 'yaml' in sys.modules and config.DISABLE_PERFORMANCE_WARNINGS == 1\n"
            "assert fake_ext.CALLED == [1]\n")
    imported_after(code, cwd=str(tmp_path))
