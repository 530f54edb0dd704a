"""The numba dump parser against Python's float() (correctly rounded) and the np.loadtxt path."""
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fem_strain import ReadError, read_snapshot
from fem_strain.io import _text
from fem_strain.io._fastdump import _EXACT10, _POW10, parse_table, parse_table_kernel


class _Reader:
    source = "test"

    def error(self, message, lineno=None):
        return ReadError(f"test, line {lineno}: {message}")


def _owner(a):
    """The array whose memory ``a`` views (itself if it owns it)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a


def _bits(a):
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def _tokens(rng, n):
    mag = rng.standard_normal(n) * 10.0 ** rng.integers(-300, 300, n)
    unit = rng.random(n)
    special = [0.0, -0.0, 1.0, -1.0, 5e-324, 2.2250738585072014e-308, 2.225073858507201e-308,
               1.7976931348623157e308, 9007199254740993.0, 0.1, 0.30000000000000004, 1e23, 8.589973e9]
    vals = np.concatenate([mag, unit, special])
    toks = [repr(v) for v in vals.tolist()]
    toks += ["%g" % v for v in vals[:200].tolist()]
    toks += ["%.17e" % v for v in vals[:200].tolist()]
    toks += ["%.25e" % v for v in vals[:50].tolist()]  # > 19 digits: Python path
    toks += ["%.20f" % v for v in unit[:50].tolist()]
    toks += ["+1.5", "-.5", "5.", "007", "1E+05", "1e-05", "0.000123456789012345678", "00000000000000000001"]
    return toks


def test_bit_exact_against_python_float():
    rng = np.random.default_rng(7)
    toks = _tokens(rng, 20000)
    ncols = 3
    toks = toks[: len(toks) // ncols * ncols]
    block = ("\n".join(" ".join(toks[i:i + ncols]) for i in range(0, len(toks), ncols)) + "\n").encode()
    table = parse_table(block, len(toks) // ncols, ncols, _Reader(), 1, "a b c")
    want = np.array([float(t) for t in toks])
    assert np.array_equal(_bits(table.ravel()), _bits(want))


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from(["r", "g", "g17", "g8", "e17", "e12", "f"]))
def test_any_float_text_round_trips(v, fmt):
    # g8: LAMMPS's own dump format ("%g" with 8 digits: dump_modify format float %.8g)
    text = {"r": repr(v), "g": "%g" % v, "g17": "%.17g" % v, "g8": "%.8g" % v, "e17": "%.17e" % v,
            "e12": "%.12e" % v, "f": "%.6f" % v}[fmt]
    got = parse_table((text + " 1\n").encode(), 1, 2, _Reader(), 1, "a b")
    assert _bits(got[0, 0]) == _bits(float(text))


def test_kernel_handles_the_common_tokens_itself():
    """repr and %g tokens of DEM-like values never reach the Python fallback (slow, not wrong).

    (Eisel-Lemire gives up on some decimals that are exactly a float with many digits,
    e.g. 213782435809057.75; those lines take the Python path.)"""
    rng = np.random.default_rng(1)
    vals = rng.standard_normal(3000) * 10.0 ** rng.integers(-20, 5, 3000)
    block = ("\n".join(f"{v!r} {v:g}" for v in vals.tolist()) + "\n").encode()
    buf = np.frombuffer(block, dtype=np.uint8)
    _, _, status, nlines = parse_table_kernel(buf, 3000, np.zeros(2, dtype=np.int64), 4, _POW10, _EXACT10)
    assert nlines == 3000 and (status == 0).all()


def test_odd_tokens_go_through_python_path():
    block = b"1 nan 2\n3 -inf 4.5\n5 Infinity 1.00000000000000000000000001\n1e-400 1e400 0x10\n"
    with pytest.raises(ReadError):  # 0x10 is not a decimal number for np.loadtxt either
        _text.parse_block(block, 4, 3, _Reader(), 1, None, "a b c")
    block = block.replace(b"0x10", b"16")
    want = _text.parse_block(block, 4, 3, _Reader(), 1, None, "a b c")
    got = parse_table(block, 4, 3, _Reader(), 1, "a b c")
    assert np.array_equal(_bits(got), _bits(want))
    assert np.isnan(got[0, 1]) and got[1, 1] == -np.inf and got[3, 0] == 0.0 and got[3, 1] == np.inf


@pytest.mark.parametrize("bad, line, pattern", [
    (b"1 2 3\n4 5\n6 7 8\n", 11, "expected 3 columns"),
    (b"1 2 3\n4 5 6 7\n6 7 8\n", 11, "expected 3 columns"),
    (b"1 2 3\n4 5 x\n6 7 8\n", 11, "column 3: expected a number"),
    (b"1 2 3\n4 5 1.5.2\n6 7 8\n", 11, "column 3: expected a number"),
    (b"1 2 3\n\n6 7 8\n", 11, "expected 3 columns"),
    (b"1 2 3\nITEM: ATOMS\n6 7 8\n", 11, "inside the atom block"),
    (b"1 2 3\n4 5 1e\n6 7 8\n", 11, "column 3"),
])
def test_malformed_lines_same_error_as_python_path(bad, line, pattern):
    with pytest.raises(ReadError) as want:
        _text.parse_block(bad, 3, 3, _Reader(), 10, None, "a b c")
    with pytest.raises(ReadError) as got:
        parse_table(bad, 3, 3, _Reader(), 10, "a b c")
    assert str(got.value) == str(want.value)
    assert re.search(pattern, str(got.value)) and f"line {line}" in str(got.value)


def test_crlf_tabs_and_missing_final_newline():
    block = b"1\t2  3\r\n  4 5 6 \r\n7 8 9"
    got = parse_table(block, 3, 3, _Reader(), 1, "a b c")
    assert np.array_equal(got, np.arange(1.0, 10.0).reshape(3, 3))


def test_big_block_parallel_chunks_match_loadtxt(tmp_path):
    """Above the chunking threshold lines are split across threads; rows stay in order."""
    rng = np.random.default_rng(3)
    n = 20000
    vals = rng.random((n, 4))
    block = ("\n".join(" ".join(map(repr, row)) for row in vals.tolist()) + "\n").encode()
    assert len(block) > 1 << 16
    got = parse_table(block, n, 4, _Reader(), 1, "a b c d")
    assert np.array_equal(_bits(got), _bits(vals))
    with pytest.raises(ReadError, match="expected 4 columns"):
        parse_table(block.replace(b"\n", b" 1\n", 1), n, 4, _Reader(), 1, "a b c d")


def test_dump_reader_uses_it_and_stays_exact(tmp_path):
    """Through read_snapshot: a repr dump and a %g dump give exactly the Python values."""
    rng = np.random.default_rng(5)
    n = 5000
    x, y = rng.random(n), rng.random(n) * 1e-3
    lines = [f"{i + 1} 1 {a!r} {b:g} 0" for i, (a, b) in enumerate(zip(x.tolist(), y.tolist()))]
    text = (f"ITEM: TIMESTEP\n3\nITEM: NUMBER OF ATOMS\n{n}\nITEM: ATOMS id type x y z\n" + "\n".join(lines) + "\n")
    p = tmp_path / "a.dump"
    p.write_text(text)
    s = read_snapshot(p)
    assert np.array_equal(s.positions[:, 0], x)
    assert np.array_equal(_bits(s.positions[:, 1]), _bits([float(f"{b:g}") for b in y.tolist()]))


def test_chunked_parse_equals_one_chunk_and_kept_columns_own_their_table():
    """Any number of line-aligned chunks gives the one-chunk tables bit for bit; the kept
    columns are one table and the others another (so dropping those frees them)."""
    rng = np.random.default_rng(11)
    n = 4000
    vals = rng.standard_normal((n, 5)) * 10.0 ** rng.integers(-30, 30, (n, 5))
    lines = [" ".join([str(i + 1)] + [repr(v) for v in row]) for i, row in enumerate(vals.tolist())]
    lines[17] = lines[17].rsplit(" ", 1)[0] + " nan"  # an odd token: patched in by the Python path
    block = ("\n".join(lines) + "\n").encode()
    buf = np.frombuffer(block, dtype=np.uint8)
    group = np.array([1, 0, 1, 0, 0, 1])
    ref = parse_table_kernel(buf, n, group, 1, _POW10, _EXACT10)
    for nchunks in (2, 3, 7, 64):
        got = parse_table_kernel(buf, n, group, nchunks, _POW10, _EXACT10)
        assert got[3] == ref[3] == n and np.array_equal(got[2], ref[2])
        ok = ref[2] == 0  # the odd line's row is left for the Python path
        assert np.array_equal(_bits(got[0][:, ok]), _bits(ref[0][:, ok]))
        assert np.array_equal(_bits(got[1][:, ok]), _bits(ref[1][:, ok]))
    from fem_strain.io._fastdump import parse_columns

    keep = group == 0
    cols = parse_columns(block, n, keep, _Reader(), 1, "id a b c d e")
    table = parse_table(block, n, 6, _Reader(), 1, "id a b c d e")
    for j, c in enumerate(cols):
        assert np.array_equal(_bits(c), _bits(table[:, j]))
    assert np.isnan(cols[5][17]) and np.isnan(table[17, 5])
    owner = [_owner(c) for c in cols]
    assert owner[1] is owner[3] is owner[4] and owner[1].shape == (3, n)
    assert owner[0] is owner[2] is owner[5] and owner[0] is not owner[1]


def test_snapshot_keeps_only_the_columns_it_holds(tmp_path):
    """A read Snapshot's float columns do not keep the parsed ids/positions/types alive."""
    from fem_strain import Snapshot, write_snapshot

    n = 3000
    rng = np.random.default_rng(2)
    s = Snapshot(rng.random((n, 2)), ids=rng.permutation(n) + 1, radius=rng.uniform(1, 2, n),
                 attrs={"vx": rng.random(n), "type": rng.integers(1, 3, n), "layer": rng.integers(0, 5, n)})
    p = tmp_path / "k.dump"
    write_snapshot(s, p)
    got = read_snapshot(p)
    assert np.array_equal(got.radius, s.radius) and np.array_equal(got.attrs["vx"], s.attrs["vx"])
    owner = _owner(got.radius)
    assert owner is _owner(got.attrs["vx"])
    assert owner.nbytes == 2 * n * 8  # radius and vx only: no id, type, x, y, z, layer
