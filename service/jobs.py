"""The work of one request, run in a worker thread (never on the event loop).

Everything here is synchronous and CPU-bound: parse the two uploads with the
library's readers (under ``ReadLimits`` built from the settings for this request),
check the job's memory budget from the particle count and the options
(``fem_strain.methods.budget``) before anything big is allocated,
``compute_strain``, and encode the response with the library's writers
(``StrainResult.to_vtu`` / ``to_csv`` / ``npz_arrays`` into the response's pieces, ``plot.png_bytes``) or :mod:`service.encode` for JSON.
Between these stages, and between the library's own steps inside ``compute_strain``
(its ``on_stage`` hook: pairing, mesh, gradient, recovery, measures for FEM), the job
looks at its :class:`JobControl`: a client that went away or a job past
``FEM_STRAIN_MAX_JOB_S`` stops there and frees its slot. Uploads stay in memory: nothing from a
request ever becomes a path on disk (the VTU reader's own temporary file is
created and removed by the library).
"""
from __future__ import annotations

import base64
import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from dataclasses import field as dataclass_field

# fem_strain sets OMP_WAIT_POLICY=PASSIVE before numba's first parallel launch: spinning OpenMP
# threads would steal the CPU from the other job and the event loop on a small shared server.
import fem_strain
from fem_strain.numba_config import parallel_launch_is_threadsafe
from fem_strain import InputError
from fem_strain.methods.budget import check_job
from fem_strain.measures import field_info

from .config import Settings
from .encode import dumps, result_json
from .multipart import UploadFile, UploadStopped
from .stream import BodyPieces, npz_size, write_npz

__all__ = ["Upload", "StrainJob", "JobControl", "JobStopped", "JobFailed", "ReadAhead", "run_strain", "run_plot",
           "OUTPUT_TYPES", "STREAMED_OUTPUTS", "NUMERIC_FAILURES"]

#: output name -> (media type, file suffix)
OUTPUT_TYPES = {"json": ("application/json", ".json"),
                **{fmt: (media, "." + fmt) for fmt, media in fem_strain.RESULT_FORMATS.items()}}
PLOT_TYPES = {"png": ("image/png", ".png"), "json": ("application/json", ".json")}

_numba_lock = threading.Lock()
log = logging.getLogger(__name__)


@dataclass
class Upload:
    """One uploaded file: form field name, client's file name (only ever shown in messages), its bytes
    (a view of the request body, read without copying it whole), format."""

    field: str
    filename: str | None
    data: bytes | memoryview
    format: str
    frame: int = 0
    columns: dict | None = None  # column roles (``columns=`` of read_snapshot)
    plane: str | None = None  # projection of 3D data (``plane=`` of read_snapshot)
    offset: int = -1  # where ``data`` starts in the request body (-1: not known)

    @property
    def source(self) -> str:
        return f"{self.field} file {self.filename!r}" if self.filename else f"{self.field} upload"

    def read_as(self) -> tuple:
        """What a read of this upload depends on: equal tuples, the same snapshot (or the same error).
        (Both uploads of a request are views of its one body: ``offset`` and length say which bytes.)"""
        return (self.field, self.filename, self.format, self.frame, self.columns, self.plane, self.offset,
                len(self.data))


@dataclass
class StrainJob:
    reference: Upload
    current: Upload
    method: str
    fields: str | None
    options: dict
    common_only: bool
    output: str
    started: float  # time.perf_counter() when the request arrived
    #: (stage, seconds) of receiving and splitting the upload, for the ``Server-Timing`` header
    upload_timings: list = dataclass_field(default_factory=list)
    #: per-triangle fields of the response (the writers' ``element=``, normalised by
    #: :func:`fem_strain.result.check_element_fields`): none unless the request asks
    element: object = ()
    #: where a streamed output (:data:`STREAMED_OUTPUTS`) is written while it is sent; None: in one piece
    stream: object = None
    #: the :class:`ReadAhead` of one of the two uploads (started while the request still arrived, and
    #: read exactly as this job would read it), or None
    read_ahead: object = None


#: arithmetic or array sizes blown up by extreme input values or options (``fd grid_spacing=1e308`` ->
#: OverflowError, ``=1e9`` -> numpy "array is too big"): the request's fault, not a bug
NUMERIC_FAILURES = (ValueError, OverflowError, ZeroDivisionError, FloatingPointError)


class JobFailed(Exception):
    """A library exception (or MemoryError, a numeric failure) of a job, with the context that
    :func:`service.errors.from_library` needs to map it to HTTP: which upload, which options."""

    def __init__(self, error: BaseException, *, upload: Upload | None = None, options: dict | None = None):
        super().__init__(str(error))
        self.error = error
        self.upload = upload
        self.options = options


class JobStopped(Exception):
    """The job was stopped between two stages (``reason``: "disconnect" or "timeout")."""

    def __init__(self, reason: str, stage: str):
        super().__init__(f"{reason} before {stage}")
        self.reason = reason
        self.stage = stage


class JobControl:
    """Shared between the request's event-loop side and its worker thread.

    The event loop calls :meth:`stop` (client disconnected, or the wall-clock
    limit passed); the worker calls :meth:`check` between stages and stops
    there. ``deadline`` is a ``time.monotonic()`` value."""

    def __init__(self, deadline: float):
        self.deadline = deadline
        self._reason = None
        self._event = threading.Event()
        self.stage = "queued"
        #: (stage, seconds) of the stages done, for the ``Server-Timing`` response header
        self.timings: list[tuple[str, float]] = []
        self._t = time.perf_counter()

    def stop(self, reason: str) -> None:
        if self._reason is None:
            self._reason = reason
        self._event.set()

    @property
    def stopped(self) -> bool:
        return self._event.is_set()

    def mark(self, stage: str) -> None:
        """Record that ``stage`` starts now (closing the timing of the previous one)."""
        now = time.perf_counter()
        if self.stage != "queued":
            self.timings.append((self.stage, now - self._t))
        self._t = now
        self.stage = stage

    def check(self, stage: str) -> None:
        """Raise JobStopped if the job must not go on to ``stage``."""
        self.mark(stage)
        self._raise_if_stopped(stage)

    def step_done(self, step: str) -> None:
        """The library's ``on_stage`` hook (``compute_strain(..., on_stage=control.step_done)``): raise
        JobStopped after ``step`` inside the current stage if the job must stop, so that a disconnected
        or expired job frees its slot within one step of the computation, not at its end."""
        self._raise_if_stopped(f"{self.stage} (after its {step} step)")

    def _raise_if_stopped(self, where: str) -> None:
        if not self._event.is_set() and time.monotonic() > self.deadline:
            self.stop("timeout")
        if self._event.is_set():
            raise JobStopped(self._reason, where)


def _read(up: Upload, settings: Settings, stop: threading.Event | None = None):
    try:
        return fem_strain.read_snapshot(UploadFile(up.data, up.source, stop), format=up.format, frame=up.frame,
                                        columns=up.columns, plane=up.plane, limits=settings.read_limits())
    except InputError as e:  # ReadError, ReadLimitError, or a reader option refused
        raise JobFailed(e, upload=up) from None


class ReadAhead:
    """The read of one upload started while the rest of its request still arrives.

    The route starts it (:meth:`run`, in a thread of the read-ahead pool: ``FEM_STRAIN_MAX_READ_AHEAD``
    at once, default 0: off; never a job slot, which is taken only once the whole upload is in) as soon as the
    upload's part of the body is complete, and the job takes its result (:meth:`take`) instead of
    reading the file itself, when the whole form reads that upload the same way
    (:meth:`Upload.read_as`). The read is the job's own ``_read``: the same ``ReadLimits``
    (decompressed bytes, particles, line length, NPZ members) built from the settings for this
    request. Its error is kept and raised by :meth:`take`, where the job would have read the file,
    so a request gets the same answer as without it. :meth:`stop` (a request that fails, goes
    away or does not use it) ends the read at its next read of the upload (``UploadStopped``),
    and the snapshot is dropped."""

    def __init__(self, upload: Upload, settings: Settings, on_release=None):
        self.upload = upload
        self._settings = settings
        self._stop = threading.Event()
        self._done = threading.Event()
        self._snapshot = None
        self._error = None
        #: seconds the read took (None until it ends), for the ``Server-Timing`` header
        self.seconds = None
        # called once (from any thread) when its result is handed to the job or dropped: until then the
        # snapshot is held, so the read-ahead slot is too (the route frees it after both this and the read)
        self._on_release = on_release
        self._released = threading.Lock()

    def _release(self) -> None:
        if self._on_release is not None and self._released.acquire(blocking=False):
            self._on_release()

    def run(self) -> None:
        """Read the upload (in a worker thread, on one core: the event loop still receives the rest of
        the request on the other); never raises."""
        t0 = time.perf_counter()
        try:
            with _one_thread():
                self._snapshot = _read(self.upload, self._settings, self._stop)
        except UploadStopped:
            pass
        except BaseException as e:  # noqa: BLE001 - the job raises it where it reads this file
            self._error = e
        finally:
            self.seconds = time.perf_counter() - t0
            self._done.set()
            if self._stop.is_set():
                self._snapshot = self._error = None  # nobody will take it

    def stop(self) -> None:
        self._stop.set()
        if self._done.is_set():
            self._snapshot = self._error = None
        self._release()

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def take(self, control: JobControl):
        """The snapshot (or the read's error), once the read ends; a job stopped meanwhile stops here.
        The snapshot is the job's from then on (this object lets go of it)."""
        while not self._done.wait(0.02):
            control.step_done("read-ahead")
        snapshot, error = self._snapshot, self._error
        self._snapshot = self._error = None
        self._release()
        if error is not None:
            raise error
        if snapshot is None:  # stopped before it ended (not by this job): read it here
            return _read(self.upload, self._settings)
        return snapshot


@contextmanager
def _one_thread():
    """numba's parallel kernels (the text parsers) on one thread in the calling thread (numba's thread
    count is per calling thread): for a read that runs beside another one, or beside the receipt."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _read_both(job: StrainJob, settings: Settings, control: JobControl):
    """The two snapshots; the reference's error is raised before the current's, as when read in turn.
    With a read-ahead still running, the other file is read meanwhile (its error held until then)."""
    ahead = job.read_ahead
    early = {}
    try:
        if ahead is not None and not ahead.finished:
            other = job.current if ahead.upload.field == "reference" else job.reference
            control.check(f"reading the {other.field} file")
            try:
                with _one_thread():  # beside the read ahead, which has the other core
                    early[other.field] = _read(other, settings)
            except JobFailed as e:
                early[other.field] = e
        out = []
        for up in (job.reference, job.current):
            if up.field in early:
                got = early.pop(up.field)
                if isinstance(got, JobFailed):
                    raise got
                out.append(got)
                continue
            control.check(f"reading the {up.field} file")
            out.append(ahead.take(control) if ahead is not None and ahead.upload.field == up.field
                       else _read(up, settings))
        return out
    finally:
        if ahead is not None:
            ahead.stop()  # (a no-op once taken) a job that stopped or failed first does not leave it running


def _check_budget(job: StrainJob, settings: Settings, ref) -> None:
    """JobTooLarge before anything is allocated when the options would cost more than the budget."""
    # the uploads are already in memory and count against the job
    held = len(job.reference.data) + len(job.current.data)
    try:
        check_job(job.method, ref.positions, max_bytes=max(settings.max_job_bytes - held, 0),
                  max_pairs=settings.max_pairs, **job.options)
    except InputError:  # JobTooLarge, or an option refused
        raise
    except NUMERIC_FAILURES as e:
        raise JobFailed(e, options=job.options) from None


def _compute(job: StrainJob, settings: Settings, fields, control: JobControl | None = None):
    control = control or JobControl(float("inf"))
    ref, cur = _read_both(job, settings, control)
    control.check("checking the job budget")
    _check_budget(job, settings, ref)
    control.check("computing strain")
    try:
        if parallel_launch_is_threadsafe():
            return fem_strain.compute_strain(ref, cur, job.method, fields, common_only=job.common_only,
                                             warn=False, on_stage=control.step_done, **job.options)
        with _numba_lock:
            return fem_strain.compute_strain(ref, cur, job.method, fields, common_only=job.common_only,
                                             warn=False, on_stage=control.step_done, **job.options)
    except InputError:
        raise
    except MemoryError as e:  # options that ask for a huge grid/neighbourhood, or a file too big for this server
        raise JobFailed(e) from None
    except NUMERIC_FAILURES as e:
        # (InputError, a ValueError, is re-raised above.) The request's fault, so 422, but logged with the
        # traceback, because the library should have refused the value itself with an InputError
        log.warning("numeric failure in compute_strain (method %s, options %s)", job.method, job.options,
                    exc_info=True)
        raise JobFailed(e, options=job.options) from None


#: outputs whose body is written straight into the response while it is sent (see :mod:`service.stream`)
STREAMED_OUTPUTS = frozenset({"npz"})


def run_strain(job: StrainJob, settings: Settings, control: JobControl | None = None) -> tuple[bytes, str, str, int]:
    """-> (body, media type, download file name, n_particles); ``body`` is a
    :class:`service.stream.BodyPieces` (the bytes of ``result.to_bytes(output)``, unjoined).

    With ``job.stream`` (a :class:`service.stream.BodyStream`) and a streamed output, the body is
    written into the stream instead (``body`` is then None): :meth:`~service.stream.BodyStream.begin`
    is called with ``(media type, file name, n_particles, the stages so far, the body's length or
    None)`` once the strain is computed, and the stream is finished (or failed) before this returns."""
    result = _compute(job, settings, job.fields, control)  # job.element suits job.method (checked by the form)
    if control is not None:
        control.check("encoding the response")
    media, suffix = OUTPUT_TYPES[job.output]
    fname = f"strain{suffix}"
    stream = job.stream if job.output in STREAMED_OUTPUTS else None
    if stream is not None:
        arrays = result.npz_arrays(job.element)  # what to_npz writes; its length is known before a byte is written
        size = npz_size(arrays)
        stream.begin((media, fname, result.n_particles, list(control.timings) if control is not None else [], size))
        try:
            write_npz(stream, arrays)  # = result.to_npz(stream) (numpy.savez), from the same arrays
            stream.finish(size)
        except BaseException as e:  # JobStopped (client gone, time out) or a failure: the body is cut short
            stream.fail(e)
            raise
        return None, media, fname, result.n_particles
    try:
        if job.output == "json":
            body = result_json(result, elapsed_s_fn=lambda: time.perf_counter() - job.started, element=job.element)
        else:  # as pieces: the body is never copied into one growing buffer
            body = BodyPieces()
            if job.output == "npz":
                write_npz(body, result.npz_arrays(job.element))  # = result.to_npz(body, element=...), no array copies
            elif job.output == "vtu":
                result.to_vtu(body, element=job.element)  # each array's base64 text one piece
            else:
                result.to_csv(body)  # pieces of a few thousand rows
            body.finish()
    except MemoryError as e:
        raise JobFailed(e) from None
    return body, media, fname, result.n_particles


def _scalar_defaults(method: str) -> list[str]:
    return [f for f in fem_strain.DEFAULT_FIELDS if field_info(f).kind == "scalar"]


def run_plot(job: StrainJob, settings: Settings, field: str, configuration: str, scale: dict | None = None,
             control: JobControl | None = None) -> tuple[bytes, str, str, int]:
    """A PNG of ``field`` on the deformed (or reference) configuration, or JSON with it base64-encoded
    and the summary statistics of ``job.fields`` (default: the plotted field and the scalar defaults).
    ``scale``: ``vmin`` / ``vmax`` / ``cmap`` of :func:`fem_strain.plot.plot_field` (validated by the form)."""
    from fem_strain.plot import png_bytes

    info = field_info(field)  # InputError for an unknown name
    if info.kind != "scalar":
        raise InputError(f"field {field!r} is a tensor; plot one of its components (e.g. E11, E12) or a scalar")
    if job.fields is None:
        names = [field] + [f for f in _scalar_defaults(job.method) if f != field]
    else:
        names = [field] + [f.strip() for f in job.fields.split(",") if f.strip() and f.strip() != field]
    result = _compute(job, settings, tuple(names), control)
    if control is not None:
        control.check("drawing the plot")
    png = png_bytes(result, field, configuration=configuration, **(scale or {}))
    if job.output == "png":
        return png, "image/png", f"{field}.png", result.n_particles
    doc = {
        "n_particles": result.n_particles,
        "method": result.method,
        "field": field,
        "configuration": configuration,
        "image_png_base64": base64.b64encode(png).decode("ascii"),
        "summary": result.summary(),
        "n_invalid": int((~result.valid).sum()),
        "flags": {k: int(v.sum()) for k, v in result.flags.items()},
        "warnings": list(result.warnings),
        "elapsed_s": round(time.perf_counter() - job.started, 6),
    }
    return dumps(doc), "application/json", f"{field}.json", result.n_particles
