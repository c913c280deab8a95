"""Checks of the output flags before a command does its work (one-line errors)."""

from __future__ import annotations

from pathlib import Path


def check_output_file(flag: str, out) -> None:
    """Refuse an output file that cannot be written: a folder, or a file where one of its
    folders must be (one-line ValueError naming the flag)."""
    path = Path(out)
    if path.is_dir():
        raise ValueError(f"{flag} {out}: is a folder; give the file to write")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{flag} {out}: {parent} is a file, not a folder")


def check_output_folder(flag: str, out) -> None:
    """Refuse an output folder that is a file (one-line ValueError naming the flag)."""
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"{flag} {out}: is a file; give the folder to write into")
