"""The generated reference pages are current: scene keys and the import graph.

``docs/scene_keys.md`` and ``docs/architecture.md`` are written from the code by the
scripts in ``docs/tools/``; these tests regenerate them in memory and fail when the
committed page differs (rerun the script named in the message), when a scene key has no
meaning in its dataclass's docstring, or when modules import each other in a cycle.
"""

from __future__ import annotations

import ast
import re
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name):
    """A script of docs/tools/ as a module (registered, as its dataclasses need)."""
    spec = importlib.util.spec_from_file_location(f"docs_tools_{name}",
                                                  ROOT / "docs" / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


scene_keys = _tool("scene_keys")
dependency_graph = _tool("dependency_graph")


def test_scene_keys_page_is_current():
    text = scene_keys.render(scene_keys.read_keys())
    page = (ROOT / "docs" / "scene_keys.md").read_text(encoding="utf-8")
    assert page == text, f"docs/scene_keys.md is out of date: run {scene_keys.COMMAND}"


def test_every_key_the_parser_reads_is_on_the_page():
    keys = scene_keys.read_keys()
    found = {(k.section, k.key) for k in keys}
    for section, key in [("[cells]", "kn_N_per_mm"), ("[solver]", "rescue_tol_stall"),
                         ("[path]", "steps"), ("[mesh]", "file"), ("[[pressure]]", "follow"),
                         ("[[traction]]", "t_MPa"), ("[[probe]]", "x_mm")]:
        assert (section, key) in found, f"{section} {key} missing from {sorted(found)}"
    assert ("[[pressure]]", "t_MPa") not in found  # the edge loads' branches are told apart
    defaults = {(k.section, k.key): k.default for k in keys}
    assert defaults[("[cells]", "tol_eq")] == "1e-8", defaults[("[cells]", "tol_eq")]
    assert defaults[("[solver]", "utol")] == "`rtol`", defaults[("[solver]", "utol")]
    assert defaults[("[[pressure]]", "p_MPa")] == "required"


def test_a_key_without_a_meaning_stops_the_generator(monkeypatch):
    doc = scene_keys.scene.SolverSpec.__doc__
    monkeypatch.setattr(scene_keys.scene.SolverSpec, "__doc__",
                        doc.replace("    backtracks : int\n", "    no_such_field : int\n"))
    with pytest.raises(SystemExit, match=r"\[solver\] backtracks"):
        scene_keys.read_keys()


def test_architecture_page_is_current():
    text = dependency_graph.render(dependency_graph.read_modules(ROOT))
    page = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert page == text, f"docs/architecture.md is out of date: run {dependency_graph.COMMAND}"


def test_no_import_cycles_between_modules():
    modules = dependency_graph.read_modules(ROOT)
    found = dependency_graph.cycles(dependency_graph.module_graph(modules))
    assert found == [], f"import cycles: {found}"


def test_the_cycle_check_finds_a_cycle(tmp_path):
    pkg = tmp_path / "taichi_gem"
    (pkg / "a").mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""root."""\n')
    (pkg / "a" / "__init__.py").write_text('"""a."""\n')
    (pkg / "a" / "x.py").write_text("from taichi_gem.a import y\n")
    (pkg / "a" / "y.py").write_text("def f():\n    from taichi_gem.a.x import g\n")
    modules = dependency_graph.read_modules(tmp_path)
    assert dependency_graph.cycles(dependency_graph.module_graph(modules)) == [
        ["taichi_gem.a.x", "taichi_gem.a.y"]]
    with pytest.raises(SystemExit, match="a.x <-> a.y"):
        dependency_graph.render(modules)


def test_the_tools_import_no_taichi_module_they_describe():
    tree = ast.parse((ROOT / "docs" / "tools" / "dependency_graph.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any(str(m).startswith("taichi") for m in imported), imported


OUTPUT_FOLDERS = ("examples/out/",)  # written by the programs, not in the repository


def test_files_the_docs_cite_exist():
    """Every repository path a hand-written page names (``taichi_gem/...``, ``tests/...``,
    ``benchmarks/...``, ``examples/...``, ``docs/...``) exists; the generated pages quote
    the code's own docstrings and are checked above."""
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md"] + sorted(
        p for p in (ROOT / "docs").rglob("*.md")
        if p.name not in ("scene_keys.md", "architecture.md"))
    pattern = re.compile(r"(?<![\w/.-])((?:taichi_gem|tests|benchmarks|examples|docs)/[\w./-]*[\w/])")
    missing = []
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for m in pattern.finditer(text):
            glob = text[m.end():m.end() + 2].startswith("*") and text[m.end():m.end() + 2] != "**"
            if not (glob or m.group(1).startswith(OUTPUT_FOLDERS) or (ROOT / m.group(1)).exists()):
                missing.append(f"{page.relative_to(ROOT)}: {m.group(1)}")
    assert missing == [], "pages cite files that do not exist: " + "; ".join(missing)
