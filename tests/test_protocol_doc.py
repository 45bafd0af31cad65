"""docs/protocol.md stays true: its generated reference matches the DBC, and its worked example the code."""

import importlib.util
import re
from pathlib import Path

from drivers import catalogue
from drivers.framing import encode_frame

ROOT = Path(__file__).resolve().parent.parent


def _generator():
    spec = importlib.util.spec_from_file_location("protocol_doc", ROOT / "scripts" / "protocol_doc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_generated_reference_is_current():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    assert _generator().updated(doc) == doc, "run: python scripts/protocol_doc.py"


def test_every_message_is_documented():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    for m in catalogue.database().messages:
        assert f"`{m.name}`" in doc


def test_the_serial_example_is_what_the_code_sends():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    line = re.search(r"on the line `([0-9A-F ]+)`", doc).group(1)
    assert encode_frame(0x020, bytes([5, 3])) == bytes.fromhex(line)


def test_the_bus_budget_is_within_70_percent():
    gen = _generator()
    text = "\n".join(gen.budget_section(catalogue.database()))
    shares = [float(x) for x in re.findall(r"= ([0-9.]+) %", text)]
    assert len(shares) == 3 and max(shares) <= 70.0
