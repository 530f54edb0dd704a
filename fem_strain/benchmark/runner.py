"""The error-against-run-time report: every method, on manufactured deformations, at several resolutions.

``fem-strain bench [flags]`` calls :func:`bench_main`. For each combination of
layout, particle count, deformation, method and method option set, it runs
``compute_strain`` ``--repeats`` times and records, per field (``E11``,
``E22``, ``E12``, ``J``, ``distortion``):

* ``rms``, ``rms_interior``, ``rms_boundary``, ``max_error``: error against the
  closed-form field (:mod:`fem_strain.benchmark.deformations`), over the valid
  particles; the **boundary band** is the set of particles within
  ``BAND_SPACINGS = 2`` mean particle spacings of the reference domain's
  boundary (``Layout.boundary_distance``), the interior is the rest;
* ``time_s``: median wall time of the ``compute_strain`` call over the repeats
  (pairing, method and measures; the FEM mesh cache (``fem_strain.clear_mesh_cache()``)
  is cleared before every repeat, so the triangulation is counted);
* ``peak_mem_mb``: peak increase of the process resident set size (RSS) over
  its value before the call, sampled every 2 ms during the first repeat, after
  ``gc.collect()`` and glibc ``malloc_trim(0)`` so that memory freed by earlier
  runs is not silently reused; it includes numba, qhull and numpy
  allocations, and counts the inputs' pages touched for the first time
  (``mem_method = "rss_delta"``; ``"tracemalloc"`` where /proc is missing);
* ``n_flagged``: particles with an invalidating flag (NaN fields).

Method option sets (:data:`OPTION_SETS`): FEM recovery ``adaptive`` / ``ppr``
/ ``average`` / ``l2``; FD with MLS interpolation at grid spacing 0.5, 1, 2 x
the mean spacing, with IDW (k = 8) at 1 x, and ``paper``: the paper's own FD
procedure (:mod:`fem_strain.benchmark.paper_fd`, IDW of the 4 nearest, central
differences, copied edge rows), the FD yardstick; LSQ cutoff 1.5, 2, 3 x the
mean spacing. On the noisy deformations (``noisy_*``: a map plus random
non-affine displacements of 0.1 spacing) the **gauge sweep** is added
(:data:`GAUGE_SETS`, up to :data:`GAUGE_MAX_N` particles): FEM
``smoothing_factor`` 4-24, FD MLS support 6 and 12, LSQ cutoff 4-12 mean
spacings; :func:`gauge_table` prints error against that scale and the best
FEM / best LSQ ratio. The ``band2`` ... ``band20`` deformations are tanh shear
bands of that half-width in mean spacings (slip 0.1-0.3, dips 20-40 deg);
:func:`band_table` prints each recovery's error relative to FEM area
averaging, interior and boundary band. Particle counts are approximate (a
jittered lattice rounds to a square). The JSON (``--json``) is a list of
records, one per run and field::

    {"method", "options" (dict), "options_label", "deformation", "layout",
     "n_particles", "field", "rms", "rms_interior", "rms_boundary",
     "max_error", "time_s", "times_s" (all repeats), "peak_mem_mb",
     "mem_method", "n_flagged", "n_valid", "n_boundary", "band_m",
     "spacing_m", "gauge_spacings" (smoothing length / cutoff / MLS support in
     mean spacings, None for the FEM mesh recoveries and IDW), "repeats",
     "pareto" (on the error/time Pareto front of its deformation, layout and field)}
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import threading
import time

import numpy as np

from .._atomic import atomic_open
from ..errors import InputError
from .deformations import DEFORMATIONS, SPACING_DEFORMATIONS, exact_fields, get_deformation
from .errors import field_errors
from .layouts import LAYOUTS, make_layout
from .report import (BAND_SPACINGS, FIELDS, _mark_pareto, band_table, format_table, gauge_table,
                     markdown_table, pareto_front, pareto_summary)

__all__ = ["bench_main", "run_bench", "markdown_table", "band_table", "gauge_table", "option_sets", "FIELDS", "OPTION_SETS",
           "GAUGE_SETS", "BAND_SPACINGS", "pareto_front"]

log = logging.getLogger(__name__)

#: method -> list of (label, options); spacings are multiples of the layout's mean spacing.
#: ``{"procedure": "paper"}`` is not a compute_strain option: it runs the paper's FD procedure
#: (:mod:`fem_strain.benchmark.paper_fd`) as the FD yardstick.
OPTION_SETS = {
    "fem": [("adaptive", {"recovery": "adaptive"}), ("ppr", {"recovery": "ppr"}),
            ("average", {"recovery": "average"}), ("l2", {"recovery": "l2"})],
    "fd": [("mls h=1s", {"interpolation": "mls"}), ("mls h=0.5s", {"interpolation": "mls", "grid_factor": 0.5}),
           ("mls h=2s", {"interpolation": "mls", "grid_factor": 2.0}), ("idw h=1s", {"interpolation": "idw"}),
           ("paper", {"procedure": "paper"})],
    "lsq": [("rc=1.5s", {"cutoff_factor": 1.5}), ("rc=2s", {"cutoff_factor": 2.0}), ("rc=3s", {"cutoff_factor": 3.0})],
}
#: the gauge sweep, run on the noisy deformations only (in addition to OPTION_SETS): the
#: smoothing length (fem, fd) or cutoff (lsq) in mean spacings
GAUGE_SPACINGS = {"fem": (4.0, 8.0, 12.0, 16.0, 24.0), "fd": (6.0, 12.0), "lsq": (4.0, 6.0, 8.0, 12.0)}
GAUGE_SETS = {
    "fem": [(f"gauge={g:g}s", {"smoothing_factor": g}) for g in GAUGE_SPACINGS["fem"]],
    "fd": [(f"mls gauge={g:g}s", {"interpolation": "mls", "smoothing_factor": g}) for g in GAUGE_SPACINGS["fd"]],
    "lsq": [(f"rc={g:g}s", {"cutoff_factor": g}) for g in GAUGE_SPACINGS["lsq"]],
}

QUICK = dict(sizes=(1000, 10000), deformations=("nonlinear", "band4", "noisy_nonlinear"),
             layouts=("jittered", "packing"), repeats=1)
FULL = dict(sizes=(1000, 10000, 100000, 1000000),
            deformations=("nonlinear", "shear_band", "band2", "band4", "band10", "band20", "noisy_nonlinear",
                          "noisy_band10"),
            layouts=("packing", "jittered"), repeats=3)


#: the gauge sweep runs up to this many particles (a 24-spacing FEM gauge fits ~1800 particles per particle:
#: 90 s at 1e5 on the shared 2-core machine, it would be 15 min at 1e6)
GAUGE_MAX_N = 100_000


def option_sets(method, deformation, n_particles=0):
    """(label, options) of ``method`` run on ``deformation``: the standard sets, plus the gauge sweep on noisy maps."""
    sets = list(OPTION_SETS[method])
    if deformation.startswith("noisy_") and n_particles <= GAUGE_MAX_N:
        sets += GAUGE_SETS.get(method, [])
    return sets


def gauge_spacings(method, opts):
    """The observation scale of a run in mean spacings: smoothing length, cutoff, MLS support (None: the mesh patch)."""
    if method == "lsq":
        return float(opts.get("cutoff_factor", 2.0))
    if method == "fem":
        return opts.get("smoothing_factor")
    if method == "fd" and opts.get("interpolation", "mls") == "mls":
        from ..methods.fd import MLS_RADIUS_FACTOR

        return float(opts.get("smoothing_factor", MLS_RADIUS_FACTOR))
    return None


class _RSSSampler:
    """Peak RSS increase (MB) of this process while the block runs, sampled from /proc/self/statm."""

    def __init__(self, interval=0.002):
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self.ok = os.path.exists("/proc/self/statm")
        self._page = os.sysconf("SC_PAGE_SIZE") if self.ok else 1

    def _rss(self):
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self._page

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            self._stop.wait(self.interval)

    @staticmethod
    def _trim():
        """Hand freed heap memory back to the OS (glibc), so the next run's growth shows in RSS."""
        import gc

        gc.collect()
        try:
            import ctypes

            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):  # not glibc
            pass

    def __enter__(self):
        if self.ok:
            self._trim()
            self.base = self._rss()
            self.peak = self.base
            self._t = threading.Thread(target=self._run, daemon=True)
            self._t.start()
        else:
            import tracemalloc

            tracemalloc.start()
        return self

    def __exit__(self, *exc):
        if self.ok:
            self._stop.set()
            self._t.join()
            self.peak = max(self.peak, self._rss())
            self.mb = (self.peak - self.base) / 2**20
        else:
            import tracemalloc

            self.mb = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
        return False

    @property
    def method(self):
        return "rss_delta" if self.ok else "tracemalloc"


def _method_options(method, opts, spacing):
    o = dict(opts)
    if method == "fd" and "grid_factor" in o:
        o["grid_spacing"] = o.pop("grid_factor") * spacing
    return o


class _PaperResult:
    """The paper's FD procedure, dressed like a StrainResult for the error evaluation."""

    def __init__(self, X, x, fields):
        from ..measures import evaluate
        from .paper_fd import paper_fd_gradient

        H = paper_fd_gradient(X, x)
        self._values = evaluate(H, fields)
        self.valid = np.ones(X.shape[0], dtype=bool)

    def __getitem__(self, name):
        return self._values[name]


def _run_once(ref, cur, method, fields, mopts):
    if mopts.get("procedure") == "paper":
        return _PaperResult(ref.positions, cur.positions, fields)
    from ..strain import compute_strain

    return compute_strain(ref, cur, method=method, fields=fields, warn=False, **mopts)


def _clear_mesh_cache():
    from ..mesh import clear_mesh_cache

    clear_mesh_cache()


def run_bench(sizes, methods, deformations, layouts, repeats, seed=0, progress=True, fields=FIELDS):
    """Run the grid of cases; returns the list of records (see the module docstring)."""
    for m in methods:
        if m not in OPTION_SETS:
            raise InputError(f"unknown method {m!r}; valid methods: {', '.join(OPTION_SETS)}")
    for d in deformations:
        if d not in DEFORMATIONS:
            raise InputError(f"unknown deformation {d!r}; valid: {', '.join(DEFORMATIONS)}")
    for lay in layouts:
        if lay not in LAYOUTS:
            raise InputError(f"unknown layout {lay!r}; valid: {', '.join(LAYOUTS)}")
    runs = [(lay, n, d, m, label, opts)
            for lay in layouts for n in sizes for d in deformations
            for m in methods for label, opts in option_sets(m, d, n)]
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            # delay: no bar for a run that is over in a couple of seconds
            bar = tqdm(total=len(runs), file=sys.stderr, unit="run", delay=2.0, dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            bar = None
    # warm-up: load/compile every method's numba kernels once, so the first timed run is not penalised
    from ..snapshot import Snapshot

    for W in (make_layout("jittered", 400, seed=seed), make_layout("packing", 400, seed=seed)):
        ref = Snapshot(W.positions, radius=W.radius)
        for m in methods:
            for _, opts in OPTION_SETS[m] + GAUGE_SETS.get(m, [])[:1]:
                _run_once(ref, Snapshot(W.positions * 1.01), m, fields, _method_options(m, opts, W.spacing))
    records = []
    layout_cache = {}
    exact_cache = {}
    try:
        for lay, n, dname, method, label, opts in runs:
            if bar is not None:
                bar.set_description(f"{lay} {n:.0e} {dname} {method} {label}")
            if (lay, n) not in layout_cache:
                layout_cache.clear()  # keep one layout in memory (1e6 packings are large)
                exact_cache.clear()
                layout_cache[(lay, n)] = make_layout(lay, n, seed=seed)
            L = layout_cache[(lay, n)]
            X = L.positions
            deform = get_deformation(dname, spacing=L.spacing) if dname in SPACING_DEFORMATIONS else get_deformation(dname)
            key = (lay, n, dname)
            if key not in exact_cache:
                exact_cache[key] = (deform(X), exact_fields(deform, X, fields), L.boundary_distance(X))
            x, exact, bdist = exact_cache[key]
            ref = Snapshot(X, radius=L.radius) if L.radius is not None else Snapshot(X)
            cur = Snapshot(x)
            mopts = _method_options(method, opts, L.spacing)
            times = []
            mem = None
            result = None
            for rep in range(repeats):
                _clear_mesh_cache()
                result = None
                if rep == 0:
                    with _RSSSampler() as sampler:
                        t0 = time.perf_counter()
                        result = _run_once(ref, cur, method, fields, mopts)
                        times.append(time.perf_counter() - t0)
                    mem = sampler
                else:
                    t0 = time.perf_counter()
                    result = _run_once(ref, cur, method, fields, mopts)
                    times.append(time.perf_counter() - t0)
            n_flagged = int((~result.valid).sum())
            band = BAND_SPACINGS * L.spacing
            for f in fields:
                err = field_errors(result[f], exact[f], result.valid, bdist, band)
                records.append({
                    "method": method,
                    "options": opts,
                    "options_label": label,
                    "deformation": dname,
                    "layout": lay,
                    "n_particles": int(X.shape[0]),
                    "field": f,
                    "rms": err["rms"],
                    "rms_interior": err["rms_interior"],
                    "rms_boundary": err["rms_boundary"],
                    "max_error": err["max_error"],
                    "time_s": statistics.median(times),
                    "times_s": times,
                    "peak_mem_mb": mem.mb,
                    "mem_method": mem.method,
                    "n_flagged": n_flagged,
                    "n_valid": err["n_valid"],
                    "n_boundary": err["n_boundary"],
                    "band_m": band,
                    "spacing_m": L.spacing,
                    "gauge_spacings": gauge_spacings(method, opts),
                    "repeats": repeats,
                })
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    _mark_pareto(records)
    return records


def _parse_list(s, conv=str):
    return tuple(conv(v.strip()) for v in s.split(",") if v.strip())


def _parse_sizes(s):
    try:
        return _parse_list(s, lambda v: int(float(v)))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes takes comma-separated numbers like 1e3,1e4; got {s!r}") from None


def build_parser():
    p = argparse.ArgumentParser(
        prog="fem-strain bench",
        description="Error against run time of every strain method on manufactured deformations.",
    )
    p.add_argument("--quick", action="store_true",
                   help=f"small run for CI and the README (< 1 minute): sizes {QUICK['sizes']}, "
                        f"{','.join(QUICK['deformations'])}, {','.join(QUICK['layouts'])}, 1 repeat")
    p.add_argument("--json", metavar="PATH", help="write the records (one per run and field) as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="write the log-log error-vs-time plot (and, with noisy "
                   "deformations, PATH_gauge.png: error against the smoothing length / cutoff)")
    p.add_argument("--sizes", type=_parse_sizes, help="particle counts, e.g. 1e3,1e4,1e5,1e6")
    p.add_argument("--methods", type=_parse_list, help=f"methods, default {','.join(OPTION_SETS)}")
    p.add_argument("--deformations", type=_parse_list, help=f"deformations ({', '.join(DEFORMATIONS)})")
    p.add_argument("--layouts", type=_parse_list, help=f"layouts ({', '.join(LAYOUTS)})")
    p.add_argument("--repeats", type=int, help="timed repeats per run (median reported)")
    p.add_argument("--seed", type=int, default=0, help="layout seed")
    p.add_argument("--plot-deformation", help="deformation shown in the plot (default: the first)")
    p.add_argument("--plot-layout", help="layout shown in the plot (default: the first)")
    p.add_argument("--markdown", metavar="PATH", help="write the README table (N <= 1e5, nonlinear, first layout) as markdown")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def bench_main(argv: list[str] | None = None) -> int:
    """Error against run time of every strain method on manufactured deformations.

    ``fem-strain bench ARGV``: parses ``argv`` and returns the exit status.
    """
    # numba's OpenMP layer spins its idle threads by default: on a shared or
    # loaded machine that made 1e3-particle runs ~100x slower (120 ms instead
    # of 1.4 ms for FD). Passive waiting must be set before the first parallel
    # kernel runs; it does not slow the 1e6 runs measurably.
    p = build_parser()
    a = p.parse_args(argv)
    base = QUICK if a.quick else FULL
    sizes = a.sizes or base["sizes"]
    methods = a.methods or tuple(OPTION_SETS)
    deformations = a.deformations or base["deformations"]
    layouts = a.layouts or base["layouts"]
    repeats = a.repeats if a.repeats is not None else base["repeats"]
    if repeats < 1:
        p.error("--repeats must be >= 1")
    try:
        records = run_bench(sizes, methods, deformations, layouts, repeats, seed=a.seed, progress=not a.no_progress)
    except InputError as e:
        p.error(str(e))
    print(f"fem-strain bench: RMS error of each field against the exact solution; time_s = median of {repeats} "
          f"compute_strain call(s); MB = peak RSS increase; int/bnd = mean over fields of the interior / "
          f"boundary-band ({BAND_SPACINGS:g} spacings) RMS")
    print(format_table(records))
    print(pareto_summary(records))
    for extra in (band_table(records), gauge_table(records)):
        if extra:
            print()
            print(extra)
    if a.json:
        with atomic_open(a.json, "w") as fh:
            json.dump(records, fh, indent=1)
        print(f"wrote {a.json}")
    if a.markdown:
        md = markdown_table(records, deformation="nonlinear" if "nonlinear" in deformations else deformations[0],
                            layout=layouts[0])
        for extra in (band_table(records, markdown=True), gauge_table(records, markdown=True)):
            if extra:
                md += "\n\n" + extra
        with atomic_open(a.markdown, "w") as fh:
            fh.write(md + "\n")
        print(f"wrote {a.markdown}")
    if a.plot:
        from .plot_report import plot_report

        plot_report(records, a.plot, deformation=a.plot_deformation, layout=a.plot_layout)
        print(f"wrote {a.plot}")
        if any(r["deformation"].startswith("noisy_") for r in records):
            from .plot_report import plot_gauge

            root, ext = os.path.splitext(a.plot)
            gauge_png = f"{root}_gauge{ext or '.png'}"
            plot_gauge(records, gauge_png, layout=a.plot_layout)
            print(f"wrote {gauge_png}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(bench_main())
