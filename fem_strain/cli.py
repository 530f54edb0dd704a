"""The ``fem-strain`` command.

    fem-strain demo                       embedded example: strain of a known deformation, VTU + PNG
    fem-strain analyze REF CUR            strain between two particle files
    fem-strain series FRAMES --out DIR    strain of every frame of a run (summary, ParaView .pvd, --movie)
    fem-strain bench [--quick]            error against run time of every method
    fem-strain serve [--host] [--port]    the HTTP service (contributed by the ``service`` package)
    fem-strain formats | methods          what can be read and computed

Exit codes: 0 success, 2 bad input or usage (message on stderr, no traceback); ``series``: 1 when
any frame failed (all the others are written).

Other packages contribute subcommands through the entry-point group
``fem_strain.commands`` (``[project.entry-points."fem_strain.commands"]`` in
their ``pyproject.toml``): the name is the subcommand, the value a function
``main(argv: list[str]) -> int`` that parses its own flags (``argv`` is what
follows the subcommand) and returns the exit status; the first line of its
docstring is the subcommand's help. ``fem-strain bench`` is dispatched the same
way, so that this module never imports the packages layered above it.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from pathlib import Path

from .benchmark import DEFORMATIONS, LAYOUTS
from .errors import InputError
from .methods import DEFAULT_METHOD, method_names
from .result import CONFIGURATIONS, RESULT_FORMATS

OUTPUT_SUFFIXES = tuple("." + fmt for fmt in RESULT_FORMATS)

log = logging.getLogger(__name__)

#: the entry-point group of the subcommands other packages contribute
COMMAND_GROUP = "fem_strain.commands"
#: subcommands of this package that parse their own flags: name -> "module:function"
OWN_FLAG_COMMANDS = {"bench": "fem_strain.benchmark.runner:bench_main"}


def _parse_options(pairs):
    opts = {}
    for p in pairs or ():
        if "=" not in p:
            raise InputError(f"--option expects KEY=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        k = k.strip().replace("-", "_")
        opts[k] = None if v.strip().lower() == "none" else v.strip()
    return opts


def _check_output_path(path, suffixes, flag) -> Path:
    """InputError, before any work, for an output name the command cannot write."""
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise InputError(f"{flag} must end in one of {', '.join(suffixes)}, got {out.name!r}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{flag}: folder {str(parent)!r} does not exist (for {str(out)!r})")
    if out.is_dir():
        raise InputError(f"{flag}: {str(out)!r} is a folder, not a file name")
    return out


def _print_summary(result, file=None):
    file = file or sys.stdout
    summ = result.summary()
    print(f"{'field':<12}{'min':>13}{'median':>13}{'max':>13}{'mean':>13}", file=file)
    for name, s in summ.items():
        if s.get("count", 0) == 0:
            print(f"{name:<12}{'(no valid values)':>52}", file=file)
            continue
        print(f"{name:<12}{s['min']:>13.5g}{s['median']:>13.5g}{s['max']:>13.5g}{s['mean']:>13.5g}", file=file)


def _warm_up(method):
    """Run the kernels once on a tiny cloud so reported timings exclude numba's one-time compilation."""
    from . import compute_strain
    from .benchmark import make_layout

    print("loading the numba kernels (compiled on first use: about 25 s of CPU time once, longer on a busy "
          "machine; cached afterwards)...",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    small = make_layout("packing", 200, seed=0)
    compute_strain(small.positions, small.positions * 1.01, method=method, warn=False)
    dt = time.perf_counter() - t0
    if dt > 2.0:
        print(f"kernels compiled in {dt:.0f} s (cached for later runs)", file=sys.stderr)


def cmd_demo(args) -> int:
    from . import compute_strain
    from .benchmark import exact_fields, field_errors, get_deformation, make_layout
    from .plot import plot_fields
    from .snapshot import Snapshot

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _warm_up(args.method)
    t0 = time.perf_counter()
    layout = make_layout(args.layout, args.n, seed=args.seed)
    deformation = get_deformation(args.deformation)
    ref = Snapshot(layout.positions, radius=layout.radius)
    cur = Snapshot(deformation(layout.positions), radius=layout.radius)
    t_build = time.perf_counter() - t0
    fields = ("F", "E", "E11", "E22", "E12", "J", "distortion", "shear_max", "rotation")
    result = compute_strain(ref, cur, method=args.method, fields=fields, warn=False)
    vtu = out / "demo.vtu"
    png = out / "demo.png"
    result.to_vtu(vtu)
    plot_fields(result, ("E11", "E22", "E12", "J"), png)
    exact = exact_fields(deformation, result.reference_positions, ("E11", "E22", "E12", "J", "distortion"))
    bd = layout.boundary_distance(result.reference_positions)
    print(f"fem-strain demo: {result.n_particles} particles ({args.layout} layout), "
          f"'{deformation.name}' deformation ({deformation.description}), method {args.method}")
    print(f"built the example in {t_build:.2f} s; strain computed in {result.timings['total']:.3f} s "
          f"({', '.join(f'{k} {v:.3f}' for k, v in result.timings.items() if k != 'total')})")
    print(f"{'field':<12}{'RMS error':>12}{'interior':>12}{'boundary':>12}{'max error':>12}{'exact range':>24}")
    for name, ex in exact.items():
        e = field_errors(result[name], ex, result.valid, bd, 2.0 * layout.spacing)
        rng = f"[{ex.min():.3g}, {ex.max():.3g}]"
        print(f"{name:<12}{e['rms']:>12.3e}{e['rms_interior']:>12.3e}{e['rms_boundary']:>12.3e}{e['max_error']:>12.3e}{rng:>24}")
    print(_counts_line(result))
    for w in result.warnings:
        print(f"warning: {w}")
    print(f"wrote {vtu.resolve()}  (open in ParaView; point and cell data: {', '.join(result.fields)})")
    print(f"wrote {png.resolve()}  (E11, E22, E12, J on the deformed configuration)")
    return 0


def _counts_line(result) -> str:
    """Valid / flagged (by reason) / inverted counts that agree with each other and with the warnings."""
    c = result.flag_counts()
    parts = [f"{name} {k} ({'values kept' if name in c['kept_flags'] else 'NaN'})"
             for name, k in c["by_flag"].items() if k]
    line = f"valid (with values) {c['valid']} of {c['n']}; flagged {c['flagged']}"
    return line + (": " + ", ".join(parts) if parts else "")


def _plot_request(args, method):
    """The names --plot draws (fields, or particle attributes checked once the files are read)."""
    from .measures import FIELDS, METHOD_FIELDS, field_info, resolve_fields

    names = args.plot_fields or args.plot_field
    if not args.plot:
        if names or args.vmin is not None or args.vmax is not None or args.cmap or args.percentile is not None:
            given = [f for f, v in (("--plot-fields", args.plot_fields), ("--plot-field", args.plot_field),
                                    ("--vmin", args.vmin), ("--vmax", args.vmax), ("--cmap", args.cmap),
                                    ("--percentile", args.percentile)) if v is not None]
            raise InputError(f"{', '.join(given)} only apply to a map: add --plot FILE.png")
        return ()
    if args.plot_fields and args.plot_field:
        raise InputError("give --plot-fields (one or several) or --plot-field, not both")
    if not names:
        return ()
    names = tuple(dict.fromkeys(n.strip() for n in names.split(",") if n.strip()))
    fields = [n for n in names if (n in FIELDS and not n.startswith("_")) or n in METHOD_FIELDS]
    if fields:
        resolve_fields(fields, method)  # e.g. d2min with fem
    tensors = [f for f in fields if field_info(f).kind != "scalar"]
    if tensors:
        raise InputError(f"cannot map tensor field(s) {', '.join(tensors)}: plot a component "
                         "(e.g. E11, E12) or a scalar (J, distortion...)")
    return names


def _check_plot_attributes(names, ref, cur, method, common_only):
    """Names of --plot-fields that are no field must be particle attributes of the files (all reported at once)."""
    from .errors import did_you_mean
    from .measures import FIELDS, METHOD_FIELDS, public_fields

    others = [n for n in names if not ((n in FIELDS and not n.startswith("_")) or n in METHOD_FIELDS)]
    if not others:
        return
    from .result import paired_attributes
    from .snapshot import pair_snapshots

    ids, ri, ci = pair_snapshots(ref, cur, common_only=common_only)  # cheap next to the strain
    attrs = list(paired_attributes(ref, ri, cur, ci)[0])  # exactly the names the result will carry
    if ref.radius is not None:
        attrs.append("radius")
    unknown = [n for n in others if n not in attrs]
    if unknown:
        valid = public_fields(method)
        raise InputError(
            f"--plot-fields: unknown field{'s' if len(unknown) > 1 else ''} or particle attribute"
            f"{'s' if len(unknown) > 1 else ''} " + ", ".join(f"{n!r}{did_you_mean(n, valid + attrs)}" for n in unknown)
            + f"; valid fields: {', '.join(valid)}; attributes in these files: {', '.join(attrs) or 'none'}")


def cmd_analyze(args) -> int:
    from . import compute_strain, read_snapshot
    from .measures import FIELDS, METHOD_FIELDS, resolve_fields

    # every check that needs no data comes first: a bad flag must not cost a long computation
    out = _check_output_path(args.out, OUTPUT_SUFFIXES, "--out") if args.out else None
    png = _check_output_path(args.plot, (".png",), "--plot") if args.plot else None
    fields = resolve_fields(args.fields, args.method)
    plot_names = _plot_request(args, args.method)
    if png is not None:
        from .plot import check_scale_options

        check_scale_options(vmin=args.vmin, vmax=args.vmax, cmap=args.cmap,
                            percentile=99.0 if args.percentile is None else args.percentile)
        # a mapped field that was not requested is computed too (attributes come with every result)
        fields = fields + tuple(f for f in plot_names if f not in fields and (f in FIELDS or f in METHOD_FIELDS))
    opts = _parse_options(args.option)

    ref = read_snapshot(args.reference, format=args.format, frame=args.ref_frame, columns=args.columns,
                        plane=args.plane)
    cur = read_snapshot(args.current, format=args.format, frame=args.frame, columns=args.columns,
                        plane=args.plane)
    _check_plot_attributes(plot_names, ref, cur, args.method, args.common_only)  # after reading, before computing
    result = compute_strain(ref, cur, method=args.method, fields=fields, common_only=args.common_only,
                            warn=False, **opts)
    print(f"{result.n_particles} particles, method {result.method}, {result.timings['total']:.3f} s; "
          + _counts_line(result))
    _print_summary(result)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if out is not None:
        result.write(out, configuration=args.configuration)
        print(f"wrote {out.resolve()} ({args.configuration} configuration)")
    if png is not None:
        from .plot import plot_fields

        names = plot_names or (next((f for f in ("E12", "J", "E11") if f in result.fields),
                                    None) or next(f for f in result.fields if result[f].ndim == 1),)
        plot_fields(result, names, png, configuration=args.configuration, vmin=args.vmin, vmax=args.vmax,
                    cmap=args.cmap, percentile=99.0 if args.percentile is None else args.percentile)
        print(f"wrote {png.resolve()} ({', '.join(names)} on the {args.configuration} configuration)")
    return 0


def cmd_formats(args) -> int:
    from . import formats

    print(f"{'format':<14}{'read':<6}{'write':<7}extensions")
    for f in formats():
        print(f"{f['name']:<14}{'yes' if f['can_read'] else 'no':<6}{'yes' if f['can_write'] else 'no':<7}"
              f"{' '.join(f['extensions'])}")
    return 0


def cmd_methods(args) -> int:
    from .measures import DEFAULT_FIELDS
    from .methods import describe_methods

    for m in describe_methods():
        print(f"{m['name']}: {m['description']}")
        for o in m["options"]:
            extra = f" (one of {', '.join(o['choices'])})" if "choices" in o else ""
            print(f"    {o['name']}={o['default']!r}: {o['description']}{extra}")
        print(f"    fields: {', '.join(m['fields'])}")
    print(f"default fields: {', '.join(DEFAULT_FIELDS)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fem-strain",
        description="Finite strain of 2D particle (DEM) simulations: deformation gradient F, Green-Lagrange E, "
        "J = det F, distortion and more, by FEM (scikit-fem), finite differences or local least squares.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    d = sub.add_parser("demo", help="strain of an embedded example with a known deformation; writes VTU and PNG",
                       description="Build a particle cloud, deform it by a map with a closed-form deformation "
                       "gradient, compute the strain and print the error against the exact solution.")
    d.add_argument("--out", default="fem_strain_demo", help="output folder (default: %(default)s)")
    d.add_argument("--n", type=int, default=20000, help="number of particles (default: %(default)s)")
    d.add_argument("--layout", default="packing", choices=tuple(LAYOUTS),
                   help="particle layout (default: %(default)s, an irregular polydisperse disk packing)")
    d.add_argument("--deformation", default="nonlinear",
                   choices=tuple(DEFORMATIONS),
                   help="manufactured deformation (default: %(default)s)")
    d.add_argument("--method", default=DEFAULT_METHOD, choices=method_names(),
                   help="strain method (default: %(default)s)")
    d.add_argument("--seed", type=int, default=0, help="random seed of the layout (default: %(default)s)")
    d.set_defaults(func=cmd_demo)

    a = sub.add_parser("analyze", help="strain between a reference and a current particle file",
                       description="Read two snapshots (LAMMPS/LIGGGHTS dump, CSV, whitespace table, XYZ, NPZ, VTU; see 'fem-strain "
                       "formats'), pair particles by id and compute the strain of CUR relative to REF.")
    a.add_argument("reference", metavar="REF", help="reference snapshot file")
    a.add_argument("current", metavar="CUR", help="current (deformed) snapshot file")
    a.add_argument("--method", default=DEFAULT_METHOD,
                   help=f"{', '.join(method_names())} (default: %(default)s; see 'fem-strain methods')")
    a.add_argument("--fields", default=None,
                   help="comma-separated fields (default: F,E,E11,E22,E12,J,distortion,shear_max,rotation); "
                   "see 'fem-strain methods'")
    a.add_argument("--out", default=None, help="write the result: FILE.vtu (ParaView), FILE.npz or FILE.csv "
                   "(checked before computing)")
    a.add_argument("--plot", default=None, metavar="FILE.png", help="write a strain map PNG")
    a.add_argument("--plot-fields", default=None, metavar="F1,F2,...",
                   help="scalar field(s) or particle attributes (layer, type...) for --plot, one panel each, "
                   "e.g. E12,J,distortion,layer (default E12, else the first scalar); fields are computed even "
                   "when not in --fields")
    a.add_argument("--plot-field", default=None, metavar="FIELD", help="one field for --plot (as --plot-fields)")
    a.add_argument("--vmin", type=float, default=None,
                   help="lower colour limit of --plot (default: a percentile; use the same --vmin/--vmax for maps "
                   "that must share one scale)")
    a.add_argument("--vmax", type=float, default=None, help="upper colour limit of --plot (see --vmin)")
    a.add_argument("--cmap", default=None,
                   help="matplotlib colour map of --plot (default RdBu_r for signed fields, magma/viridis for "
                   "magnitudes)")
    a.add_argument("--percentile", type=float, default=None,
                   help="automatic colour limits of --plot: the (100-P)th and Pth percentiles (default 99)")
    a.add_argument("--configuration", default=CONFIGURATIONS[0], choices=CONFIGURATIONS,
                   help="positions of the map and of the VTU points: current (deformed, default) or reference")
    a.add_argument("--format", default=None, help="input format if the extension does not tell (see 'formats')")
    a.add_argument("--frame", type=int, default=0, help="frame of CUR in a multi-frame dump (default 0; -1 = last)")
    a.add_argument("--ref-frame", type=int, default=0, help="frame of REF in a multi-frame dump (default 0)")
    a.add_argument("--columns", default=None, metavar="ROLE=COLUMN,...",
                   help="column names of REF and CUR, e.g. x=pos_x,y=pos_y,radius=RAD (roles: id x y z radius "
                        "diameter vx vy vz type layer; default: the usual names and aliases, any case)")
    a.add_argument("--plane", default=None, choices=("xy", "xz", "yz"),
                   help="project 3D positions on this plane on purpose (3D data are refused without it)")
    a.add_argument("--common-only", action="store_true",
                   help="analyse the particles present in both files instead of refusing differing ids")
    a.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                   help="method option, repeatable, e.g. -o recovery=average -o alpha=2 (see 'fem-strain methods')")
    a.set_defaults(func=cmd_analyze)

    from .series_cli import add_series_parser

    add_series_parser(sub)

    for name, target in {**OWN_FLAG_COMMANDS, **contributed_commands()}.items():
        _add_own_flag_command(sub, name, target)

    f = sub.add_parser("formats", help="list the particle file formats")
    f.set_defaults(func=cmd_formats)
    m = sub.add_parser("methods", help="list the methods, their options and fields")
    m.set_defaults(func=cmd_methods)
    return p


def contributed_commands() -> dict[str, str]:
    """Subcommands registered by installed packages in the ``fem_strain.commands`` entry-point group:
    name -> "module:function".

    When the installed metadata of this distribution predates the group (an editable install not
    refreshed after ``pyproject.toml`` changed), the group is read from the source tree's
    ``pyproject.toml`` instead, so a checkout works before ``pip install -e .`` is rerun.
    """
    from importlib import metadata

    found = {ep.name: ep.value for ep in metadata.entry_points(group=COMMAND_GROUP)}
    if not found:
        found = _commands_from_source_tree()
    return found


def _commands_from_source_tree() -> dict[str, str]:
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        import tomllib
    except ImportError:  # Python 3.10: no TOML reader in the standard library
        return {}
    try:
        with open(pyproject, "rb") as fh:
            data = tomllib.load(fh)
    except (OSError, ValueError):
        return {}
    if data.get("project", {}).get("name") != "fem-strain":
        return {}
    group = data["project"].get("entry-points", {}).get(COMMAND_GROUP, {})
    if group:
        log.debug("%s entry points read from %s (installed metadata predates them)", COMMAND_GROUP, pyproject)
    return dict(group)


def _load(target: str):
    module, _, attr = target.partition(":")
    fn = importlib.import_module(module.strip())
    for part in attr.strip().split("."):
        fn = getattr(fn, part)
    return fn


def _add_own_flag_command(sub, name: str, target: str) -> None:
    """A subcommand whose function parses its own flags: everything after the name is handed to it."""
    try:
        fn = _load(target)
    except Exception as e:  # a broken contributed command must not take the whole CLI down
        print(f"fem-strain: the '{name}' command ({target}) could not be loaded: {e}", file=sys.stderr)
        return
    summary = (fn.__doc__ or "").strip().splitlines()
    help_text = summary[0].rstrip(".") if summary else name
    help_text = help_text[:1].lower() + help_text[1:]
    # prefix_chars without '-': no flag is taken for this parser's own; all go to the function
    c = sub.add_parser(name, help=f"{help_text} (see 'fem-strain {name} --help')", add_help=False,
                       prefix_chars="\0")
    c.add_argument("argv", nargs=argparse.REMAINDER)
    c.set_defaults(func=lambda args: fn(args.argv))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"fem-strain {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fem-strain {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
