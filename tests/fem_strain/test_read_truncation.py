"""A dump truncated by another process while it is read (LAMMPS reopening it with "w" in a
restarted run) gives its complete old frame or a ReadError, never a crash.

The atom block of the frame being read is memory-mapped (LineReader.map_lines); a mapped page
that a truncation removes kills the process with SIGBUS when touched. Each case runs in a
child process, so that such a crash fails the test instead of killing pytest.
"""
import os
import subprocess
import sys
import textwrap

import pytest

_CHILD = textwrap.dedent(r'''
    import io, os, subprocess, sys
    import numpy as np
    from fem_strain import ReadError, Snapshot, read_snapshot, write_snapshot
    from fem_strain.io import _fastdump, _text

    mode, path = sys.argv[1], sys.argv[2]
    _text.LineReader.BULK_LINES = 50  # a small file takes the path of a 1e6-particle one: mapped
    _text.LineReader.MAP_BYTES = 0
    n = 3000
    rng = np.random.default_rng(1)
    write_snapshot(Snapshot(rng.random((n, 2)), ids=rng.permutation(n) + 1, radius=rng.uniform(0.1, 0.2, n),
                            attrs={"vx": rng.standard_normal(n), "type": rng.integers(1, 3, n)}), path)
    want = read_snapshot(io.BytesIO(open(path, "rb").read()), format="lammps-dump")

    mapped = []
    map_block = _text.LineReader._map_block

    def spy(self, k):
        if mode == "before-map":
            os.truncate(path, os.path.getsize(path) // 2)  # after the header was read, before the block
        got = map_block(self, k)
        mapped.append(got is not None)
        return got

    _text.LineReader._map_block = spy
    kernel = _fastdump.parse_table_kernel
    truncators = []

    def parse_while_truncated(*args):
        # another process truncates the file while its block is being parsed
        p = subprocess.Popen([sys.executable, "-c", "import sys; open(sys.argv[1], 'w').close()", path])
        truncators.append(p)
        try:
            p.wait(timeout=0.5)  # unguarded, the file is empty by now
        except subprocess.TimeoutExpired:
            pass
        return kernel(*args)

    _fastdump.parse_table_kernel = parse_while_truncated
    writer = open(path, "r+b") if mode == "writer-open" else None  # a simulation still writing it
    try:
        got = read_snapshot(path)
    except ReadError as e:
        print("ReadError:", e)
        sys.exit(3)
    print("mapped", mapped)
    assert truncators, "the block was not parsed by the kernel"
    assert truncators[0].wait(timeout=60) == 0  # the writer went on after the read
    assert os.path.getsize(path) == 0
    assert np.array_equal(got.positions.view(np.uint64), want.positions.view(np.uint64))
    assert np.array_equal(got.ids, want.ids) and np.array_equal(got.radius, want.radius)
    assert np.array_equal(got.attrs["vx"], want.attrs["vx"]) and np.array_equal(got.attrs["type"], want.attrs["type"])
    print("complete")
''')


def _leases_work(tmp_path) -> bool:
    try:
        import fcntl
    except ImportError:
        return False
    p = tmp_path / "lease_probe"
    p.write_bytes(b"x")
    fd = os.open(p, os.O_RDONLY)
    try:
        fcntl.fcntl(fd, fcntl.F_SETLEASE, fcntl.F_RDLCK)
        fcntl.fcntl(fd, fcntl.F_SETLEASE, fcntl.F_UNLCK)
        return True
    except (OSError, AttributeError):
        return False
    finally:
        os.close(fd)


def _run(mode, tmp_path):
    out = subprocess.run([sys.executable, "-c", _CHILD, mode, str(tmp_path / "t.dump")], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode >= 0, f"the reader died of signal {-out.returncode}:\n{out.stdout}\n{out.stderr}"
    return out


def test_truncation_during_a_mapped_read_waits_for_it(tmp_path):
    """The block is mapped under a read lease: the truncating process waits until the block is
    parsed, the read returns the complete frame, then the truncation happens."""
    if not _leases_work(tmp_path):
        pytest.skip("no file leases here: every block is read into memory (see the writer-open case)")
    out = _run("during-parse", tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "mapped [True]" in out.stdout and "complete" in out.stdout


def test_file_open_for_writing_is_read_not_mapped(tmp_path):
    """No lease while another process has the file open for writing: the block is read into
    memory, so truncating the file during the parse changes nothing."""
    out = _run("writer-open", tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "mapped [False]" in out.stdout and "complete" in out.stdout


def test_truncation_before_the_block_is_a_read_error(tmp_path):
    out = _run("before-map", tmp_path)
    assert out.returncode == 3, out.stdout + out.stderr
    assert "ReadError:" in out.stdout and "t.dump, line" in out.stdout
    assert "file ends after" in out.stdout and "truncated file?" in out.stdout


def test_block_too_long_for_the_lease_is_read_not_mapped(tmp_path, monkeypatch):
    """A block that might outlast the kernel's lease-break time (after which a writer may truncate
    anyway) is read into memory: here every block is 'too long' and none is mapped."""
    import numpy as np

    from fem_strain import Snapshot, read_snapshot, write_snapshot
    from fem_strain.io import _text

    monkeypatch.setattr(_text.LineReader, "BULK_LINES", 50)
    monkeypatch.setattr(_text.LineReader, "MAP_BYTES", 0)
    n = 3000
    rng = np.random.default_rng(2)
    snap = Snapshot(rng.random((n, 2)), ids=rng.permutation(n) + 1, radius=rng.uniform(0.1, 0.2, n))
    write_snapshot(snap, tmp_path / "t.dump")
    mapped = []
    map_block = _text.LineReader._map_block
    monkeypatch.setattr(_text.LineReader, "_map_block",
                        lambda self, k: mapped.append(map_block(self, k)) or mapped[-1])
    got = read_snapshot(tmp_path / "t.dump")
    if _leases_work(tmp_path):
        assert mapped[-1] is not None  # within the lease time: mapped
    monkeypatch.setattr(_text, "_MAP_PARSE_RATE", 1e-3)
    again = read_snapshot(tmp_path / "t.dump")
    assert mapped[-1] is None
    for s in (got, again):
        assert np.array_equal(s.positions.view(np.uint64), snap.positions.view(np.uint64))
        assert np.array_equal(s.ids, snap.ids) and np.array_equal(s.radius, snap.radius)
