"""The ``dem`` command: run a DEM scene into a folder, or summarise a run folder.

    dem run sandbox --out DIR [--scale S] [--shortening M] [--snapshot-every M]
                    [--seed N] [--config FILE] [--threads T] [--checkpoint-every-s S]
                    [--wall-speed V] [--no-progress] [-v]
    dem run --resume DIR [--threads T]
    dem info DIR

Exit codes: 0 success; 2 bad flags, configuration or input (a one-line
message, no traceback); 1 the simulation failed (unphysical state, packing not
settling: the message says where and why; the last checkpoint is intact);
130 interrupted (Ctrl-C; resume with ``--resume``).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 with the tomli backport
    import tomli as tomllib
from pathlib import Path

from fem_strain.errors import InputError

__all__ = ["main", "build_parser"]

_FLAG_TO_KEY = {  # CLI flag dest -> (section, key) of the configuration
    "scale": ("scene", "scale"),
    "seed": ("scene", "seed"),
    "shortening": ("shortening", "shortening"),
    "snapshot_every": ("shortening", "snapshot_every"),
    "checkpoint_every_s": ("shortening", "checkpoint_every_s"),
    "wall_speed": ("shortening", "wall_speed"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's default, with a pointer to --help
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n(see '{self.prog} --help')\n")


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _pos_int(text: str) -> int:
    v = _nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return v


def _wall_speed(text: str):
    return "auto" if text == "auto" else _positive_float(text)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dem", description="2D discrete element sandbox simulations (numba).",
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Defaults live in dem/defaults.toml (shown by 'dem run --help').")
    sub = p.add_subparsers(dest="command", metavar="{run,info}", parser_class=_Parser)
    sub.required = True
    r = sub.add_parser(
        "run", help="run a scene into an output folder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run the sandbox shortening experiment (GeoMod2004 / Schreurs et al. 2006, as in\n"
            "An & So 2021, Fig. 6): generate and settle a layered packing, then push the\n"
            "mobile wall. Writes DIR/config.toml, reference.dump, snapshot_NNNN.dump,\n"
            "metrics.json, broken_bonds.csv and checkpoint.npz (all atomically).\n\n"
            "Lengths are metres. --scale shrinks the box, layers and wedge (not the\n"
            "particles); --shortening and --snapshot-every are full-size-equivalent\n"
            "metres (the wall moves shortening x scale)."))
    from .scenes import SCENES

    r.add_argument("scene", nargs="?", choices=tuple(SCENES), default=None,
                   help=f"scene to run ({', '.join(SCENES)}); not needed with --resume DIR")
    r.add_argument("--out", metavar="DIR", help="output folder (created; must not hold a run)")
    r.add_argument("--scale", type=_positive_float, metavar="S",
                   help="geometric scale of the box, layers and wedge; particle sizes unchanged "
                        "(default 1.0: 35 cm box, ~16,000 particles; 0.25: 8.75 cm, ~1,000)")
    r.add_argument("--shortening", type=_nonneg_float, metavar="M",
                   help="total shortening in full-size-equivalent metres (default 0.10)")
    r.add_argument("--snapshot-every", type=_positive_float, metavar="M",
                   help="shortening between snapshots, full-size-equivalent metres (default 0.01)")
    r.add_argument("--seed", type=_nonneg_int, metavar="N",
                   help="random seed of the packing (default 1)")
    r.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML file overriding any subset of the defaults (dem/defaults.toml); "
                        "flags override the file")
    r.add_argument("--wall-speed", type=_wall_speed, metavar="V",
                   help="mobile-wall speed in m/s, or 'auto' for the target inertial number "
                        "(default auto, I = 1e-3)")
    r.add_argument("--threads", type=_pos_int, metavar="T",
                   help="numba threads (default: all cores)")
    r.add_argument("--checkpoint-every-s", type=_positive_float, metavar="S",
                   help="wall-clock seconds between checkpoints, besides one per snapshot "
                        "(default 300)")
    r.add_argument("--resume", nargs="?", const=True, default=None, metavar="DIR",
                   help="continue the killed run in DIR (or --out) from checkpoint.npz, with "
                        "its config.toml; only --threads and --checkpoint-every-s may be given")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    r.add_argument("--stop-after-snapshot", type=_pos_int, help=argparse.SUPPRESS)
    r.add_argument("-v", "--verbose", action="store_true", help="log progress messages")
    i = sub.add_parser("info", help="summarise a run folder (configuration and metrics)")
    i.add_argument("dir", metavar="DIR", type=Path, help="output folder of 'dem run'")
    return p


def _overrides(args) -> dict:
    ov: dict = {}
    for dest, (sec, key) in _FLAG_TO_KEY.items():
        v = getattr(args, dest, None)
        if v is not None:
            ov.setdefault(sec, {})[key] = v
    return ov


def _set_threads(n):
    if n is None:
        return
    import numba
    top = numba.config.NUMBA_NUM_THREADS
    if n > top:
        raise InputError(f"--threads {n}: at most {top} threads here")
    numba.set_num_threads(n)


def _outputs_text(out) -> str:
    """What ``dem run`` prints when it finishes: where it wrote what, and the next command."""
    out = Path(out)
    snaps = sorted(out.glob("snapshot_*.dump"))
    lines = [f"dem run: wrote {out.resolve()}/"]
    if (out / "reference.dump").exists():
        lines.append("  reference.dump        the settled state before shortening (the strain reference)")
    if snaps:
        span = snaps[0].name if len(snaps) == 1 else f"{snaps[0].name} .. {snaps[-1].name}"
        lines.append(f"  {span}  {len(snaps)} snapshot(s) during shortening (LAMMPS text dumps)")
    others = [n for n in ("metrics.json", "broken_bonds.csv", "checkpoint.npz", "config.toml") if (out / n).exists()]
    if others:
        lines.append(f"  {', '.join(others)}")
    if snaps and (out / "reference.dump").exists():
        lines.append(f"next: fem-strain analyze {out / 'reference.dump'} {snaps[-1]} --plot {out / 'e12.png'}")
    return "\n".join(lines) + "\n"


def _cmd_run(args) -> int:
    from .scenes.config import load_config
    from .scenes.run import run_sandbox

    if args.resume is not None:
        out = args.out if args.resume is True else args.resume
        if out is None:
            raise InputError("--resume needs the run folder: --resume DIR (or --out DIR)")
        if args.out is not None and args.resume is not True and Path(args.out) != Path(args.resume):
            raise InputError("--resume DIR and --out DIR name different folders")
        given = [f"--{d.replace('_', '-')}" for d in list(_FLAG_TO_KEY) + ["config"]
                 if getattr(args, d) is not None and d != "checkpoint_every_s"]
        if given:
            raise InputError(f"--resume takes its configuration from {out}/config.toml; "
                             f"drop {', '.join(given)}")
        _set_threads(args.threads)
        run_sandbox(out, resume=True, progress=not args.no_progress,
                    stop_after_snapshot=args.stop_after_snapshot,
                    checkpoint_every_s=args.checkpoint_every_s)
        print(_outputs_text(out), end="")
        return 0
    if args.scene is None:
        raise InputError("name the scene: dem run sandbox --out DIR")
    if args.out is None:
        raise InputError("--out DIR is required")
    cfg = load_config(args.config, _overrides(args))
    _set_threads(args.threads)
    run_sandbox(args.out, cfg, progress=not args.no_progress,
                stop_after_snapshot=args.stop_after_snapshot)
    print(_outputs_text(args.out), end="")
    return 0


def _fmt(v, spec, scale=1.0):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = spec.split(".")[0]
        return "-".rjust(int(width) if width.isdigit() else 0)
    return format(v * scale, spec)


def info_text(folder: Path) -> str:
    """The text ``dem info DIR`` prints."""
    folder = Path(folder)
    cfg_path, met_path = folder / "config.toml", folder / "metrics.json"
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    if not cfg_path.is_file():
        raise InputError(f"{folder}: not a dem run folder (no config.toml)")
    try:
        cfg = tomllib.loads(cfg_path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{cfg_path}: not valid TOML ({e})") from None
    sc, sh = cfg.get("scene", {}), cfg.get("shortening", {})
    lines = [f"run folder   {folder}",
             f"scene        sandbox, scale {sc.get('scale')}, seed {sc.get('seed')}, "
             f"box {100 * sc.get('box_length', 0) * sc.get('scale', 1):.4g} cm",
             f"shortening   {100 * sh.get('shortening', 0):.4g} cm full-size equivalent, "
             f"snapshot every {100 * sh.get('snapshot_every', 0):.4g} cm, wall speed {sh.get('wall_speed')}"]
    if not met_path.is_file():
        lines.append("metrics      none yet (the run is still settling or never started)")
        return "\n".join(lines) + "\n"
    try:
        met = json.loads(met_path.read_text(encoding="utf-8"))
        run, snaps = met["run"], met["snapshots"]
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{met_path}: not a dem metrics file ({e})") from None
    plan = run.get("snapshot_steps", [])
    done = max(0, len(snaps) - 1)
    state = "complete" if done >= len(plan) else \
        f"incomplete: {done}/{len(plan)} snapshots (continue with: dem run --resume {folder})"
    lines += [f"particles    {run.get('particles')}  (bonds made {run.get('bonds_made')})",
              f"packing      solid fraction {_fmt(run.get('solid_fraction'), '.3f')} and "
              f"{_fmt(run.get('contacts_per_particle'), '.2f')} contacts/particle in the bulk "
              f"({_fmt(run.get('contacts_per_particle_all'), '.2f')} over all particles; settled "
              f"{'frictionless first' if run.get('frictionless_first') else 'with friction'})",
              f"stiffness    mean overlap / radius under the wedge "
              f"{_fmt((snaps[0] if snaps else {}).get('overlap_mean_over_radius_under_wedge'), '.1e')} "
              f"(criterion <= 1e-3: sand kn {_fmt(run.get('kn_for_overlap_criterion'), '.2e')} N/m)",
              f"time step    {_fmt(run.get('dt_s'), '.3e')} s, wall speed "
              f"{_fmt(run.get('wall_speed_m_per_s'), '.3e')} m/s ({_fmt(run.get('wall_step_m'), '.3e')} m/step)",
              f"wall time    settling {_fmt(run.get('settle_wall_seconds'), '.1f')} s, shortening "
              f"{_fmt(run.get('shorten_wall_seconds', 0.0), '.1f')} s",
              f"status       {state}", ""]
    head = (f"{'file':<20} {'short cm':>8} {'step':>9} {'slope deg':>9} {'wedge cm':>8} {'thrusts':>7} "
            f"{'spacing cm':>10} {'back':>4} {'pop-ups':>7} {'wall N/m':>8} {'broken':>7} {'KE J':>9} {'I':>9}")
    lines += [head, "-" * len(head)]
    for r in snaps:
        lines.append(f"{r.get('file', ''):<20} {_fmt(r.get('shortening_m'), '8.3f', 100)} "
                     f"{r.get('step', 0):>9d} {_fmt(r.get('surface_slope_deg'), '9.2f')} "
                     f"{_fmt(r.get('wedge_length_m'), '8.2f', 100)} "
                     f"{r.get('n_forward_thrusts', 0):>7d} {_fmt(r.get('thrust_spacing_m'), '10.2f', 100)} "
                     f"{r.get('n_back_thrusts', 0):>4d} {r.get('n_pop_ups', 0):>7d} "
                     f"{_fmt(r.get('wall_force_x_N_per_m'), '8.2f')} "
                     f"{r.get('n_broken_bonds', 0):>7d} {_fmt(r.get('kinetic_energy_J'), '9.2e')} "
                     f"{_fmt(r.get('inertial_number'), '9.1e')}")
    lines.append("thrusts, back: persistent (in this and the previous snapshot); wall N/m: horizontal force "
                 "of the grains on the mobile wall")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from .scenes.sandbox import SettleError
    from .simulation import SimulationError
    try:
        if args.command == "run":
            return _cmd_run(args)
        sys.stdout.write(info_text(args.dir))
        return 0
    except InputError as e:  # includes fem_strain.ReadError
        print(f"dem: error: {e}", file=sys.stderr)
        return 2
    except (SimulationError, SettleError) as e:
        print(f"dem: simulation failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("dem: interrupted; continue with 'dem run --resume DIR'", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
