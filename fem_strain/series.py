"""Whole runs: strain of every frame of a series, ``analyze_series`` -> ``StrainSeries``.

A sandbox run is a sequence of frames: a ``dem run`` folder, a folder or glob of
dumps, a list of files, one multi-frame LAMMPS dump, or Snapshots in memory.
:func:`analyze_series` analyses every frame against a reference:

``reference="first"``
    total strain against frame 0 (frame 0 itself comes out as zero strain, so a
    ParaView time series starts at the undeformed state). The reference mesh is
    triangulated once for the whole series (the method's mesh cache).
``reference="previous"`` / ``reference=k``
    incremental strain: frame i against frame i-1 (or i-k); the first k frames
    have no reference and are not output.
``reference=Snapshot`` or a path
    a fixed external reference for every frame.
``accumulate=True`` (with ``"previous"`` or ``k``)
    the total deformation of frame i against frame 0, composed along each
    particle's path, ``F_total(i) = F_inc(i) . F_total(i-k)``, every increment
    computed on the mesh of its own reference frame (frames 1..k-1 are taken
    directly against frame 0). Prefer it for large strain: a fault tangles the
    initial mesh (triangles of frame 0 invert in frame i, their particles get
    ``flags["inverted"]`` and meaningless values), while each increment's mesh is
    fresh. A particle that loses its value in one increment (no element) keeps
    NaN from then on. The chain is sequential, so accumulation runs in the
    calling process even when a Dask client is given.

Outputs (``out=DIR``): ``DIR/<frame>.<format>`` for every analysed frame (npz, vtu
or csv; a multi-frame dump's frames are ``frame_NNNN``), ``DIR/summary.csv`` (one
row per frame: name, status, step, time, n_particles, n_flagged, n_inverted,
mean / p1 / p99 / min / max of each scalar field, seconds of reading, computing and writing,
message), ``DIR/series.pvd`` (ParaView collection of the VTUs, by time or step),
and ``DIR/series.json`` (the settings of the run). Every file is written
atomically. A frame that cannot be read or analysed is reported in
``StrainSeries.failed`` and in ``summary.csv``; every other frame is still done.
Rerunning into the same folder with the same settings skips the frames whose
output exists (resume); ``overwrite=True`` redoes them; different settings are
refused rather than mixed.

Memory: a few frames at a time per process, whatever the number of frames: in a
serial series into a folder, the frame being computed, the next one being read
ahead and at most :data:`WRITES_IN_FLIGHT` results being written (one above
:data:`SECOND_WRITE_MAX_PARTICLES` particles; plus the
reference and, for ``accumulate``, the last k total deformation gradients). A multi-frame dump is indexed once (byte offset of every frame) so each
frame is read by seeking to it.

Distributed (``client=`` a ``distributed.Client``): the frames become Dask tasks;
the reference snapshot is scattered to every worker once, workers read their own
frames from their paths and write their own outputs atomically into ``out`` (a
shared filesystem), and only the summary row travels back. A worker that dies
costs its frame a retry on another worker (or, after the scheduler's allowed
failures, a ``.failed`` entry); nothing already written is touched.
"""
from __future__ import annotations

import collections
import csv
import dataclasses
import glob as _glob
import json
import logging
import os
import re
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._atomic import atomic_open
from .errors import InputError
from .measures import FIELDS, evaluate, resolve_fields
from .methods import DEFAULT_METHOD
from .result import RESULT_FORMATS, StrainResult, TriMesh, check_element_fields
from .numba_config import parallel_launch_is_threadsafe
from .snapshot import Snapshot, pair_snapshots, sorted_order

__all__ = ["FrameSource", "StrainSeries", "analyze_series", "load_result", "resolve_frames"]

log = logging.getLogger(__name__)

FORMATS = tuple(RESULT_FORMATS)  # the result writers (StrainResult.write)
SUMMARY = "summary.csv"
PVD = "series.pvd"
MANIFEST = "series.json"
#: results a serial series writes at once (one thread each) while the next frame is computed:
#: a write is mostly waiting for the disk (``fsync``), as long as a frame's computation at 1e5
#: particles, so with one at a time the computation waited for it
WRITES_IN_FLIGHT = 2
#: frames with more particles are written one at a time: memory before speed (a 1e6-particle
#: result of the default fields is about 250 MB, and there its write is shorter than its computation)
SECOND_WRITE_MAX_PARTICLES = 250_000


# ----------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class FrameSource:
    """Where one frame comes from: a file (``frame`` within it, ``offset``/``lineno``
    of the frame in an uncompressed multi-frame dump), or a Snapshot in memory."""

    name: str
    path: str | None = None
    frame: int = 0
    offset: int | None = None
    lineno: int = 0
    snapshot: Snapshot | None = None

    def load(self) -> Snapshot:
        if self.snapshot is not None:
            return self.snapshot
        if self.offset is not None:
            from .io.lammps_dump import read_frame_at

            return read_frame_at(self.path, self.offset, self.lineno)
        from .io import read_snapshot

        return read_snapshot(self.path, frame=self.frame)


def _natural_key(path: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", os.fspath(path))]


def _is_snapshot_file(path: Path) -> bool:
    from .io import format_for

    if not path.is_file() or path.name.startswith("."):
        return False
    try:
        format_for(path)
    except InputError:
        return False
    return True


def _frame_name(path: str) -> str:
    """``snapshot_0005.dump.gz`` -> ``snapshot_0005`` (the format's extension removed)."""
    from .io import format_extension

    name = os.path.basename(path)
    return name[: -len(format_extension(path))] or name


def _multi_frame_sources(path: str) -> list[FrameSource] | None:
    """Every frame of a multi-frame LAMMPS dump (None if ``path`` is not one)."""
    from .io import format_for
    from .io.lammps_dump import NAME, frame_index

    if format_for(path) != NAME:
        return None
    index = frame_index(path)
    if len(index) <= 1:
        return None
    seekable = not _is_gzip(path)
    width = max(4, len(str(len(index) - 1)))
    return [FrameSource(name=f"frame_{k:0{width}d}", path=path, frame=k,
                        offset=(off if seekable else None), lineno=(ln if seekable else 0))
            for k, (off, ln) in enumerate(index)]


def _is_gzip(path: str) -> bool:
    with open(path, "rb") as fh:
        return fh.read(2) == b"\x1f\x8b"


def _folder_frames(folder: Path) -> list[Path]:
    """The snapshot files of a folder: those of its most common snapshot format (a ``dem run``
    folder's dumps, not its ``broken_bonds.csv`` or ``checkpoint.npz``), in natural order."""
    from .io import format_for

    by_format: dict[str, list[Path]] = {}
    for q in folder.iterdir():
        if _is_snapshot_file(q) and not q.name.lower().startswith("checkpoint"):
            by_format.setdefault(format_for(q), []).append(q)
    if not by_format:
        return []
    best = max(by_format, key=lambda f: (len(by_format[f]), f == "lammps-dump"))
    return sorted(by_format[best], key=lambda q: _natural_key(q.name))


def resolve_frames(frames) -> list[FrameSource]:
    """The ordered frames of a series input (see :func:`analyze_series`)."""
    if isinstance(frames, Snapshot):
        raise InputError("frames: a single Snapshot is not a series; pass a list of Snapshots or files")
    if isinstance(frames, (str, os.PathLike)):
        text = os.fspath(frames)
        p = Path(text)
        if p.is_dir():
            files = _folder_frames(p)
            ref = [q for q in files if _frame_name(str(q)) == "reference"]
            files = ref + [q for q in files if q not in ref]
            if not files:
                raise InputError(f"frames: folder {text!r} holds no snapshot file (known formats: "
                                 "see fem_strain.formats())")
            paths = [str(q) for q in files]
        elif any(c in text for c in "*?["):
            paths = sorted((q for q in _glob.glob(text) if _is_snapshot_file(Path(q))), key=_natural_key)
            if not paths:
                raise InputError(f"frames: the pattern {text!r} matches no snapshot file")
        elif p.is_file():
            multi = _multi_frame_sources(text)
            if multi is not None:
                return multi
            paths = [text]
        else:
            raise InputError(f"frames: {text!r} is neither a file, a folder nor a glob pattern that matches")
    else:
        try:
            items = list(frames)
        except TypeError:
            raise InputError(f"frames must be a folder, a glob, a list of paths or Snapshots, "
                             f"got {type(frames).__name__}") from None
        if items and all(isinstance(s, Snapshot) for s in items):
            width = max(4, len(str(len(items) - 1)))
            return [FrameSource(name=f"frame_{k:0{width}d}", snapshot=s) for k, s in enumerate(items)]
        if len(items) == 1 and isinstance(items[0], (str, os.PathLike)):
            return resolve_frames(items[0])
        paths = []
        for it in items:
            if not isinstance(it, (str, os.PathLike)):
                raise InputError(f"frames: expected paths or Snapshots (not a mix), got {type(it).__name__}")
            if not Path(it).is_file():
                raise InputError(f"frames: {os.fspath(it)!r} is not a file")
            paths.append(os.fspath(it))
    sources = [FrameSource(name=_frame_name(q), path=q) for q in paths]
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"frames: several files would write the same output name {dup[:5]}; "
                         "rename them or analyse the folders separately")
    return sources


# ----------------------------------------------------------------------------- work
def _describe_reference(reference):
    if isinstance(reference, Snapshot):
        return {"kind": "snapshot", "n_particles": reference.n_particles, "step": reference.step}
    if isinstance(reference, (str, os.PathLike)) and reference not in ("first", "previous"):
        return {"kind": "path", "path": os.path.abspath(os.fspath(reference))}
    return {"kind": reference if isinstance(reference, str) else "offset", "k": None if isinstance(reference, str) else reference}


def _check_reference(reference, accumulate):
    if isinstance(reference, bool):
        raise InputError(f"reference must be 'first', 'previous', an int k >= 1, a Snapshot or a path, got {reference!r}")
    if isinstance(reference, (int, np.integer)):
        if reference < 1:
            raise InputError(f"reference=k needs k >= 1 (frame i against frame i-k), got {reference}")
        return int(reference)
    if reference in ("first", "previous"):
        if accumulate and reference == "first":
            raise InputError("accumulate=True composes increments: use it with reference='previous' or an int k")
        return reference
    if accumulate:
        raise InputError("accumulate=True composes increments: use it with reference='previous' or an int k")
    if isinstance(reference, Snapshot):
        return reference
    if isinstance(reference, (str, os.PathLike)):
        if not Path(reference).is_file():
            raise InputError(f"reference must be 'first', 'previous', an int k, a Snapshot or an existing file; "
                             f"{os.fspath(reference)!r} is not a file")
        return os.fspath(reference)
    raise InputError(f"reference must be 'first', 'previous', an int k >= 1, a Snapshot or a path, got {reference!r}")


@dataclass
class _Task:
    """Everything a worker needs for one frame (small: paths and settings only)."""

    source: FrameSource
    ref_source: FrameSource | None  # None: the shared reference passed separately
    method: str
    fields: tuple
    options: dict
    out: str | None
    format: str
    rate: bool
    rate_fields: tuple | None
    common_only: bool
    element_fields: object = ()  # the writers' element= (result.check_element_fields)


def _scalar_names(fields, rate_fields):
    names = [f for f in fields if f in FIELDS and FIELDS[f].kind == "scalar" or f == "d2min"]
    if rate_fields:
        from .rate import _TENSORS

        names += [f for f in rate_fields if f not in _TENSORS]
    return names


def _row(name, snap, result, scalars, seconds, status="ok", message=""):
    row = {"frame": name, "status": status,
           "step": "" if snap is None or snap.step is None else snap.step,
           "time": "" if snap is None or snap.time is None else snap.time}
    if result is not None:
        flagged = np.zeros(result.n_particles, dtype=bool)
        for f in result.flags.values():
            flagged |= f
        row["n_particles"] = result.n_particles
        row["n_flagged"] = int(flagged.sum())
        row["n_inverted"] = int(result.flags["inverted"].sum()) if "inverted" in result.flags else 0
    else:
        row.update(n_particles="", n_flagged="", n_inverted="")
    for f in scalars:
        if result is not None and f in result.fields:
            v = np.asarray(result[f], dtype=float)
            v = v[result.valid & np.isfinite(v)]
        else:
            v = np.empty(0)
        if v.size:
            p1, p99 = np.percentile(v, [1.0, 99.0])
            # + 0.0: a -0.0 (e.g. the distortion of the reference frame itself) is written as 0.0
            row[f"{f}_mean"], row[f"{f}_p1"], row[f"{f}_p99"] = float(v.mean()) + 0.0, float(p1) + 0.0, float(p99) + 0.0
            row[f"{f}_min"], row[f"{f}_max"] = float(v.min()) + 0.0, float(v.max()) + 0.0
        else:
            row[f"{f}_mean"] = row[f"{f}_p1"] = row[f"{f}_p99"] = row[f"{f}_min"] = row[f"{f}_max"] = ""
    row.update({f"seconds_{k}": round(v, 6) for k, v in seconds.items()})
    row["seconds"] = round(sum(seconds.values()), 6)
    row["message"] = message
    return row


def _merge_rate(result, snap, method, rate_fields, options):
    """The frame's strain result with its strain-rate fields added (same particles, by id)."""
    from .rate import compute_strain_rate

    rr = compute_strain_rate(snap, method=method, fields=rate_fields, warn=False, **options)
    pos = np.searchsorted(rr.ids, result.ids)
    if not np.array_equal(rr.ids[np.minimum(pos, rr.ids.size - 1)], result.ids):
        raise InputError("strain rate: the frame's particles do not cover the analysed ones")
    values = {f: result[f] for f in result.fields}
    for f in rr.fields:
        values[f] = rr[f][pos]
    flags = dict(result.flags)
    for k, f in rr.flags.items():
        flags[f"rate_{k}"] = f[pos]
    return StrainResult(ids=result.ids, method=result.method, options=result.options, values=values, flags=flags,
                        valid=result.valid, reference_positions=result.reference_positions,
                        current_positions=result.current_positions, element=result.element,
                        element_flags=result.element_flags, mesh=result.mesh, grid=result.grid,
                        timings={**result.timings, "rate": rr.timings.get("total", 0.0)},
                        warnings=result.warnings + rr.warnings, info=result.info)


def output_path(out, name, fmt) -> Path:
    return Path(out) / f"{name}.{fmt}"


def _write(result, path: Path, fmt: str, element_fields=()):
    # the format is path's extension (output_path(..., fmt)); per-triangle fields only when asked for
    result.write(path, element=element_fields)


def _set_numba_threads():
    """Inside a Dask worker: numba threads = the cores per worker thread (no oversubscription)."""
    if "distributed" not in sys.modules:  # serial run: importing distributed alone costs a second
        return
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return
    import numba

    nthreads = getattr(getattr(worker, "state", worker), "nthreads", None) or 1
    n = max(1, int(numba.config.NUMBA_NUM_THREADS) // int(nthreads))
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def run_frame(task: _Task, reference: Snapshot | None = None, keep: bool = False):
    """Analyse one frame (a Dask task or a serial step): (summary row, result or None).

    Never raises for a bad frame: the row then has status ``failed`` and the message.
    """
    snap, result, seconds, failed = _analyse_frame(task, reference)
    if failed is not None:
        return failed, None
    return _finish_frame(task, snap, result, seconds), (result if keep else None)


def _analyse_frame(task: _Task, reference: Snapshot | None):
    """Read and compute one frame: ``(snap, result, seconds, None)``, or ``(snap, None, seconds,
    failed row)`` for a frame that cannot be read or analysed."""
    _set_numba_threads()
    seconds = {"read": 0.0, "compute": 0.0, "write": 0.0}
    snap = None
    try:
        t0 = time.perf_counter()
        snap = task.source.load()
        ref = reference if task.ref_source is None else task.ref_source.load()
        seconds["read"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = _compute(ref, snap, task)
        seconds["compute"] = time.perf_counter() - t0
        return snap, result, seconds, None
    except Exception as e:  # one bad frame must not stop the series: report it, go on  # noqa: BLE001
        return snap, None, seconds, _failed_row(task, snap, seconds, e)


def _finish_frame(task: _Task, snap: Snapshot, result: StrainResult, seconds: dict) -> dict:
    """Write a computed frame's output (when the series has an ``out``) and return its summary row;
    a write that fails fails the frame (nothing half-written stays: the writers are atomic)."""
    try:
        if task.out is not None:
            t0 = time.perf_counter()
            _write(result, output_path(task.out, task.source.name, task.format), task.format, task.element_fields)
            seconds["write"] = time.perf_counter() - t0
        return _row(task.source.name, snap, result, _task_scalars(task), seconds)
    except Exception as e:  # noqa: BLE001 - reported with the frame
        return _failed_row(task, snap, seconds, e)


def _task_scalars(task: _Task):
    return _scalar_names(task.fields, task.rate_fields if task.rate else None)


def _failed_row(task, snap, seconds, e):
    return _row(task.source.name, snap, None, _task_scalars(task), seconds, "failed", _message(e))


def _write_behind(out, element_fields):
    """An executor of :data:`WRITES_IN_FLIGHT` threads that writes each frame's output while the
    next frame is computed (serial series into a folder), or None to write in line.

    Writing a frame is mostly the kernel's work (copying into the page cache, ``fsync``) and
    the summary statistics are numpy: both run beside the next frame's read and compute,
    which leave a core partly idle. Per-element fields may be evaluated while writing, by numba
    kernels: from a second thread only on a thread-safe numba threading layer (omp, tbb;
    the workqueue layer aborts on concurrent parallel launches)."""
    if out is None:
        return None
    if element_fields and not parallel_launch_is_threadsafe():
        return None
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=WRITES_IN_FLIGHT, thread_name_prefix="fem-strain-write")


def _message(e: BaseException) -> str:
    if isinstance(e, MemoryError):
        return "not enough memory for this frame"
    if isinstance(e, (InputError, OSError)):
        return str(e) or type(e).__name__
    log.error("unexpected error in a frame", exc_info=e)
    return f"{type(e).__name__}: {e}"



def _compute(ref, snap, task):
    from .strain import compute_strain

    result = compute_strain(ref, snap, method=task.method, fields=task.fields, common_only=task.common_only,
                            warn=False, **task.options)
    if task.rate:
        result = _merge_rate(result, snap, task.method, task.rate_fields, task.options)
    return result


# ----------------------------------------------------------------------------- outputs
def _read_summary(path: Path) -> dict[str, dict]:
    if not path.is_file():
        return {}
    with open(path, newline="") as fh:
        return {r["frame"]: {k: _cell(k, v) for k, v in r.items()} for r in csv.DictReader(fh)}


def _cell(key, text):
    """A summary.csv cell back as a number where it is one (names and messages stay text)."""
    if key in ("frame", "status", "message") or text in ("", None):
        return text
    try:
        v = float(text)
    except ValueError:
        return text
    return int(v) if v.is_integer() and key in ("step", "n_particles", "n_flagged", "n_inverted") else v


def _write_summary(path: Path, rows: list[dict]):
    cols = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    # message last: it may be long
    if "message" in cols:
        cols.remove("message")
        cols.append("message")
    with atomic_open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _write_pvd(path: Path, rows: list[dict], fmt_ext: str = "vtu"):
    """ParaView collection of the written VTUs: timestep = time when every frame has one, else step."""
    from xml.sax.saxutils import quoteattr

    ok = [r for r in rows if r.get("status") in ("ok", "skipped")]
    times = [r.get("time", "") for r in ok]
    steps = [r.get("step", "") for r in ok]
    if ok and all(t not in ("", None) for t in times):
        values = [float(t) for t in times]
    elif ok and all(s not in ("", None) for s in steps):
        values = [float(s) for s in steps]
    else:
        values = [float(k) for k in range(len(ok))]
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">', "  <Collection>"]
    for r, t in zip(ok, values):
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(r["frame"] + "." + fmt_ext)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    with atomic_open(path, "w") as fh:
        fh.write("\n".join(lines))


def load_result(path) -> StrainResult:
    """A :class:`StrainResult` back from a series output (npz: complete; vtu/csv: the
    per-particle fields, flags and positions; tensors rebuilt from their components)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        skip = {"ids", "reference_positions", "current_positions", "valid", "method", "triangles"}
        flags = {k[5:]: arrays[k].astype(bool) for k in arrays if k.startswith("flag_")}
        values = {k: v for k, v in arrays.items()
                  if k not in skip and not k.startswith(("flag_", "element_", "grid_"))}
        mesh = TriMesh(points=arrays["reference_positions"], triangles=arrays["triangles"]) \
            if "triangles" in arrays else None
        return StrainResult(ids=arrays["ids"], method=str(arrays.get("method", "")), options={}, values=values,
                            flags=flags, valid=arrays["valid"].astype(bool),
                            reference_positions=arrays["reference_positions"],
                            current_positions=arrays["current_positions"], mesh=mesh)
    if suffix == ".vtu":
        import meshio

        m = meshio.read(path)
        flat = {k: np.asarray(v) for k, v in m.point_data.items()}
        tri = next((c.data for c in m.cells if c.type == "triangle"), None)
    elif suffix == ".csv":
        with open(path, newline="") as fh:
            names = fh.readline().strip().split(",")
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        flat = {n: data[:, j] for j, n in enumerate(names)}
        tri = None
    else:
        raise InputError(f"cannot load a result from {str(path)!r}: expected .npz, .vtu or .csv")
    ids = flat.pop("id").astype(np.int64)
    X = np.column_stack([flat.pop("X"), flat.pop("Y")])
    x = np.column_stack([flat.pop("x"), flat.pop("y")])
    valid = flat.pop("valid").astype(bool)
    flat.pop("displacement", None)
    flags = {k[5:]: flat.pop(k).astype(bool) for k in list(flat) if k.startswith("flag_")}
    values = {}
    for k in list(flat):
        m_ = re.fullmatch(r"(.+)_([12])([12])", k)
        if m_ and all(f"{m_.group(1)}_{i}{j}" in flat for i in "12" for j in "12"):
            base = m_.group(1)
            if base not in values:
                values[base] = np.stack([np.stack([flat[f"{base}_{i}{j}"] for j in "12"], -1) for i in "12"], -2)
            continue
        v = flat[k]
        if v.ndim == 2:  # 9-component tensors from the VTU: rebuilt from the components instead
            continue
        values[k] = v
    mesh = TriMesh(points=X, triangles=np.asarray(tri, dtype=np.int64)) if tri is not None else None
    return StrainResult(ids=ids, method="", options={}, values=values, flags=flags, valid=valid,
                        reference_positions=X, current_positions=x, mesh=mesh)


# ----------------------------------------------------------------------------- the series
class StrainSeries:
    """The result of :func:`analyze_series`.

    Iterate ``(frame_name, StrainResult)`` pairs in frame order (read back lazily
    from ``out`` when the series was written there, one frame at a time).
    ``summary``: the per-frame rows (list of dicts, as in ``summary.csv``);
    ``failed``: {frame name: message}; ``names``: the frames with a result;
    ``out``, ``format``.
    """

    def __init__(self, rows, out=None, format="npz", results=None):
        self.summary = rows
        self.out = None if out is None else Path(out)
        self.format = format
        self.failed = {r["frame"]: r.get("message", "") for r in rows if r["status"] == "failed"}
        self.names = [r["frame"] for r in rows if r["status"] in ("ok", "skipped")]
        self._results = results

    def __len__(self):
        return len(self.names)

    def __iter__(self):
        for name in self.names:
            yield name, self[name]

    def __getitem__(self, name):
        if self._results is not None:
            return self._results[name]
        if self.out is None or name not in self.names:
            raise KeyError(name)
        return load_result(output_path(self.out, name, self.format))

    def __repr__(self):
        return (f"StrainSeries({len(self.names)} frame(s), {len(self.failed)} failed"
                + (f", out={str(self.out)!r}" if self.out else "") + ")")


def _manifest(reference, method, fields, options, fmt, accumulate, rate, rate_fields, common_only, element_fields):
    man = {"reference": _describe_reference(reference), "method": method, "fields": list(fields),
            "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
            "format": fmt, "accumulate": bool(accumulate),
            "rate": list(rate_fields) if rate else False, "common_only": bool(common_only)}
    if element_fields != ():  # only when set: folders written before the option existed still resume
        man["element_fields"] = element_fields if element_fields is True else list(element_fields)
    return man


def analyze_series(frames, reference="first", method: str = DEFAULT_METHOD, fields=None, *, accumulate: bool = False,
                   out=None, format: str = "npz", client=None, progress=False, common_only: bool = False,
                   rate: bool = False, rate_fields=None, overwrite: bool = False, element_fields=False,
                   **options) -> StrainSeries:
    """Strain of every frame of a run. See the module docstring for the modes and outputs.

    frames: a folder (``reference.*`` first, then every snapshot file in natural
        order: a ``dem run`` folder as is), a glob, a list of paths, one multi-frame
        LAMMPS dump (every frame), or an iterable of Snapshots.
    reference: ``"first"``, ``"previous"``, an int ``k`` >= 1, a Snapshot or a path.
    method, fields, options: as for :func:`~fem_strain.compute_strain`.
    accumulate: compose the increments into the total against frame 0.
    out: output folder (created); None keeps the results in memory.
    format: ``"npz"``, ``"vtu"`` or ``"csv"``.
    client: a ``distributed.Client`` to run the frames on (``out`` required).
    progress: a callable ``progress(done, total, row)`` called after every frame (the CLI's
        bar), or True to log one INFO record per frame.
    rate: add the strain-rate fields (:func:`~fem_strain.compute_strain_rate`, from
        ``vx vy`` on each frame's own configuration); ``rate_fields`` selects them.
    overwrite: redo frames whose output exists (default: skip them, i.e. resume).
    element_fields: per-triangle (FEM element) fields in each npz/vtu output: ``False``
        (default: none is evaluated; a VTU still has the triangles as cells, an npz the
        ``triangles``), ``True`` (the element values of every field), or names (``"E12,J"``).
    """
    if format not in FORMATS:
        raise InputError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    from .methods import validate_options

    reference = _check_reference(reference, accumulate)
    fields = resolve_fields(fields, method)
    options = validate_options(method, options)
    element_fields = check_element_fields(element_fields, format)
    if rate:
        from .rate import _resolve

        rate_fields = _resolve(rate_fields)
    else:
        rate_fields = None
    if progress is True:  # the library never prints: one INFO log record per frame instead
        def callback(done, total, row):
            log.info("frame %d/%d %s: %s %s", done, total, row["frame"], row["status"], row.get("message", ""))
    elif callable(progress):
        callback = progress
    elif progress in (None, False):
        callback = None
    else:
        raise InputError("progress must be True (log each frame), False, or a callable progress(done, total, row)")
    if client is not None and out is None:
        raise InputError("a Dask client needs out= (workers write their own outputs and send back only rows)")
    sources = resolve_frames(frames)
    if not sources:
        raise InputError("frames: the series is empty")
    if reference in ("first",) and len(sources) < 2:
        raise InputError(f"reference='first' needs at least 2 frames, got {len(sources)}")

    outp = None
    previous = {}
    if out is not None:
        outp = Path(out)
        outp.mkdir(parents=True, exist_ok=True)
        man = _manifest(reference, method, fields, options, format, accumulate, rate, rate_fields, common_only,
                        element_fields)
        mpath = outp / MANIFEST
        if mpath.is_file() and not overwrite:
            try:
                old = json.loads(mpath.read_text())
            except (OSError, ValueError):
                old = None
            if old is not None and old != man:
                diff = sorted(k for k in man if old.get(k) != man.get(k))
                raise InputError(f"{str(outp)!r} already holds a series with other settings ({', '.join(diff)}); "
                                 "pass overwrite=True (CLI: --overwrite) or choose another folder")
        with atomic_open(mpath, "w") as fh:
            json.dump(man, fh, indent=1)
        if not overwrite:
            previous = _read_summary(outp / SUMMARY)

    common = dict(method=method, fields=fields, options=options, out=None if outp is None else str(outp),
                  format=format, rate=rate, rate_fields=rate_fields, common_only=common_only,
                  element_fields=element_fields)
    done_rows: dict[str, dict] = {}
    last_flush = [time.monotonic()]

    def on_row(done, total, row):
        # summary.csv is rewritten every few seconds: a killed run still leaves the rows of the
        # frames it finished, so a rerun skips them (their outputs are complete)
        done_rows[row["frame"]] = row
        if outp is not None and time.monotonic() - last_flush[0] > 5.0:
            now = [done_rows.get(s.name) or previous.get(s.name) for s in sources]
            _write_summary(outp / SUMMARY, [r for r in now if r is not None])
            last_flush[0] = time.monotonic()
        if callback:
            callback(done, total, row)

    if accumulate:
        rows, results = _run_accumulate(sources, reference, common, previous, overwrite, on_row)
    else:
        rows, results = _run_pairs(sources, reference, common, previous, overwrite, on_row, client)
    if outp is not None:
        _remove_orphans(outp, sources, format)
        _write_summary(outp / SUMMARY, rows)
        if format == "vtu":
            _write_pvd(outp / PVD, rows)
        results = None
    series = StrainSeries(rows, out=outp, format=format, results=results)
    if series.failed:
        log.warning("%d of %d frame(s) failed: %s", len(series.failed), len(rows),
                    "; ".join(f"{k}: {v}" for k, v in list(series.failed.items())[:3]))
    return series


def _remove_orphans(outp: Path, sources, fmt):
    """Temporary files of atomic writes that a killed process (a lost Dask worker) left behind.

    Only this series' names (``.<frame>.<format>.*``), once every task has finished."""
    for src in sources:
        for tmp in outp.glob(f".{glob_escape(src.name)}.{fmt}.*"):
            try:
                tmp.unlink()
                log.info("removed %s, left by a process killed while writing", tmp)
            except OSError:
                pass


def glob_escape(name: str) -> str:
    return _glob.escape(name)


def _plan(sources, reference):
    """[(index of the frame, index of its reference or None for a fixed one)] in order."""
    if reference == "first":
        return [(i, 0) for i in range(len(sources))]
    if reference == "previous" or isinstance(reference, int):
        k = 1 if reference == "previous" else reference
        return [(i, i - k) for i in range(k, len(sources))]
    return [(i, None) for i in range(len(sources))]


def _skip(outp, name, fmt, previous, overwrite):
    """The previous row of a frame whose output is complete (resume), else None."""
    if overwrite or outp is None:
        return None
    row = previous.get(name)
    if row is None or row.get("status") not in ("ok", "skipped"):
        return None
    if not output_path(outp, name, fmt).is_file():
        return None
    return {**row, "status": "skipped"}


def _in_id_order(snap: Snapshot) -> Snapshot:
    """``snap`` with its particles in ascending id order (the order of every result), once for
    a reference shared by the whole series: pairing each frame against it then finds the
    reference ids already sorted (an O(N) check instead of a sort per frame) and gathers its
    positions and attributes sequentially. Same values, so the same results and mesh cache key."""
    order = sorted_order(snap.ids)  # O(N) for dense ids; the same permutation as an argsort
    return snap if order is None else snap.take(order)


def _run_pairs(sources, reference, common, previous, overwrite, callback, client):
    plan = _plan(sources, reference)
    fixed = None
    if isinstance(reference, Snapshot):
        fixed = reference
    elif isinstance(reference, str) and reference not in ("first", "previous"):
        from .io import read_snapshot

        fixed = read_snapshot(reference)
    if fixed is not None:
        fixed = _in_id_order(fixed)
    shared_first = reference == "first"
    outp = None if common["out"] is None else Path(common["out"])
    rows: dict[int, dict] = {}
    todo = []
    for i, j in plan:
        src = sources[i]
        prev = _skip(outp, src.name, common["format"], previous, overwrite)
        if prev is not None:
            rows[i] = prev
            continue
        ref_src = None if (j is None or shared_first) else sources[j]
        todo.append((i, _Task(source=src, ref_source=ref_src, **common)))
    total = len(plan)
    done = len(rows)
    results = {} if common["out"] is None else None

    shared = fixed
    if shared_first and todo:
        try:
            shared = _in_id_order(sources[0].load())
        except InputError as e:  # without its reference no frame can be analysed
            for i, _ in todo:
                rows[i] = _row(sources[i].name, None, None, [], {}, "failed",
                               f"reference frame {sources[0].name}: {e}")
            return [rows[i] for i in sorted(rows)], results

    def record(i, row, res, t_read):
        nonlocal done
        if "seconds_read" in row:
            row["seconds_read"] = round(row["seconds_read"] + t_read, 6)
            row["seconds"] = round(row["seconds"] + t_read, 6)
        rows[i] = row
        if res is not None:
            results[sources[i].name] = res
        done += 1
        if callback:
            callback(done, total, row)

    if client is None:
        # previous / k: each frame is read once and kept while it is still someone's reference
        loaded: dict[int, Snapshot] = {}
        ref_of = dict(plan)
        behind = _write_behind(common["out"], common["element_fields"])
        try:
            _serial_loop(todo, sources, loaded, ref_of, shared, results, behind, record)
        finally:
            if behind is not None:
                behind.shutdown(wait=True)  # a frame being written is finished, never left half-done
    else:
        from distributed import as_completed

        ref_future = client.scatter(shared, broadcast=True) if shared is not None else None
        futures = {}
        for i, task in todo:
            fut = client.submit(run_frame, task, ref_future, key=f"fem-strain-{task.source.name}-{uuid.uuid4().hex[:12]}",
                                pure=False, retries=2)
            futures[fut] = i
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                row, _ = fut.result()
            except Exception as e:  # the worker died more often than the scheduler allows  # noqa: BLE001
                row = _row(sources[i].name, None, None, _scalar_names(common["fields"], common["rate_fields"]),
                           {}, "failed", f"worker lost while analysing this frame ({type(e).__name__}: {e})")
            rows[i] = row
            done += 1
            if callback:
                callback(done, total, row)
            fut.release()
    return [rows[i] for i in sorted(rows)], results


def _serial_loop(todo, sources, loaded, ref_of, shared, results, behind, record):
    """The frames of :func:`_run_pairs` one after the other in this process; with ``behind``
    (:func:`_write_behind`) each frame's output is written while the next ones are computed
    (at most :data:`WRITES_IN_FLIGHT` + 1 results in memory), rows recorded in frame order. The next frame is
    read ahead on a thread of its own while this one is computed (:class:`_ReadAhead`)."""
    ahead = _ReadAhead(sources)
    pending = collections.deque()  # (frame index, future of its summary row, extra read seconds)
    try:
        for p, (i, task) in enumerate(todo):
            # before this frame: its own and its reference's snapshots, read ahead during the last one
            t_read = 0.0
            j = ref_of[i]
            need = [i] if task.ref_source is None else [j, i]
            for idx in need:
                if idx not in loaded:
                    snap, secs = ahead.take(idx)
                    t_read += secs
                    if snap is not None:
                        loaded[idx] = snap
            if p + 1 < len(todo):  # the next frame is read while this one is computed
                i2, task2 = todo[p + 1]
                ahead.start([idx for idx in ([i2] if task2.ref_source is None else [ref_of[i2], i2])
                             if idx not in loaded and idx not in need])
            if task.ref_source is None:
                if i in loaded:
                    task = dataclasses.replace(task, source=dataclasses.replace(task.source, snapshot=loaded.pop(i)))
            else:
                if j in loaded and i in loaded:
                    task = dataclasses.replace(task, source=dataclasses.replace(task.source, snapshot=loaded[i]),
                                               ref_source=dataclasses.replace(task.ref_source, snapshot=loaded[j]))
                for idx in [m for m in loaded if m <= j]:  # no later frame refers to these
                    del loaded[idx]
            if behind is None:
                row, res = run_frame(task, shared, keep=results is not None)
                record(i, row, res, t_read)
                continue
            snap, result, seconds, failed = _analyse_frame(task, shared)
            depth = WRITES_IN_FLIGHT if result is None or result.n_particles <= SECOND_WRITE_MAX_PARTICLES else 1
            while len(pending) >= depth:  # the previous frames were written meanwhile
                k, fut, t = pending.popleft()
                record(k, fut.result(), None, t)
            if failed is not None:
                record(i, failed, None, t_read)
            else:
                pending.append((i, behind.submit(_finish_frame, task, snap, result, seconds), t_read))
            del snap, result, task
        while pending:
            k, fut, t = pending.popleft()
            record(k, fut.result(), None, t)
    finally:
        ahead.close()


def _one_numba_thread():
    import numba

    numba.set_num_threads(1)  # per thread: this thread's parallel kernels run on it alone


class _ReadAhead:
    """Reads frames on one thread of its own while the calling thread computes the current one.

    A serial series alternates reading (partly single-threaded Python and numpy, partly numba's
    parser) and computing; in line, the cores idle through part of each. Reading frame i+1
    beside frame i's computation keeps them busy. Reads are the same calls (same bytes in, same
    arrays out); a frame that cannot be read is not reported here: :meth:`take` returns None and
    the frame's own analysis reads it again and reports the error with the frame. At most the
    next frame (and its reference) are read ahead: memory stays bounded."""

    def __init__(self, sources):
        self.sources = sources
        self.futures: dict[int, object] = {}
        self.pool = None

    def _read(self, idx):
        t0 = time.perf_counter()
        src = self.sources[idx]
        try:
            snap = src.load()
            if src.snapshot is None:
                # in ascending id order, like the reference: the pairing in compute_strain then finds
                # the same ids in the same order (no gathers on the computing thread); the values and
                # their order in every result are the same whatever the order of the file's lines
                snap = _in_id_order(snap)
        except Exception:  # noqa: BLE001 - reported by the frame's own read
            snap = None
        return snap, time.perf_counter() - t0

    def start(self, indices):
        indices = [k for k in indices if k not in self.futures and self.sources[k].snapshot is None]
        # the reader's parser is a parallel numba kernel, launched beside the computation's
        if not indices or not parallel_launch_is_threadsafe():
            return
        if self.pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fem-strain-read",
                                           initializer=_one_numba_thread)
        for k in indices:
            self.futures[k] = self.pool.submit(self._read, k)

    def take(self, idx):
        """(snapshot or None, seconds its read took); read here when it was not read ahead."""
        fut = self.futures.pop(idx, None)
        if fut is None:
            return self._read(idx)
        return fut.result()

    def close(self):
        if self.pool is not None:
            for fut in self.futures.values():
                fut.cancel()
            self.pool.shutdown(wait=True)  # a read under way finishes (its lease is released)
            self.futures.clear()


def _run_accumulate(sources, reference, common, previous, overwrite, callback):
    """F_total(i) = F_inc(i) . F_total(i - k), composed per particle id, in the calling process."""
    from .strain import compute_strain

    k = 1 if reference == "previous" else reference
    outp = None if common["out"] is None else Path(common["out"])
    fields = common["fields"]
    scalars = _scalar_names(fields, common["rate_fields"] if common["rate"] else None)
    results = {} if outp is None else None
    rows = []
    totals: dict[int, tuple] = {}  # frame index -> (ids ascending, F_total (N, 2, 2)); last k only
    recent: dict[int, Snapshot] = {}  # the last k frames (the next increments' references)
    total = len(sources)
    first = None
    for i, src in enumerate(sources):
        seconds = {"read": 0.0, "compute": 0.0, "write": 0.0}
        snap = None
        try:
            t0 = time.perf_counter()
            snap = src.load()
            if i == 0:
                first = snap
            seconds["read"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            if i == 0:
                ids = np.sort(snap.ids)
                Ft = np.broadcast_to(np.eye(2), (ids.size, 2, 2)).copy()
                inc = None
            else:
                j = i - k if i >= k else 0
                ref = first if j == 0 else recent.get(j) or sources[j].load()
                inc = compute_strain(ref, snap, method=common["method"], fields=("F",),
                                     common_only=True, warn=False, **common["options"])
                if j not in totals:
                    raise InputError(f"the total deformation of frame {sources[j].name} is not available "
                                     "(it failed), so this frame cannot be accumulated")
                ids0, F0 = totals[j]
                pos = np.searchsorted(ids0, inc.ids)
                pos = np.minimum(pos, ids0.size - 1)
                have = ids0[pos] == inc.ids
                ids = inc.ids[have]
                Ft = np.einsum("nij,njk->nik", inc["F"][have], F0[pos[have]])
            totals[i] = (ids, Ft)
            recent[i] = snap
            for old in [m for m in totals if m <= i - k]:
                del totals[old]
            for old in [m for m in recent if m <= i - k]:
                del recent[old]
            result = _total_result(first, snap, ids, Ft, inc, common, fields)
            if common["rate"]:
                result = _merge_rate(result, snap, common["method"], common["rate_fields"], common["options"])
            seconds["compute"] = time.perf_counter() - t0
            prev = _skip(outp, src.name, common["format"], previous, overwrite)
            if prev is not None:
                row = prev
            else:
                if outp is not None:
                    t0 = time.perf_counter()
                    _write(result, output_path(outp, src.name, common["format"]), common["format"],
                           common["element_fields"])
                    seconds["write"] = time.perf_counter() - t0
                row = _row(src.name, snap, result, scalars, seconds)
            if results is not None:
                results[src.name] = result
        except Exception as e:  # noqa: BLE001 - reported in the row, the series goes on
            totals.pop(i, None)
            row = _row(src.name, snap, None, scalars, seconds, "failed", _message(e))
        rows.append(row)
        if callback:
            callback(i + 1, total, row)
    return rows, results


def _total_result(first, snap, ids, Ft, inc, common, fields):
    """StrainResult of an accumulated total deformation gradient (per particle, ascending id)."""
    _, ri, ci = pair_snapshots(first, snap, common_only=True)
    pid = first.ids[ri]
    order = np.argsort(pid)
    pid, ri, ci = pid[order], ri[order], ci[order]
    sel = np.searchsorted(pid, ids)
    X = first.positions[ri[sel]]
    x = snap.positions[ci[sel]]
    H = Ft - np.eye(2)
    h_fields = tuple(f for f in fields if f in FIELDS)
    values = evaluate(H, h_fields)
    values = {f: values[f] for f in h_fields}
    invalid = ~np.isfinite(H).all(axis=(1, 2))
    J = Ft[:, 0, 0] * Ft[:, 1, 1] - Ft[:, 0, 1] * Ft[:, 1, 0]
    flags = {"no_value": invalid, "inverted": ~invalid & (J <= 0)}
    mesh = None
    if inc is not None and inc.mesh is not None and np.array_equal(inc.ids, ids):
        mesh = TriMesh(points=X, triangles=inc.mesh.triangles)
    return StrainResult(ids=ids, method=common["method"], options=common["options"], values=values, flags=flags,
                        valid=~invalid, reference_positions=X, current_positions=x, mesh=mesh,
                        info={"accumulated": True})


__all__ += ["output_path", "run_frame"]
