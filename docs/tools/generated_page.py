"""Write a generated docs page, or check that it is current (the docs/tools scripts)."""

from __future__ import annotations

import sys
from pathlib import Path


def write_or_check(output: Path, text: str, check: bool, root: Path, command: str) -> int:
    """Write ``text`` to ``output``; with ``check``, write nothing and return 1 (with a line
    naming ``command``) when the page differs from ``text``. Returns the exit status."""
    name = output.relative_to(root)
    if check:
        current = output.read_text(encoding="utf-8") if output.exists() else ""
        if current != text:
            print(f"{name} is out of date: run {command}", file=sys.stderr)
            return 1
        return 0
    output.write_text(text, encoding="utf-8")
    print(f"wrote {name}")
    return 0
