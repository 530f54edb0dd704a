"""The reader's newline scans (numba) and the one-piece read of long atom blocks from files,
against bytes.count / the chunked path on the same bytes (which a BytesIO stream takes)."""
import io

import numpy as np
import pytest

from fem_strain import ReadError, Snapshot, read_snapshot, write_snapshot
from fem_strain.io import _text
from fem_strain.io._scan import count_newlines, nth_newline
from fem_strain.io.limits import ReadLimitError, ReadLimits


def test_newline_scans_match_python_on_every_offset_and_length():
    rng = np.random.default_rng(3)
    buf = bytes(rng.choice([10, 32, 49], size=3000, p=[0.05, 0.5, 0.45]).astype(np.uint8))
    nl = [i for i, b in enumerate(buf) if b == 10]
    for start in (0, 1, 255, 256, 257, 1000):
        for end in (start, start + 1, start + 300, 2999, 3000):
            assert count_newlines(buf, start, end) == buf.count(b"\n", start, end)
            after = [i for i in nl if start <= i < end]
            for k in sorted({1, 2, max(len(after), 1), len(after) + 1, 40}):
                want = (after[k - 1], k) if 0 < k <= len(after) else (-1, len(after))
                assert nth_newline(buf, start, k, end) == want, (start, end, k)


def _snap(n, seed=0):
    rng = np.random.default_rng(seed)
    return Snapshot(rng.random((n, 2)), ids=rng.permutation(n) + 1, radius=rng.uniform(0.1, 0.2, n),
                    attrs={"vx": rng.standard_normal(n), "type": rng.integers(1, 3, n)}, step=7)


@pytest.fixture(params=["mapped", "read"])
def small_chunks(monkeypatch, request):
    # a few KB per chunk and a low threshold: the one-piece read of a block runs on a small file,
    # once with the block mapped (LineReader.map_lines) and once read into a buffer
    monkeypatch.setattr(_text.LineReader, "CHUNK", 4096)
    monkeypatch.setattr(_text.LineReader, "BULK_LINES", 50)
    monkeypatch.setattr(_text.LineReader, "MAP_BYTES", 0 if request.param == "mapped" else 1 << 62)
    return request.param


def _same(a, b):
    assert np.array_equal(a.positions.view(np.uint64), b.positions.view(np.uint64))
    assert np.array_equal(a.ids, b.ids) and np.array_equal(a.radius, b.radius)
    assert a.attrs.keys() == b.attrs.keys()
    for k in a.attrs:
        assert a.attrs[k].dtype == b.attrs[k].dtype and np.array_equal(a.attrs[k], b.attrs[k])


@pytest.mark.parametrize("frame", [0, 1, 2, -1, -3])
def test_file_read_equals_stream_read_frame_by_frame(tmp_path, small_chunks, frame):
    from fem_strain.io import lammps_dump

    snaps = [_snap(700, 0), _snap(1200, 1), _snap(300, 2)]
    p = tmp_path / "t.dump"
    lammps_dump.write_frames(snaps, p)
    got = read_snapshot(p, frame=frame)
    _same(got, read_snapshot(io.BytesIO(p.read_bytes()), format="lammps-dump", frame=frame))
    _same(got, snaps[frame])


def test_short_size_estimate_grows_the_buffer(tmp_path, small_chunks):
    # short lines first, then long ones: the size guessed from the first chunk is far too small
    n = 2000
    rows = [f"{i + 1} {i * 0.5} {i * 0.25}" for i in range(200)]
    rows += [f"{i + 1} {np.pi * i!r} {np.e * i!r} " + " " * 80 for i in range(200, n)]
    text = f"ITEM: NUMBER OF ATOMS\n{n}\nITEM: ATOMS id x y\n" + "\n".join(rows) + "\n"
    p = tmp_path / "g.dump"
    p.write_text(text)
    s = read_snapshot(p)
    assert s.n_particles == n and s.positions[-1, 0] == np.pi * (n - 1)
    _same(s, read_snapshot(io.BytesIO(text.encode()), format="lammps-dump"))


@pytest.mark.parametrize("tail", ["\n", "", "\r\n"])
def test_last_line_without_newline_and_crlf(tmp_path, small_chunks, tail):
    n = 600
    rows = [f"{i} {i / 3!r} {i / 7!r}" for i in range(n)]
    sep = "\r\n" if tail == "\r\n" else "\n"
    text = f"ITEM: NUMBER OF ATOMS{sep}{n}{sep}ITEM: ATOMS id x y{sep}" + sep.join(rows) + tail
    p = tmp_path / "l.dump"
    p.write_bytes(text.encode())
    s = read_snapshot(p)
    assert s.n_particles == n and s.positions[-1, 1] == (n - 1) / 7


def test_truncated_block_same_error_as_stream(tmp_path, small_chunks):
    text = "ITEM: NUMBER OF ATOMS\n900\nITEM: ATOMS id x y\n" + "".join(f"{i} 0.5 {i}.25\n" for i in range(800))
    p = tmp_path / "t.dump"
    p.write_text(text)
    with pytest.raises(ReadError) as e_file:
        read_snapshot(p)
    with pytest.raises(ReadError) as e_stream:
        read_snapshot(io.BytesIO(text.encode()), format="lammps-dump")
    assert "file ends after 800 of the 900 atom lines" in str(e_file.value)
    assert str(e_file.value).split(": ", 1)[1] == str(e_stream.value).split(": ", 1)[1]


def test_line_length_limit_checked_on_the_bulk_bytes(tmp_path, small_chunks):
    rows = [f"{i} 0.5 0.25" for i in range(700)]
    rows[650] = "1 " * 3000  # line 653 of the file
    p = tmp_path / "long.dump"
    p.write_text("ITEM: NUMBER OF ATOMS\n700\nITEM: ATOMS id x y\n" + "\n".join(rows) + "\n")
    with pytest.raises(ReadLimitError, match=r"line 654: line longer than 1000 bytes"):
        read_snapshot(p, limits=ReadLimits(max_line_bytes=1000))


def test_shuffled_and_duplicated_dense_ids(tmp_path):
    s = _snap(5000)
    p = tmp_path / "ok.dump"
    write_snapshot(s, p)
    assert np.array_equal(read_snapshot(p).ids, s.ids)
    ids = s.ids.copy()
    ids[17] = ids[4000]
    with pytest.raises(ValueError, match=rf"ids: 1 duplicated id\(s\): {ids[17]}"):
        Snapshot(s.positions, ids=ids)


def test_snapshot_copy_false_keeps_ready_arrays_and_converts_the_rest():
    pos = np.random.default_rng(0).random((50, 2))
    r = np.full(50, 0.1)
    v = np.arange(50.0)
    kept = Snapshot(pos, radius=r, attrs={"v": v}, copy=False)
    assert kept.positions is pos and kept.radius is r and kept.attrs["v"] is v
    copied = Snapshot(pos, radius=r, attrs={"v": v})
    assert not np.shares_memory(copied.positions, pos) and not np.shares_memory(copied.attrs["v"], v)
    converted = Snapshot(pos.tolist(), radius=r.astype(np.float32), ids=np.arange(50.0), copy=False)
    assert converted.radius.dtype == np.float64 and converted.ids.dtype == np.int64
    assert np.array_equal(converted.positions, pos)


def test_mapped_block_is_a_view_of_the_file_and_the_reader_goes_on_after_it(tmp_path, small_chunks):
    """The frame parsed is mapped (no copy) when the fixture allows it; frames before and
    after it, read_frame_at and the check after the block see the same file positions."""
    from fem_strain.io import lammps_dump

    snaps = [_snap(400, 0), _snap(900, 1), _snap(500, 2)]
    p = tmp_path / "m.dump"
    lammps_dump.write_frames(snaps, p)
    with open(p, "rb") as fh:
        lr = _text.LineReader(fh, str(p))
        f0 = lammps_dump._read_frame(lr, keep=False)
        f1 = lammps_dump._read_frame(lr, keep=True, scan=False)
        assert isinstance(f1.block, np.ndarray) == (small_chunks == "mapped")
        assert bytes(f1.block) == p.read_bytes()[lr.tell() - len(bytes(f1.block)):lr.tell()]
        f2 = lammps_dump._read_frame(lr, keep=True, scan=False)
        assert (f0.natoms, f1.natoms, f2.natoms) == (400, 900, 500) and lr.lineno == p.read_text().count("\n")
        assert lammps_dump._read_frame(lr, keep=True) is None
    for k, (offset, lineno) in enumerate(lammps_dump.frame_index(p)):
        _same(lammps_dump.read_frame_at(p, offset, lineno), snaps[k])


def test_mapped_block_errors_are_the_stream_errors(tmp_path, small_chunks):
    good = "".join(f"{i} 0.5 {i}.25\n" for i in range(800))
    bad = good.replace("\n517 0.5 517.25\n", "\n517 0.5 x17.25\n")
    for body, tail in ((bad, ""), (good, "1 2 3\n"), (good.replace("\n300 0.5", "\n300 0.5 7"), "")):
        text = "ITEM: NUMBER OF ATOMS\n800\nITEM: ATOMS id x y\n" + body + tail
        p = tmp_path / "e.dump"
        p.write_text(text)
        with pytest.raises(ReadError) as e_file:
            read_snapshot(p)
        with pytest.raises(ReadError) as e_stream:
            read_snapshot(io.BytesIO(text.encode()), format="lammps-dump")
        assert str(e_file.value).split(": ", 1)[1] == str(e_stream.value).split(": ", 1)[1]


def test_parallel_nth_newline_matches_the_serial_scan():
    from fem_strain.io._scan import nth_newline_parallel

    rng = np.random.default_rng(4)
    buf = bytes(rng.choice([10, 32, 49], size=(1 << 22) + 777, p=[0.02, 0.5, 0.48]).astype(np.uint8))
    total = buf.count(b"\n")
    for start in (0, 3, 100001):
        for k in (1, 2, 5000, total // 2, total - buf.count(b"\n", 0, start), total + 5):
            assert nth_newline_parallel(buf, start, k) == nth_newline(buf, start, k), (start, k)
    assert nth_newline_parallel(buf, 10, 300, 5000) == nth_newline(buf, 10, 300, 5000)
