"""docs/ARCHITECTURE.md names every module in its layer (scripts/architecture_check.py), and the check sees a gap."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _check():
    spec = importlib.util.spec_from_file_location("architecture_check", ROOT / "scripts" / "architecture_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_module_is_named_in_its_layer():
    check = _check()
    assert check.missing((ROOT / "docs" / "ARCHITECTURE.md").read_text()) == [], "add a row to docs/ARCHITECTURE.md"


def test_a_module_left_out_or_named_in_the_wrong_layer_is_found():
    check = _check()
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    assert "bench/mcaplog.py" in check.missing(doc.replace("| `mcaplog` |", "| parser |"))
    # named only under drivers/: still missing from bench/
    moved = doc.replace("| `recorder` |", "| rec |").replace("| `resources` |", "| `resources`, `recorder` |")
    assert check.missing(moved) == ["bench/recorder.py"]
