"""Checks of output-file flags before a command does its work."""

from __future__ import annotations

from pathlib import Path


def check_output_file(flag: str, out) -> None:
    """Refuse an output file that cannot be written: a folder, or a file where one of its
    folders must be (one-line ValueError naming the flag)."""
    path = Path(out)
    if path.is_dir():
        raise ValueError(f"{flag} {out} is a folder; give a file name")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{flag} {out}: {parent} is a file, not a folder")
