"""The packing reader under arbitrary input (property-based, ``hypothesis``).

Whatever the bytes of a file, ``read_packing`` returns a :class:`Packing` or raises the one
error type the command line turns into one line (:class:`PackingError`, a ``ValueError``),
never another exception. Inputs: arbitrary bytes, arbitrary text, and valid files mutated
line by line (a value replaced, a line dropped or doubled, a byte-order mark in front).
"""

import codecs

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_gem.packing.disks import Packing, PackingError, read_packing, write_packing

FAST = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

VALID = "# cell 4.0 3.0\n# seed 1\nx,y,r\n0.5,0.5,0.25\n1.5,0.5,0.25\n2.5,1.5,0.3\n"

# values a spreadsheet or a hand edit puts in a cell
ODD_VALUES = st.sampled_from(["", " ", "nan", "inf", "-inf", "1e999", "-0", "0", "-1", "abc",
                              "1,2", "0x10", "1_0", "\x00", "\ufeff", "#", "1e-320", "é", '"1"'])


def _outcome(path):
    """Read ``path``; a Packing or the one-line error, else the test fails with the type."""
    try:
        p = read_packing(path)
    except PackingError as exc:  # a ValueError: the CLI prints it as one line
        msg = str(exc)
        assert msg and "\n" not in msg, f"error is not one line: {msg!r}"
        return exc
    assert isinstance(p, Packing)
    assert np.all(np.isfinite(p.x)) and np.all(p.r > 0) and np.all(p.cell > 0), p
    return p


@FAST
@given(data=st.binary(max_size=400))
def test_arbitrary_bytes(tmp_path, data):
    f = tmp_path / "p.csv"
    f.write_bytes(data)
    assert isinstance(_outcome(f), (Packing, PackingError))


@FAST
@given(text=st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=300))
def test_arbitrary_text(tmp_path, text):
    f = tmp_path / "p.csv"
    f.write_text(text, encoding="utf-8")
    assert isinstance(_outcome(f), (Packing, PackingError))


@st.composite
def mutated(draw):
    """VALID with a few lines changed: a field replaced, a line dropped or repeated."""
    lines = VALID.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["field", "drop", "repeat", "junk", "sep"]))
        if kind == "field":
            sep = " " if lines[i].startswith("#") else ","
            parts = lines[i].split(sep)
            parts[draw(st.integers(0, len(parts) - 1))] = draw(ODD_VALUES)
            lines[i] = sep.join(parts)
        elif kind == "drop" and len(lines) > 1:
            del lines[i]
        elif kind == "repeat":
            lines.insert(i, lines[i])
        elif kind == "junk":
            lines.insert(i, draw(st.text(max_size=20)))
        else:
            lines[i] = lines[i].replace(",", draw(st.sampled_from([";", "\t", ", ", ",,"])))
    bom = draw(st.booleans())
    return ("\ufeff" if bom else "") + "\n".join(lines) + draw(st.sampled_from(["", "\n", "\r\n"]))


@FAST
@given(text=mutated())
def test_mutated_valid_files(tmp_path, text):
    f = tmp_path / "p.csv"
    f.write_text(text, encoding="utf-8", errors="surrogatepass")
    assert isinstance(_outcome(f), (Packing, PackingError))


def test_byte_order_mark_is_accepted(tmp_path):
    """Spreadsheets save CSV as UTF-8 with a byte-order mark: the same packing as without."""
    f, g = tmp_path / "bom.csv", tmp_path / "plain.csv"
    g.write_text(VALID)
    f.write_bytes(codecs.BOM_UTF8 + VALID.encode())
    a, b = read_packing(f), read_packing(g)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.cell, b.cell), (a.cell, b.cell)
    assert a.meta == b.meta, a.meta


def test_bom_before_the_header_of_a_file_without_cell_line(tmp_path):
    f = tmp_path / "bom.csv"
    f.write_bytes(codecs.BOM_UTF8 + b"x,y,r\n1,1,0.5\n")
    assert read_packing(f, cell=(4.0, 4.0)).n == 1


def test_text_that_is_not_utf8_names_the_file_and_line(tmp_path):
    f = tmp_path / "latin1.csv"
    f.write_bytes("# cell 4 4\n# sand Ølstykke\nx,y,r\n1,1,0.5\n".encode("latin-1"))
    with pytest.raises(PackingError, match=r"latin1\.csv:2: .*UTF-8"):
        read_packing(f)


def test_a_written_packing_reads_back_through_the_fuzzed_reader(tmp_path):
    """The writer's output is inside what the reader accepts (the fuzz's valid seed)."""
    p = read_packing(write_packing(tmp_path / "w.csv", Packing([[0.5, 0.5]], [0.25], [2, 2])))
    assert p.n == 1
