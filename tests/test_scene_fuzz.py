"""Property-based tests of the scene reader (taichi_gem.io.scene): whatever a scene file
holds, reading it gives a Scene or a one-line ValueError, never another exception."""

import copy
import json
import tomllib

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_gem.io.scene import Scene, load_scene, parse_scene

from test_fe2_io import TINY

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])

VALID = tomllib.loads(TINY)
TABLES = ("run", "mesh", "cells", "solver", "path", "displacement", "pressure", "traction",
          "cell_traction", "probe", "nonsense")
KEYS = sorted({k for v in VALID.values() for d in (v if isinstance(v, list) else [v])
               for k in d} | {"file", "waypoints", "steps", "unload", "cell_mm", "packing",
                              "render_steps", "x_mm", "name", "zero_load_tol", "bonds"})

# short texts that favour what breaks messages and paths: newlines, quotes, NULs, dots
odd_text = st.text(st.sampled_from("ab_-. /\n\r\t\"'\\\u00e9\x00#=[]"), max_size=6)
keys = st.sampled_from(KEYS) | odd_text

toml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10 ** 20, 10 ** 20)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12) | odd_text
    | st.sampled_from(["default", "hexagonal", "gmsh", "rectangle", "x", "y", "path",
                       "constant", "initial", "..", "/", "nul\x00"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3),
    max_leaves=8)


def _one_line_or_scene(read):
    """Call ``read``; returns the Scene, or the message of the ValueError it raised (any
    other exception fails the test)."""
    try:
        return read()
    except ValueError as exc:
        return str(exc)


def _is_scene_or_one_line(out) -> bool:
    """The property: a Scene, or a non-empty message of one line."""
    if isinstance(out, str):
        return bool(out) and "\n" not in out and "\r" not in out
    return isinstance(out, Scene)


def _toml_literal(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)  # inf, -inf and nan are TOML too
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string: the same escapes
    if isinstance(v, list):
        return "[" + ", ".join(_toml_literal(x) for x in v if x is not None) + "]"
    return "{}" if v is None else "{ " + ", ".join(
        f"{_toml_literal(k)} = {_toml_literal(x)}" for k, x in v.items() if x is not None) + " }"


line = st.one_of(
    st.tuples(keys, toml_values).map(lambda kv: f"{_toml_literal(kv[0])} = "
                                        f"{_toml_literal(kv[1])}"),
    st.tuples(st.sampled_from(KEYS), toml_values).map(lambda kv: f"{kv[0]} = "
                                                      f"{_toml_literal(kv[1])}"),
    st.sampled_from(TABLES).map(lambda t: f"[{t}]"),
    st.sampled_from(TABLES).map(lambda t: f"[[{t}]]"),
    st.text(max_size=30),
)


@SETTINGS
@given(st.lists(line, max_size=25), st.booleans())
def test_toml_ish_text_reads_to_a_scene_or_one_line(tmp_path, lines, bom):
    path = tmp_path / "fuzz.toml"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + "\n".join(lines).encode("utf-8",
                                                                                 "surrogatepass"))
    out = _one_line_or_scene(lambda: load_scene(path))
    assert _is_scene_or_one_line(out), repr(out)


@SETTINGS
@given(st.binary(max_size=400))
def test_arbitrary_bytes_read_to_a_scene_or_one_line(tmp_path, data):
    path = tmp_path / "bytes.toml"
    path.write_bytes(data)
    out = _one_line_or_scene(lambda: load_scene(path))
    assert _is_scene_or_one_line(out), repr(out)


def _mutated(data, where, action, value, new_key):
    """The valid scene with one table entry (``where`` picks it) deleted, replaced by
    ``value``, or joined by the key ``new_key``; or a whole table replaced."""
    data = copy.deepcopy(data)
    tables = sorted(data)
    name = tables[where % len(tables)]
    table = data[name]
    if isinstance(table, list):
        table = table[where % len(table)] if table else {}
    if action == "table" or not isinstance(table, dict) or not table:
        data[name] = value
        return data
    key = sorted(table)[where % len(table)]
    if action == "delete":
        del table[key]
    elif action == "replace":
        table[key] = value
    else:
        table[new_key] = value
    return data


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, 10 ** 6), st.sampled_from(
    ["delete", "replace", "add", "table"]), toml_values, keys), min_size=1, max_size=4))
def test_mutated_valid_scenes_parse_to_a_scene_or_one_line(tmp_path, edits):
    data = VALID
    for where, action, value, new_key in edits:
        data = _mutated(data, where, action, value, new_key)
    out = _one_line_or_scene(lambda: parse_scene(data, "fuzz.toml", tmp_path))
    assert _is_scene_or_one_line(out), repr(out)


def test_the_unmutated_scene_parses():
    assert isinstance(parse_scene(copy.deepcopy(VALID), "tiny.toml"), Scene)
