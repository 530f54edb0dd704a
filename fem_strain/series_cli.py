"""``fem-strain series``: the strain of a whole run (see :func:`fem_strain.analyze_series`)."""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

from .errors import InputError
from .methods import DEFAULT_METHOD, method_names
from .result import RESULT_FORMATS

DASK_HINT = "install the optional Dask extra: pip install 'fem-strain[dask]' (dask + distributed)"


def add_series_parser(sub) -> None:
    s = sub.add_parser(
        "series", help="strain of every frame of a run (folder, files, glob or multi-frame dump)",
        description="Analyse a whole run: every frame against the first (total strain), against the previous "
        "frame or frame i-K (incremental), or against a fixed reference file. Writes DIR/<frame>.<format>, "
        "DIR/summary.csv (one row per frame), DIR/series.pvd (ParaView time series, for vtu) and, with --movie, "
        "DIR/FIELD.gif. Rerunning into DIR skips finished frames. Exit status 1 when any frame failed "
        "(all the others are still written), 2 for bad input.")
    s.add_argument("frames", metavar="FRAMES", nargs="+",
                   help="a run folder (reference.dump first, then every snapshot in natural order), files, "
                   "a glob such as 'run/snapshot_*.dump' (quoted), or one multi-frame dump")
    s.add_argument("--reference", default="first", metavar="first|previous|K|PATH",
                   help="first (default: total strain), previous (incremental), K (frame i against i-K), "
                   "or a reference snapshot file")
    s.add_argument("--accumulate", action="store_true",
                   help="with previous/K: compose the increments into the total against frame 0 along each "
                   "particle's path (large strain: each increment on its own reference mesh)")
    s.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"{', '.join(method_names())} (default: %(default)s; see 'fem-strain methods')")
    s.add_argument("--fields", default=None, help="comma-separated strain fields (default: the standard set)")
    s.add_argument("--rate", action="store_true",
                   help="add the strain-rate fields from vx vy (D11, D22, D12, dilatation_rate, shear_rate_max, "
                   "vorticity, L, D, W) on each frame's own configuration")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder")
    s.add_argument("--format", default="npz", choices=tuple(RESULT_FORMATS), help="per-frame output (default npz)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run on a local Dask cluster of N single-threaded worker processes (" + DASK_HINT + ")")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://HOST:8786 (workers need the same "
                   "filesystem paths)")
    s.add_argument("--movie", default=None, metavar="FIELD", help="also write DIR/FIELD.gif of this scalar field")
    s.add_argument("--vmin", type=float, default=None, help="lower colour limit of --movie (default: from the series)")
    s.add_argument("--vmax", type=float, default=None, help="upper colour limit of --movie (default: from the series)")
    s.add_argument("--fps", type=float, default=4.0, help="frames per second of --movie (default 4)")
    s.add_argument("--overwrite", action="store_true", help="redo frames whose output already exists")
    s.add_argument("--element-fields", nargs="?", const=True, default=False, metavar="NAMES",
                   help="also write per-triangle (FEM element) values in npz/vtu outputs: of every field, or "
                        "of the comma-separated NAMES (default: none; the triangles are still written)")
    s.add_argument("--common-only", action="store_true",
                   help="analyse the particles present in both frames instead of failing frames whose ids differ")
    s.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                   help="method option, repeatable (see 'fem-strain methods')")
    s.set_defaults(func=cmd_series)


def _reference(text: str):
    if text in ("first", "previous"):
        return text
    try:
        return int(text)
    except ValueError:
        return text


def _dask_client(workers, scheduler):
    if workers is None and scheduler is None:
        return None, None
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError(f"--workers/--scheduler need Dask: {DASK_HINT}") from None
    if scheduler is not None:
        return Client(scheduler), None
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    # one thread per worker process; numba inside each worker uses one thread too
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
    return Client(cluster), cluster


def _labels(frames, series):
    """Frame label text: step and, for a dem run folder, the shortening from its metrics.json.

    The shortening is the wall's displacement in the frame's own metres (the map's axes); a run
    at ``--scale`` below 1 records its full-size equivalent too (``shortening_m``), added in brackets."""
    short = {}
    if len(frames) == 1 and Path(frames[0]).is_dir():
        mpath = Path(frames[0]) / "metrics.json"
        try:
            records = json.loads(mpath.read_text())
        except (OSError, ValueError):
            records = []
        if isinstance(records, dict):  # {"run": ..., "snapshots": [...]}
            records = records.get("snapshots", [])
        for r in records if isinstance(records, list) else []:
            if isinstance(r, dict) and "file" in r and r.get("shortening_m") is not None:
                from .series import _frame_name

                try:
                    full = float(r["shortening_m"])
                    wall = float(r.get("wall_displacement_m", full))
                    short[_frame_name(str(r["file"]))] = (wall, full)
                except (InputError, TypeError, ValueError):
                    pass
    out = {}
    for r in series.summary:
        name = r["frame"]
        text = name
        if r.get("step", "") not in ("", None):
            text += f"   step {r['step']}"
        if name in short:
            wall, full = short[name]
            text += f"   shortening {100 * wall:.3g} cm"
            if not math.isclose(wall, full, rel_tol=1e-6, abs_tol=1e-12):
                text += f" ({100 * full:.3g} cm full size)"
        out[name] = text
    return out


def cmd_series(args) -> int:
    from . import analyze_series
    from .cli import _parse_options

    frames = args.frames if len(args.frames) > 1 else args.frames[0]
    fields = args.fields
    if args.movie:  # the movie's field must be in the outputs: check and add it before the run
        from .measures import DEFAULT_FIELDS, field_info
        from .rate import RATE_FIELDS

        if args.movie in RATE_FIELDS:
            if not args.rate:
                raise InputError(f"--movie {args.movie} is a strain-rate field: add --rate")
        else:
            field_info(args.movie)  # InputError listing the valid names
            names = list(DEFAULT_FIELDS) if fields is None else [f.strip() for f in fields.split(",") if f.strip()]
            if args.movie not in names:
                fields = ",".join(names + [args.movie])
    options = _parse_options(args.option)
    client, cluster = _dask_client(args.workers, args.scheduler)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="series", file=sys.stderr)

    def progress(done, total, row):
        if bar is not None:
            bar.total = total
            bar.set_postfix_str(f"{row['frame']} {row['status']}", refresh=False)
            bar.update(done - bar.n)

    t0 = time.perf_counter()
    try:
        series = analyze_series(frames, reference=_reference(args.reference), method=args.method, fields=fields,
                                accumulate=args.accumulate, out=args.out, format=args.format, client=client,
                                progress=progress, common_only=args.common_only, rate=args.rate,
                                overwrite=args.overwrite, element_fields=args.element_fields, **options)
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    wall = time.perf_counter() - t0
    for name, msg in series.failed.items():
        print(f"fem-strain series: frame {name} failed: {msg}", file=sys.stderr)
    written = [f"{len(series)} frame(s) as {args.format}", "summary.csv"]
    if args.format == "vtu":
        written.append("series.pvd")
    if args.movie:
        from .movie import write_movie

        gif = Path(args.out) / f"{args.movie}.gif"
        n = write_movie(series, args.movie, gif, vmin=args.vmin, vmax=args.vmax,
                        labels=_labels(args.frames, series), fps=args.fps)
        written.append(f"{gif.name} ({n} frames)")
    skipped = sum(r["status"] == "skipped" for r in series.summary)
    print(f"wrote {', '.join(written)} to {os.fspath(args.out)} in {wall:.1f} s"
          + (f"; {skipped} frame(s) already done, skipped" if skipped else "")
          + f"; {len(series.failed)} frame(s) failed")
    return 1 if series.failed else 0
