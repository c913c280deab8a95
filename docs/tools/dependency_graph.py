"""Write ``docs/architecture.md``: the subpackages of ``taichi_gem`` and their import graph.

Reads every module of ``taichi_gem/`` with :mod:`ast` (nothing is imported), collects the
imports of other ``taichi_gem`` modules (at module level and inside functions), and writes

* one row per subpackage: its modules and the first paragraph of its ``__init__.py``
  docstring;
* the subpackage-level import graph as a Mermaid diagram;
* one line per module: the modules it imports (those imported inside a function marked).

It refuses to write a graph with an import cycle between modules (a ``SystemExit`` naming
the cycle). ``tests/test_docs.py`` checks that the committed page is current.

Usage::

    python docs/tools/dependency_graph.py            # rewrite docs/architecture.md
    python docs/tools/dependency_graph.py --check    # exit 1 if it is out of date
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling generated_page
from generated_page import write_or_check  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "taichi_gem"
OUTPUT = ROOT / "docs" / "architecture.md"
COMMAND = "python docs/tools/dependency_graph.py"


@dataclass
class Module:
    """One module of the package: its dotted name, file, docstring and internal imports."""

    name: str
    path: Path
    is_package: bool
    doc: str
    top: set = field(default_factory=set)      # imported at module level
    inner: set = field(default_factory=set)    # imported only inside a function or class


def module_name(path: Path, src: Path) -> tuple[str, bool]:
    """Dotted name of the module in ``path`` (relative to the folder above the package)."""
    parts = list(path.relative_to(src).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts = parts[:-1]
    return ".".join(parts), is_package


def resolve(node: ast.ImportFrom, current: str, is_package: bool) -> str:
    """The absolute module name of a ``from X import ...`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = current.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imported_names(node, current: str, is_package: bool, known: set) -> set:
    """The package modules an import statement loads (a submodule where ``from P import m``
    names one, else the package or module itself)."""
    found = set()
    if isinstance(node, ast.Import):
        for alias in node.names:
            found.add(alias.name)
    else:
        base = resolve(node, current, is_package)
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            found.add(sub if sub in known else base)
    return {name for name in found if name == PACKAGE or name.startswith(PACKAGE + ".")}


def nearest_known(name: str, known: set) -> str:
    """``name`` or the closest enclosing module that exists (``a.b.c`` -> ``a.b``)."""
    while name not in known and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def read_modules(src: Path) -> dict:
    """Every module under ``src/taichi_gem`` with its internal imports, by dotted name."""
    paths = sorted((src / PACKAGE).rglob("*.py"))
    names = {module_name(p, src)[0] for p in paths}
    modules = {}
    for path in paths:
        name, is_package = module_name(path, src)
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        mod = Module(name, path, is_package, ast.get_docstring(tree) or "")
        top_level = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            targets = {nearest_known(t, names) for t in imported_names(node, name, is_package, names)}
            targets.discard(name)
            (mod.top if id(node) in top_level else mod.inner).update(targets)
        mod.inner -= mod.top
        modules[name] = mod
    return modules


def subpackage(name: str) -> str:
    """The subpackage a module belongs to (``taichi_gem.cell.kernels.x`` -> ``cell``);
    the package's own ``__init__`` is ``taichi_gem``."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else PACKAGE


def cycles(graph: dict) -> list:
    """The strongly connected components with more than one node (Tarjan), sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def module_graph(modules: dict) -> dict:
    """Module -> the package modules it imports (module level and inside functions)."""
    return {name: m.top | m.inner for name, m in modules.items()}


def subpackage_graph(modules: dict) -> dict:
    """Subpackage -> {other subpackage: number of module-to-module imports}."""
    graph = {}
    for name, mod in modules.items():
        src = subpackage(name)
        graph.setdefault(src, {})
        for target in mod.top | mod.inner:
            dst = subpackage(target)
            if dst != src and dst != PACKAGE:
                graph[src][dst] = graph[src].get(dst, 0) + 1
    return graph


def first_paragraph(doc: str) -> str:
    """The first paragraph of a docstring, on one line, reST literals and roles as Markdown
    code spans."""
    text = " ".join(doc.strip().split("\n\n")[0].split())
    return re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text).replace("``", "`")


def short(name: str) -> str:
    """A module name without the package prefix (``taichi_gem.cell.batch`` -> ``cell.batch``)."""
    return name[len(PACKAGE) + 1:] if name.startswith(PACKAGE + ".") else name


def render(modules: dict) -> str:
    """The text of ``docs/architecture.md``."""
    found = cycles(module_graph(modules))
    if found:
        raise SystemExit("import cycles between modules: "
                         + "; ".join(" <-> ".join(short(n) for n in c) for c in found))
    subs = subpackage_graph(modules)
    order = sorted(subs, key=lambda s: (s != PACKAGE, s))
    lines = [
        "# Architecture: subpackages and their imports",
        "",
        f"Generated from the imports of `{PACKAGE}/` by `{COMMAND}`",
        "(it reads the code with `ast` and imports nothing); `tests/test_docs.py` fails when",
        "this page is out of date or two modules import each other, directly or round a loop.",
        "Do not edit it by hand: rerun the command.",
        "",
        "## Subpackages",
        "",
        "| subpackage | modules | what it holds (its `__init__.py` docstring) |",
        "|---|---|---|",
    ]
    for sub in order:
        members = sorted(n for n in modules if subpackage(n) == sub)
        pkg = modules.get(PACKAGE if sub == PACKAGE else f"{PACKAGE}.{sub}")
        names = ", ".join(f"`{short(n).split('.', 1)[1] if '.' in short(n) else short(n)}`"
                          for n in members if not modules[n].is_package or n != pkg.name)
        where = f"`{PACKAGE}/`" if sub == PACKAGE else f"`{sub}/`"
        lines.append(f"| {where} | {names or '—'} | {first_paragraph(pkg.doc) if pkg else ''} |")
    lines += [
        "",
        "## Which subpackage imports which",
        "",
        "An arrow A --> B: a module of A imports a module of B (the label counts such",
        "module-to-module imports, those inside functions included).",
        "",
        "```mermaid",
        "graph TD",
    ]
    for sub in order:
        lines.append(f"    {sub}[{sub}]")
    for sub in order:
        for dst, n in sorted(subs[sub].items()):
            lines.append(f"    {sub} -->|{n}| {dst}")
    lines += ["```", ""]
    sub_cycles = cycles({s: set(d) for s, d in subs.items()})
    if sub_cycles:
        lines.append("Subpackages that import each other (directly or round a loop): "
                     + "; ".join(", ".join(f"`{s}`" for s in c) for c in sub_cycles)
                     + ". No two *modules* import each other in a cycle.")
    else:
        lines.append("No two subpackages import each other, directly or round a loop, and no "
                     "two modules either.")
    lines += [
        "",
        "## Modules",
        "",
        "Each module and the package modules it imports; *(in a function)* marks imports",
        "made only inside a function (to keep a heavy dependency out of start-up).",
        "",
    ]
    for sub in order:
        lines.append(f"### `{sub}`" if sub != PACKAGE else f"### `{PACKAGE}`")
        lines.append("")
        for name in sorted(n for n in modules if subpackage(n) == sub):
            mod = modules[name]
            deps = [f"`{short(t)}`" for t in sorted(mod.top)]
            deps += [f"`{short(t)}` *(in a function)*" for t in sorted(mod.inner)]
            summary = first_paragraph(mod.doc).split(". ")[0].rstrip(".")
            head = f"- `{short(name)}`" + (f": {summary}." if summary else "")
            lines.append(head + (f" Imports {', '.join(deps)}." if deps else ""))
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="exit 1 if docs/architecture.md is out of date")
    parser.add_argument("--src", type=Path, default=ROOT,
                        help="the folder that holds taichi_gem/ (default: this checkout)")
    args = parser.parse_args(argv)
    text = render(read_modules(args.src))
    return write_or_check(OUTPUT, text, args.check, ROOT, COMMAND)


if __name__ == "__main__":
    sys.exit(main())
