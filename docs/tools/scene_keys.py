"""Write ``docs/scene_keys.md``: every key of a scene file, read from the code that parses it.

:mod:`taichi_gem.io.scene` reads each table of a scene in one function (``_run``,
``_cells``, ...) through calls like ``t.get("kn_N_per_mm", "float", 50.0, "N/mm", *_pos)``:
key, kind, default, unit and check. This script finds those calls with :mod:`ast` in the
module's source, evaluates their constant arguments in the module's namespace, and takes
each key's meaning from the ``Attributes`` section of the docstring of the dataclass the
function returns (``-> CellSpec``). So a key, its default, unit or limit changes here when
it changes in the parser, and a key without a meaning stops the script.

Two checks against the parser itself: a minimal scene is parsed and every default found
here must be the value the parser gives a key left out; and every key found here must be
a field of its dataclass.

Usage::

    python docs/tools/scene_keys.py            # rewrite docs/scene_keys.md
    python docs/tools/scene_keys.py --check    # exit 1 if it is out of date
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling generated_page
from generated_page import write_or_check  # noqa: E402

from taichi_gem.io import scene

ROOT = Path(__file__).resolve().parents[2]
OUTPUT = ROOT / "docs" / "scene_keys.md"
COMMAND = "python docs/tools/scene_keys.py"

KINDS = {  # the reader's kinds (scene._coerce) as TOML types
    "float": "number",
    "int": "integer",
    "str": "string",
    "bool": "boolean",
    "strs": "array of strings",
    "floats": "array of numbers",
    "floats2": "array of 2 numbers",
}

# a minimal scene: the required keys only, so that every other key takes its default
MINIMAL = {
    "mesh": {"kind": "rectangle", "width_mm": 1.0, "height_mm": 2.0, "nx": 1, "ny": 2},
    "cells": {"packing": "default"},
    "path": {"waypoints": [1.0], "steps": 1},
    "displacement": [{"set": "bottom", "component": "y"}],
}


@dataclass
class Key:
    """One key of one table, as the parser reads it."""

    section: str
    intro: str        # what the table is: its dataclass's docstring before the Attributes
    key: str
    kind: str
    default: str      # as shown in the table
    value: object     # the default as a Python value, ... when required or not a constant
    unit: str
    limit: str
    meaning: str = ""


class Unknown(Exception):
    """An argument that is not a constant of the module (a local variable, say)."""


def evaluate(node):
    """The value of an argument expression in :mod:`taichi_gem.io.scene`'s namespace."""
    try:
        return eval(compile(ast.Expression(node), "<scene>", "eval"), vars(scene))  # noqa: S307
    except NameError as exc:
        raise Unknown(ast.unparse(node)) from exc


def toml(value) -> str:
    """A default as it would be written in a scene file."""
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml(v) for v in value) + "]"
    if isinstance(value, float):
        return re.sub(r"e([+-])0(\d)", r"e\1\2", f"{value:g}")
    return str(value)


def limit_of(check_args) -> str:
    """The limit a key must satisfy, from its ``problem`` text (``"must be > 0"``)."""
    for node in check_args:
        try:
            value = evaluate(node)
        except Unknown:
            continue
        problem = value[1] if isinstance(value, tuple) else value
        if isinstance(problem, str):
            return re.sub(r"^(\w+ )*?must (be |lie )?", "", problem)
    return ""


def read_get(call: ast.Call, section: str) -> Key | None:
    """A key from ``t.get(key, kind, default, unit, *check)`` or ``_choice(t, key, options,
    default)``; None for any other call."""
    func = call.func
    kw = {k.arg: k.value for k in call.keywords if k.arg}
    args = [a for a in call.args if not isinstance(a, ast.Starred)]
    starred = [a.value for a in call.args if isinstance(a, ast.Starred)]
    if isinstance(func, ast.Attribute) and func.attr == "get" and isinstance(func.value, ast.Name):
        if not (args and isinstance(args[0], ast.Constant) and isinstance(args[0].value, str)):
            return None
        key, kind = args[0].value, evaluate(args[1])
        default = args[2] if len(args) > 2 else kw.get("default")
        unit = args[3] if len(args) > 3 else kw.get("unit")
        limit = limit_of(starred + [kw["problem"]] if "problem" in kw else starred)
        return make_key(section, key, KINDS[kind], default, unit, limit)
    if isinstance(func, ast.Name) and func.id == "_choice":
        key, options = evaluate(args[1]), evaluate(args[2])
        default = args[3] if len(args) > 3 else kw.get("default")
        kind = "string: " + ", ".join(f'"{o}"' for o in options)
        return make_key(section, key, kind, default, None, "")
    return None


def make_key(section, key, kind, default_node, unit_node, limit) -> Key:
    if default_node is None or (isinstance(default_node, ast.Constant)
                                and default_node.value is Ellipsis):
        default, value = "required", ...
    else:
        try:
            value = evaluate(default_node)
            default = toml(value)
        except Unknown as exc:
            value, default = ..., f"`{exc}`"
    unit = evaluate(unit_node) if unit_node is not None else ""
    return Key(section, "", key, kind, default, value, unit, limit)


def read_data_get(call: ast.Call, section: str) -> Key | None:
    """A key read straight from the table, ``t.data.get(key, default)`` (``[path] steps``)."""
    func = call.func
    if (isinstance(func, ast.Attribute) and func.attr == "get"
            and isinstance(func.value, ast.Attribute) and func.value.attr == "data"
            and call.args and isinstance(call.args[0], ast.Constant)):
        default = call.args[1] if len(call.args) > 1 else None
        return make_key(section, call.args[0].value, "", default, None, "")
    return None


def branch_keys(body, section: str, env: dict) -> list:
    """The keys read in a function body, following only the branches of ``if kind == ...``
    that ``env`` selects (the edge loads share one reader)."""
    keys = []
    for stmt in body:
        if isinstance(stmt, ast.If) and selects(stmt.test, env) is not None:
            keys += branch_keys(stmt.body if selects(stmt.test, env) else stmt.orelse,
                                section, env)
            continue
        calls = sorted((n for n in ast.walk(stmt) if isinstance(n, ast.Call)),
                       key=lambda n: (n.lineno, n.col_offset))
        for node in calls:
            key = read_get(node, section) or read_data_get(node, section)
            if key is not None and all(k.key != key.key for k in keys):
                keys.append(key)
    return keys


def selects(test, env: dict):
    """True/False for a test ``NAME == "literal"`` on a name in ``env``, else None."""
    if (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name)
            and test.left.id in env and len(test.ops) == 1 and isinstance(test.ops[0], ast.Eq)
            and isinstance(test.comparators[0], ast.Constant)):
        return env[test.left.id] == test.comparators[0].value
    return None


def table_name(func: ast.FunctionDef):
    """The table a reader function opens (``_Table(source, "run", data)``), else None."""
    for node in ast.walk(func):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id == "_Table" and len(node.args) > 1
                and isinstance(node.args[1], ast.Constant)):
            return node.args[1].value
    return None


def tables() -> list:
    """(section, reader function name, env, dataclass) of every table, in the order
    :func:`taichi_gem.io.scene.parse_scene` reads them."""
    tree = ast.parse(inspect.getsource(scene))
    funcs = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}
    out = []
    calls = sorted((n for n in ast.walk(funcs["parse_scene"])
                    if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)),
                   key=lambda n: (n.lineno, n.col_offset))
    for node in calls:
        name = node.func.id
        if name in funcs and table_name(funcs[name]) is not None:
            out.append((f"[{table_name(funcs[name])}]", funcs[name], {}))
        elif name == "_sets":
            section, build = evaluate(node.args[1]), node.args[3]
            if isinstance(build, ast.Name):
                out.append((f"[[{section}]]", funcs[build.id], {}))
            else:  # _edge_load("pressure"): the inner reader with kind bound
                outer = funcs[build.func.id]
                inner = next(n for n in outer.body if isinstance(n, ast.FunctionDef))
                param = outer.args.args[0].arg
                out.append((f"[[{section}]]", inner, {param: evaluate(build.args[0])}))
    seen, tables_ = set(), []
    for section, func, env in out:
        if section not in seen:
            seen.add(section)
            cls = getattr(scene, ast.unparse(func.returns))
            tables_.append((section, func, env, cls))
    return tables_


def attribute_docs(cls) -> dict:
    """``name -> meaning`` from the ``Attributes`` section of a numpydoc docstring."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    match = re.search(r"^Attributes\n-+\n(.*?)(?=^\S[^\n]*\n-+\n|\Z)", doc, re.M | re.S)
    out, names, text = {}, None, []

    def flush():
        if names:
            for n in names:
                out[n] = " ".join(" ".join(text).split())

    for line in (match.group(1) if match else "").splitlines():
        if line and not line.startswith(" "):
            flush()
            names, text = [n.strip() for n in line.split(":")[0].split(",")], []
        elif names is not None:
            text.append(line.strip())
    flush()
    return out


def attribute_types(cls) -> dict:
    """``name -> type`` from the ``name : type`` lines of the ``Attributes`` section."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    out = {}
    for line in doc.splitlines():
        m = re.match(r"^([a-z_0-9, ]+) : (.+)$", line)
        if m:
            for n in m.group(1).split(","):
                out[n.strip()] = m.group(2).strip()
    return out


def read_keys() -> list:
    """Every key of every table, with its meaning; raises SystemExit on a key without one."""
    keys, missing = [], []
    for section, func, env, cls in tables():
        meanings, types = attribute_docs(cls), attribute_types(cls)
        fields = {f.name for f in dataclasses.fields(cls)}
        intro = " ".join(inspect.cleandoc(cls.__doc__ or "").split("Attributes\n")[0].split())
        for key in branch_keys(func.body, section, env):
            key.intro = intro
            if key.key not in fields:
                raise SystemExit(f"{section} {key.key}: read by the parser but not a field of "
                                 f"{cls.__name__}")
            key.meaning = meanings.get(key.key, "")
            if not key.kind:
                key.kind = types.get(key.key, "")
            if not key.meaning:
                missing.append(f"{section} {key.key} ({cls.__name__})")
            keys.append(key)
    if missing:
        raise SystemExit("scene keys without a meaning in their dataclass's Attributes "
                         "docstring (taichi_gem/io/scene.py): " + ", ".join(missing))
    check_defaults(keys)
    return keys


def check_defaults(keys) -> None:
    """Every constant default found in the code is what the parser gives a key left out."""
    parsed = scene.parse_scene(MINIMAL, "<minimal>", ROOT)
    specs = {"[run]": parsed.run, "[mesh]": parsed.mesh, "[cells]": parsed.cells,
             "[solver]": parsed.solver, "[path]": parsed.path,
             "[[displacement]]": parsed.displacements[0]}
    given = {(f"[{t}]", k) for t, v in MINIMAL.items() if isinstance(v, dict) for k in v}
    given |= {(f"[[{t}]]", k) for t, v in MINIMAL.items() if isinstance(v, list) for k in v[0]}
    for key in keys:
        spec = specs.get(key.section)
        if spec is None or key.value is ... or (key.section, key.key) in given:
            continue
        got = getattr(spec, key.key)
        if got != key.value and not (key.value == () and got == ()):
            raise SystemExit(f"{key.section} {key.key}: the code reads default {key.value!r} "
                             f"but the parser gave {got!r}: this script misreads it")


def cell(text: str) -> str:
    """A table cell: reST literals as Markdown ones, pipes escaped."""
    return prose(text).replace("|", "\\|")


def prose(text: str) -> str:
    """Docstring text as Markdown: reST literals and roles as code spans."""
    return re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text).replace("``", "`").strip()


def render(keys) -> str:
    """The text of ``docs/scene_keys.md``."""
    lines = [
        "# Scene keys",
        "",
        "Every key of a scene file (`taichi-gem run SCENE.toml`), generated by",
        f"`{COMMAND}` from the code that reads them (`taichi_gem/io/scene.py`:",
        "the key, its type, default, unit and limit from the parser's calls; the meaning from",
        "the docstring of the dataclass each table becomes). `tests/test_docs.py` fails when",
        "this page is out of date. Do not edit it by hand: change the parser or its",
        "docstrings and rerun the command. How a run uses the keys: docs/fe2.md; examples:",
        "`examples/*.toml`, `taichi_gem/data/scenes/*.toml`.",
        "",
        "Units are in the key names (`_mm`, `_MPa`, `_N_per_mm`, `_deg`). A key not listed is an",
        "error, and so is a value of the wrong type or outside its limit: one line naming the",
        "file, table, key, value and unit. Relative file names are taken from the scene's",
        "folder. `[mesh]`, `[cells]`, `[path]` and at least one `[[displacement]]` are required;",
        "the other tables are optional, `[[...]]` tables may repeat.",
    ]
    section = last_intro = None
    for key in keys:
        if key.section != section:
            section = key.section
            intro = prose(key.intro) if key.intro != last_intro else "As above."
            last_intro = key.intro
            lines += ["", f"## `{section}`", "", intro, "",
                      "| key | type | default | unit | limit | meaning |",
                      "|---|---|---|---|---|---|"]
        lines.append("| " + " | ".join(cell(x) for x in (
            f"`{key.key}`", key.kind, key.default, key.unit, key.limit, key.meaning)) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="exit 1 if docs/scene_keys.md is out of date")
    args = parser.parse_args(argv)
    text = render(read_keys())
    return write_or_check(OUTPUT, text, args.check, ROOT, COMMAND)


if __name__ == "__main__":
    sys.exit(main())
