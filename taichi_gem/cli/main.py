"""The ``taichi-gem`` command: subcommands, each in its own module (``taichi_gem.cli.run``, ...).

Every subcommand takes ``--arch``; user errors print one line ``taichi-gem: error: ...``
to stderr and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from taichi_gem.cli.outputs import check_output_file, check_output_folder
from taichi_gem.runtime import backend

# name -> module; each module defines add_arguments(parser) and run(args) -> int
COMMANDS = {
    "rve": "taichi_gem.cli.rve",
    "pack": "taichi_gem.cli.pack",
    "run": "taichi_gem.cli.run",
    "plot": "taichi_gem.cli.plot",
    "example": "taichi_gem.cli.example",
}


# options that name what a command writes, checked before its work starts (a file that is
# a folder, a folder that is a file, would otherwise be found after the computation)
OUTPUT_FILES = {"rve": ("out", "tangent"), "pack": ("out",)}
OUTPUT_FOLDERS = {"run": ("out",), "example": ("out",)}


class UserError(Exception):
    """An error in the user's input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own contract)
        self.exit(2, f"taichi-gem {self.prog.split()[-1]}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="taichi-gem", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0])
        p.add_argument(
            "--arch", default=None, choices=["cpu", "cuda", "vulkan", "metal", "gpu"],
            help="Taichi backend (default cpu, or the one this process already runs)",
        )
        p.add_argument(
            "--precision", default=None, choices=["float64", "float32"],
            help="float precision of the cell kernels (default float64, or the one this "
                 "process already runs)",
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


VECTOR_OPTIONS = ("--strain",)  # options whose value may start with a minus sign


def _glue_negative_values(argv):
    """``--strain -1,0,0`` -> ``--strain=-1,0,0``: argparse would read a value that starts
    with '-' and is not a plain number as an option."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if a in VECTOR_OPTIONS and len(nxt) > 1 and nxt[0] == "-" and (nxt[1].isdigit()
                                                                         or nxt[1] == "."):
            out.append(f"{a}={nxt}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def fill_backend_defaults(args) -> None:
    """``--arch`` / ``--precision`` not given: the backend this process already runs (a
    script or test that called ``taichi_gem.init`` and then ``main``), else cpu / float64."""
    rt = backend.current_runtime()
    if args.arch is None:
        args.arch = rt.arch if rt is not None else "cpu"
    if args.precision is None:
        args.precision = rt.precision if rt is not None else "float64"


def check_outputs(args) -> None:
    """One line, before the work, for an output file that is a folder (or under a file) or
    an output folder that is a file (:data:`OUTPUT_FILES`, :data:`OUTPUT_FOLDERS`;
    :mod:`taichi_gem.cli.outputs`)."""
    for dest in OUTPUT_FILES.get(args.command, ()):
        if getattr(args, dest, None):
            check_output_file(f"--{dest}", getattr(args, dest))
    for dest in OUTPUT_FOLDERS.get(args.command, ()):
        if getattr(args, dest, None):
            check_output_folder(f"--{dest}", getattr(args, dest))


def check_backend(args) -> None:
    """Before the work: a backend that is not here is a one-line error (naming what is);
    ``--arch gpu`` says on stderr which GPU backend it runs on."""
    concrete = backend.resolve_arch(args.arch, args.precision)
    if args.arch == "gpu":
        print(f"taichi-gem {args.command}: --arch gpu: running on {concrete}", file=sys.stderr)


def main(argv=None) -> int:
    """Entry point of the ``taichi-gem`` console script."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(_glue_negative_values(argv))
    fill_backend_defaults(args)
    try:
        check_outputs(args)
        check_backend(args)
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("taichi-gem: interrupted", file=sys.stderr)
        return 130
    except (UserError, ValueError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"taichi-gem {args.command}: error: {msg}", file=sys.stderr)
        return 2

