"""Every module of bench/, drivers/, sim_backend/ and profiles/ is named in docs/ARCHITECTURE.md, in its layer's section.

    python scripts/architecture_check.py    # the modules missing, if any (exit 1)

A module is named when its path inside its package, without ``.py`` (``cli/run``, ``study/model``,
``mcaplog``), stands in backticks in the section ``### `PACKAGE/` ...``. Package ``__init__`` files are
not modules of their own here, but for ``bench/cli/__init__.py``, the command group.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bench", "drivers", "sim_backend", "profiles")


def modules(package: str) -> list[str]:
    out = []
    for f in sorted((ROOT / package).rglob("*.py")):
        name = f.relative_to(ROOT / package).with_suffix("").as_posix()
        if not name.endswith("__init__") or name == "cli/__init__":
            out.append(name)
    return out


def missing(doc: str) -> list[str]:
    """``package/module.py`` of every module the doc does not name in its package's section."""
    sections = dict(re.findall(r"^### `(\w+)/`[^\n]*\n(.*?)(?=^### |^## |\Z)", doc, re.S | re.M))
    out = []
    for package in PACKAGES:
        named = set(re.findall(r"`([\w/.*]+)`", sections.get(package, "")))
        out += [f"{package}/{name}.py" for name in modules(package) if name not in named]
    return out


def main() -> int:
    gone = missing((ROOT / "docs" / "ARCHITECTURE.md").read_text())
    total = sum(len(modules(p)) for p in PACKAGES)
    print(f"{total} modules; {len(gone)} not named in their layer's section of docs/ARCHITECTURE.md", *gone, sep="\n")
    return 1 if gone else 0


if __name__ == "__main__":
    sys.exit(main())
