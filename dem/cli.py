"""The ``dem`` command: run a DEM scene into a folder, or summarise a run folder.

    dem run sandbox --out DIR [--scale S] [--shortening M] [--snapshot-every M]
                    [--seed N] [--config FILE] [--threads T] [--checkpoint-every-s S]
                    [--wall-speed V] [--no-progress] [-v]
    dem run --resume DIR [--threads T] [--shortening M]
    dem run biaxial --out DIR [--material NAME] [--confining P1,P2,...] [--config FILE]
    dem calibrate NAME --out DIR [--confining P1,P2,...] [--max-evaluations N]
                  [--tolerance-deg D] [--sample-seeds S1,S2,...] [--config FILE]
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


def _seed_list(text: str) -> list:
    try:
        vals = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integer seeds, got {text!r}") from None
    if not vals or any(v < 0 for v in vals) or len(set(vals)) != len(vals):
        raise argparse.ArgumentTypeError(f"seeds must be distinct integers >= 0, got {text!r}")
    return vals


def _stress_list(text: str) -> list:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated stresses in Pa, got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"stresses must be finite numbers > 0 Pa, got {text!r}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dem", description="2D discrete element sandbox simulations (numba).",
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Defaults live in dem/defaults.toml (shown by 'dem run --help').")
    sub = p.add_subparsers(dest="command", metavar="{run,calibrate,info}", parser_class=_Parser)
    sub.required = True
    r = sub.add_parser(
        "run", help="run a scene into an output folder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "sandbox: the shortening experiment (GeoMod2004 / Schreurs et al. 2006, as in\n"
            "An & So 2021, Fig. 6): generate and settle a layered packing, then push the\n"
            "mobile wall. Writes DIR/config.toml, reference.dump, snapshot_NNNN.dump,\n"
            "metrics.json, broken_bonds.csv and checkpoint.npz (all atomically).\n"
            "Lengths are metres. --scale shrinks the box, layers and wedge (not the\n"
            "particles); --shortening and --snapshot-every are full-size-equivalent\n"
            "metres (the wall moves shortening x scale).\n\n"
            "biaxial: drained biaxial compression of one material ([biaxial] in the\n"
            "defaults; ~960 disks between frictionless walls, no gravity) at each\n"
            "confining stress: dense frictionless compaction to sigma3, friction on,\n"
            "bonds, then the top platen moves down at the strain rate of inertial number\n"
            "8e-4 (measured <= 1e-3) while the lateral walls hold sigma3 (servo). Writes\n"
            "DIR/config.toml,\n"
            "biaxial_curves.csv (sigma1/sigma3 and volumetric strain vs axial strain),\n"
            "biaxial.json (peak and residual friction angles per test and Mohr-Coulomb\n"
            "envelopes, cohesion, dilatancy angle) and biaxial.png. About 0.5-2.5 min\n"
            "per confining stress on one core (not resumable: run it again)."))
    from .scenes import SCENES

    r.add_argument("scene", nargs="?", choices=tuple(SCENES), default=None,
                   help=f"scene to run ({', '.join(SCENES)}); not needed with --resume DIR")
    r.add_argument("--out", metavar="DIR", help="output folder (created; must not hold a run)")
    r.add_argument("--scale", type=_positive_float, metavar="S",
                   help="geometric scale of the box, layers and wedge; particle sizes unchanged "
                        "(default 1.0: 35 cm box, ~16,000 particles; 0.25: 8.75 cm, ~1,000; at least "
                        "0.172 with the automatic wall speed, which measures the pack's solid fraction)")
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
                        "its config.toml; only --threads, --checkpoint-every-s and --shortening may "
                        "be given; --shortening M extends the run (finished or not) to M, as if it "
                        "had been started with it")
    r.add_argument("--material", metavar="NAME",
                   help="biaxial: the material to test (default biaxial.material, sand)")
    r.add_argument("--confining", type=_stress_list, metavar="P1,P2,...",
                   help="biaxial: confining stresses in Pa (default biaxial.confining_stresses: "
                        "100,300,600)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    r.add_argument("--stop-after-snapshot", type=_pos_int, help=argparse.SUPPRESS)
    r.add_argument("-v", "--verbose", action="store_true", help="log progress messages")
    c = sub.add_parser(
        "calibrate", help="fit a material's contact friction and rolling resistance (biaxial test)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Fit the contact friction mu and rolling resistance mu_r of a material so that\n"
            "the biaxial test ('dem run biaxial') gives the peak and residual friction\n"
            "angles of [calibration.NAME] in the defaults (sand 36/31 deg, microbeads\n"
            "22/21 deg; Mohr-Coulomb envelopes over the confining stresses: the peak's\n"
            "with free cohesion, the residual's through the origin). One evaluation = one\n"
            "biaxial series (about 4-5 min on one loaded core) per sample; with\n"
            "--sample-seeds S1,S2 each evaluation tests one sample per seed and scores\n"
            "the mean of their angles (one sample's peak moves by up to ~2.5 deg with\n"
            "its seed at low rolling resistance, ~0.4 deg at the defaults).\n\n"
            "Search, in this order: secant on mu at fixed mu_r until the peak angle is\n"
            "within --tolerance-deg, then secant on mu_r at that mu for the residual angle,\n"
            "then both again while the budget (--max-evaluations) lasts. The stiffness,\n"
            "density, damping, bonds and sample are the defaults' (or --config's); the\n"
            "frictionless compaction is done once per confining stress.\n\n"
            "Writes DIR/calibration.json (targets, every evaluation, the best one,\n"
            "converged or not), calibration.csv, calibration.png, calibrated.toml (a\n"
            "--config file with the best mu, mu_r) and biaxial_best.{json,csv,png}.\n"
            "calibration.csv (one row per evaluation) is rewritten after every\n"
            "evaluation, so a stopped or failed search keeps what it measured.\n"
            "Exit code 0 also when the targets were not reached: read 'converged'."))
    c.add_argument("material", metavar="NAME", help="material of [materials] to calibrate (sand, microbeads)")
    c.add_argument("--out", metavar="DIR", required=True, help="output folder (created)")
    c.add_argument("--confining", type=_stress_list, metavar="P1,P2,...",
                   help="confining stresses in Pa (default biaxial.confining_stresses: 100,300,600)")
    c.add_argument("--sample-seeds", type=_seed_list, metavar="S1,S2,...",
                   help="packing seeds of the biaxial samples; each evaluation scores the mean of their angles "
                        "(default: biaxial.seed, one sample; one sample's peak moves by up to ~2.5 deg with its seed)")
    c.add_argument("--max-evaluations", type=_pos_int, default=8, metavar="N",
                   help="budget of biaxial series (default 8)")
    c.add_argument("--tolerance-deg", type=_positive_float, default=1.0, metavar="D",
                   help="accepted error of each angle, degrees (default 1)")
    c.add_argument("--config", type=Path, metavar="FILE", help="TOML file overriding the defaults")
    c.add_argument("--threads", type=_pos_int, metavar="T", help="numba threads (default: all cores)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    c.add_argument("-v", "--verbose", action="store_true", help="log progress messages")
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
                 if getattr(args, d) is not None and d not in ("checkpoint_every_s", "shortening")]
        if given:
            raise InputError(f"--resume takes its configuration from {out}/config.toml; "
                             f"drop {', '.join(given)}")
        if (Path(out) / "biaxial.json").exists() or "dem run biaxial" in _first_lines(Path(out) / "config.toml"):
            raise InputError(f"{out} is a biaxial run: biaxial runs are not resumable, run it again")
        _set_threads(args.threads)
        run_sandbox(out, resume=True, progress=not args.no_progress,
                    stop_after_snapshot=args.stop_after_snapshot,
                    checkpoint_every_s=args.checkpoint_every_s, shortening=args.shortening)
        print(_outputs_text(out), end="")
        return 0
    if args.scene is None:
        raise InputError("name the scene: dem run sandbox --out DIR")
    if args.out is None:
        raise InputError("--out DIR is required")
    if args.scene == "biaxial":
        return _cmd_biaxial(args)
    if args.material is not None or args.confining is not None:
        raise InputError("--material and --confining are options of 'dem run biaxial'")
    cfg = load_config(args.config, _overrides(args))
    _set_threads(args.threads)
    run_sandbox(args.out, cfg, progress=not args.no_progress,
                stop_after_snapshot=args.stop_after_snapshot)
    print(_outputs_text(args.out), end="")
    return 0


def _first_lines(path: Path, n: int = 3) -> str:
    try:
        with open(path, encoding="utf-8") as fh:
            return "".join(fh.readline() for _ in range(n))
    except OSError:
        return ""


def _cmd_biaxial(args) -> int:
    from .scenes.biaxial import run_biaxial
    from .scenes.config import load_config

    sandbox_only = [f"--{d.replace('_', '-')}" for d in _FLAG_TO_KEY if getattr(args, d) is not None
                    and d != "seed"]
    if sandbox_only:
        raise InputError(f"{', '.join(sandbox_only)}: options of 'dem run sandbox', not of biaxial")
    ov = {"biaxial": {}}
    if args.material is not None:
        ov["biaxial"]["material"] = args.material
    if args.confining is not None:
        ov["biaxial"]["confining_stresses"] = args.confining
    if args.seed is not None:
        ov["biaxial"]["seed"] = args.seed
    cfg = load_config(args.config, ov)
    _set_threads(args.threads)
    s = run_biaxial(args.out, cfg, progress=not args.no_progress)
    print(biaxial_text(s, Path(args.out)), end="")
    return 0


def biaxial_text(summary: dict, out: Path) -> str:
    """The table ``dem run biaxial`` prints."""
    lines = [f"biaxial test: {summary['material']} (friction {summary['contact']['friction']}, rolling "
             f"{summary['contact']['rolling_friction']}), wrote {Path(out).resolve()}/ "
             f"(biaxial.json, biaxial_curves.csv, biaxial.png, config.toml)",
             f"{'sigma3 Pa':>9} {'peak deg':>8} {'at eps_a':>8} {'resid deg':>9} {'psi deg':>7} "
             f"{'disks':>6} {'solid':>6} {'I max':>8} {'s3 err':>7} {'seconds':>8}"]
    for t in summary["tests"]:
        lines.append(f"{t['sigma3_pa']:9.0f} {t['peak_phi_deg']:8.2f} {t['peak_axial_strain']:8.3f} "
                     f"{t['residual_phi_deg']:9.2f} {t['dilatancy_deg']:7.2f} {t['particles']:6d} "
                     f"{t['solid_fraction']:6.3f} {t['inertial_number_max']:8.1e} "
                     f"{100 * t['sigma3_max_rel_error']:6.1f}% {t['prepare_seconds'] + t['shear_seconds']:8.1f}")
    pk, rs = summary["peak"], summary["residual"]
    lines.append(f"envelope ({pk['n_points']} confining stresses): peak phi {pk['phi_deg']:.2f} deg, "
                 f"c {pk['cohesion_pa']:.1f} Pa; residual phi {rs['phi_deg']:.2f} deg, c {rs['cohesion_pa']:.1f} Pa; "
                 f"mean dilatancy {summary['dilatancy_deg_mean']:.1f} deg")
    return "\n".join(lines) + "\n"


def _cmd_calibrate(args) -> int:
    from .scenes.calibrate import calibrate, write_calibration_history, write_calibration_outputs
    from .scenes.config import load_config

    cfg = load_config(args.config)
    out = Path(args.out)
    if (out / "calibration.json").exists():
        raise InputError(f"{out} already holds a calibration; use another --out")
    out.mkdir(parents=True, exist_ok=True)
    _set_threads(args.threads)
    bar = None
    show = None
    history: list[dict] = []

    def cb(event, data):
        if event == "evaluation":
            # each evaluation costs minutes: a stopped search keeps every finished one on disk
            history.append(data)
            write_calibration_history(out / "calibration.csv", history)
        if show is not None:
            show(event, data)

    if not args.no_progress:
        from tqdm import tqdm
        n3 = len(args.confining or cfg["biaxial"]["confining_stresses"]) * len(args.sample_seeds or [0])
        bar = tqdm(total=args.max_evaluations * n3, unit="test", desc=f"calibrate {args.material}",
                   file=sys.stderr)
        seen = {"key": None}

        def show(event, data):
            if event == "test":
                key = data[:2]
                if key != seen["key"]:
                    if seen["key"] is not None:
                        bar.update(1)
                    seen["key"] = key
                bar.set_postfix_str(f"#{data[0]} sigma3 {data[2]:g} Pa eps {100 * data[3]:.0f}%", refresh=False)
            else:
                each = ("" if len(data["per_seed"]) < 2 else " (seeds " + ", ".join(
                    f"{p['seed']}: {p['peak_phi_deg']:.2f} / {p['residual_phi_deg']:.2f}" for p in data["per_seed"])
                    + ")")
                bar.write(f"#{data['evaluation']}: mu {data['friction']:.3f} mu_r {data['rolling_friction']:.3f}"
                          f" -> peak {data['peak_phi_deg']:.2f} deg, residual {data['residual_phi_deg']:.2f} deg"
                          f"{each} ({data['seconds']:.0f} s)")
    try:
        report = calibrate(cfg, args.material, sigma3_list=args.confining, max_evaluations=args.max_evaluations,
                           tolerance_deg=args.tolerance_deg, sample_seeds=args.sample_seeds, progress=cb)
    finally:
        if bar is not None:
            bar.close()
    write_calibration_outputs(out, report)
    b, t = report["best"], report["targets"]
    print(f"dem calibrate {args.material}: {'converged' if report['converged'] else 'NOT converged'} "
          f"({report['stopped_by']}, {len(report['history'])} evaluations, {report['seconds']:.0f} s)\n"
          f"  best: friction {b['friction']:.4g}, rolling_friction {b['rolling_friction']:.4g} -> peak "
          f"{b['peak_phi_deg']:.2f} deg (target {t['peak_friction_deg']:g}), residual {b['residual_phi_deg']:.2f}"
          f" deg (target {t['residual_friction_deg']:g}), cohesion {b['peak_cohesion_pa']:.1f} Pa, dilatancy "
          f"{b['dilatancy_deg']:.1f} deg\n"
          f"  wrote {out.resolve()}/ (calibration.json, calibration.csv, calibration.png, calibrated.toml, "
          f"biaxial_best.*)")
    return 0


def _settled_how(run: dict) -> str:
    """How the reference was settled, and in how many steps per stage (when recorded)."""
    if not run.get("frictionless_first"):
        return "with friction"
    kn = run.get("settle_kn_frictionless_n_per_m")
    how = "frictionless first" + (f" at kn {kn:.3g} N/m, then stiffened" if kn else "")
    stages = run.get("settle_steps_stages")
    if stages:
        how += f"; {' + '.join(f'{s:,}' for s in stages)} steps"
    return how


def _fmt(v, spec, scale=1.0):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        width = spec.split(".")[0]
        return "-".rjust(int(width) if width.isdigit() else 0)
    return format(v * scale, spec)


def _met(flag) -> str:
    """': met' / ': NOT met' for a recorded criterion flag, '' for a run that predates it."""
    return "" if flag is None else (": met" if flag else ": NOT met")


def info_text(folder: Path) -> str:
    """The text ``dem info DIR`` prints."""
    folder = Path(folder)
    cfg_path, met_path = folder / "config.toml", folder / "metrics.json"
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    if not cfg_path.is_file():
        raise InputError(f"{folder}: not a dem run folder (no config.toml)")
    if (folder / "biaxial.json").is_file():
        try:
            return biaxial_text(json.loads((folder / "biaxial.json").read_text(encoding="utf-8")), folder)
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"{folder / 'biaxial.json'}: not a dem biaxial summary ({e})") from None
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
              f"{_settled_how(run)})",
              f"stiffness    sand kn {_fmt(run.get('kn_sand_n_per_m'), '.3g')} N/m: mean overlap / radius under "
              f"the wedge {_fmt((snaps[0] if snaps else {}).get('overlap_mean_over_radius_under_wedge'), '.2e')} "
              f"(criterion <= 1e-3{_met(run.get('overlap_criterion_met'))}; it needs sand kn >= "
              f"{_fmt(run.get('kn_for_overlap_criterion'), '.3g')} N/m)",
              f"time step    {_fmt(run.get('dt_s'), '.3e')} s, wall speed "
              f"{_fmt(run.get('wall_speed_m_per_s'), '.3e')} m/s ({_fmt(run.get('wall_step_m'), '.3e')} m/step)",
              f"wall time    settling {_fmt(run.get('settle_wall_seconds'), '.1f')} s, shortening "
              f"{_fmt(run.get('shorten_wall_seconds', 0.0), '.1f')} s",
              f"status       {state}", ""]
    head = (f"{'file':<20} {'short cm':>8} {'step':>9} {'slope deg':>9} {'wedge cm':>8} {'thrusts':>7} "
            f"{'spacing cm':>10} {'back':>4} {'pop-ups':>7} {'mb up cm':>8} {'wall N/m':>8} {'mean N/m':>8} "
            f"{'broken':>7} "
            f"{'KE J':>9} {'I':>9}")
    lines += [head, "-" * len(head)]
    for r in snaps:
        lines.append(f"{r.get('file', ''):<20} {_fmt(r.get('shortening_m'), '8.3f', 100)} "
                     f"{r.get('step', 0):>9d} {_fmt(r.get('surface_slope_deg'), '9.2f')} "
                     f"{_fmt(r.get('wedge_length_m'), '8.2f', 100)} "
                     f"{r.get('n_forward_thrusts', 0):>7d} {_fmt(r.get('thrust_spacing_m'), '10.2f', 100)} "
                     f"{r.get('n_back_thrusts', 0):>4d} {r.get('n_pop_ups', 0):>7d} "
                     f"{_fmt(r.get('decollement_uplift_outside_pop_ups_m'), '8.2f', 100)} "
                     f"{_fmt(r.get('wall_force_x_N_per_m'), '8.2f')} "
                     f"{_fmt(r.get('wall_force_x_mean_N_per_m'), '8.2f')} "
                     f"{r.get('n_broken_bonds', 0):>7d} {_fmt(r.get('kinetic_energy_J'), '9.2e')} "
                     f"{_fmt(r.get('inertial_number'), '9.1e')}")
    lines.append("thrusts, back: persistent (in this and the previous snapshot); mb up cm: the microbead "
                 "decollement's rise above its reference height outside the pop-ups (maximum over x); wall N/m: "
                 "horizontal force of the grains on the mobile wall; mean N/m: its mean over the last "
                 "shortening.wall_force_window before the snapshot")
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
        if args.command == "calibrate":
            return _cmd_calibrate(args)
        sys.stdout.write(info_text(args.dir))
        return 0
    except InputError as e:  # includes fem_strain.ReadError
        print(f"dem: error: {e}", file=sys.stderr)
        return 2
    except (SimulationError, SettleError) as e:
        print(f"dem: simulation failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if args.command == "calibrate":
            print(f"dem: interrupted; the finished evaluations are in {Path(args.out) / 'calibration.csv'}",
                  file=sys.stderr)
        else:
            print("dem: interrupted; continue with 'dem run --resume DIR'", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
