"""The rate test of issue 11: does halving the wall speed change the sandbox by less than the seeds do?

    python benchmarks/rate_test.py [--scale 1.0] [--seeds 1 2 3] [--factors 1 0.5] [--runs DIR] [--out DIR]
                                   [--threads 1] [--jobs 1] [--config FILE] [--only-existing] [--stages 2 6 10]
                                   [--shortening M]

The standard criterion for a quasi-static DEM rate: halving the loading rate must change the results
by less than their scatter between realisations.  For every seed and every speed factor ``f`` (1 =
the defaults' wall speed, chosen for the inertial number ``shortening.target_inertial_number``, 1e-3;
0.5 = half of it, i.e. ``target_inertial_number`` x 0.5, the same packing), ``dem run sandbox`` is
run into ``RUNS/s<scale>_v<f>_seed<N>`` -- or resumed there if interrupted, or reused if complete
(``--only-existing``: never started, just reported).  ``--shortening M`` (full-size m; default the
configuration's total, 0.10) sets each run's total; a run in RUNS that ended at a shorter total is extended
to it (``dem run --resume DIR --shortening M``, bit-for-bit the run started with M), so a test to 2 cm
can be taken on to 6 or 10 cm.  Runs go ``--jobs`` at a time, each in its own
process with ``--threads`` numba threads (``NUMBA_NUM_THREADS`` set to it).  ``--config FILE``
overrides the defaults for every run (e.g. the contact stiffness), as ``dem run --config``.

For the stages 2, 6 and 10 cm (full-size equivalent; ``--stages``) it compares, from each run's ``metrics.json``
(procedures in ``dem/scenes/run.py``): the surface slope, the number of persistent forward thrusts
and the wall force (the snapshot's own value and, for runs that record it, its mean over the last
``shortening.wall_force_window`` of shortening before the snapshot).  Per quantity and stage: the mean over the seeds at each speed, the seed-to-seed
spread (max - min) at the reference speed (factor 1), the change of the mean, and the change of each
seed (same packing, only the speed differs); beside them, without a verdict, the wall force's std inside its
window and the thrusts the persistent count leaves out (``CONTEXT``).  The test **passes** for a quantity when the change of the
mean is smaller than the spread (or zero).  With two or three seeds a spread is a crude scale: say so
when reporting.  Writes ``OUT/rate_test.json`` and ``OUT/rate_test.md`` (atomically).

The spread criterion is crude with few seeds in both directions: with no rate effect at all a cell fails by
chance (``chance_failure_fraction``: with three seeds, normal scatter and the slower run an independent
realisation, 14 % of a continuous quantity's cells; with two, exactly (2/pi) atan(1/sqrt 2) = 39 %), while a
small shift of one sign in every seed passes it.  So beside the verdict (which this does not change) the report
gives per quantity the **direction** over all compared stages (``direction``): how many seed-stage pairs are
lower / higher / equal at the slower speed, each seed's mean change over the stages, and the exact sign-flip
p-value of those per-seed means (the seeds are the independent replicates; a seed's stages are not, each wedge
grows from the one before; with three seeds the smallest two-sided p is 2/8 = 0.25).

A full-size rate test at the defaults (kn 1.25e6) is about 997,000 + 1,995,000 shortening steps per seed
(plus settling, twice: the two speeds share nothing on disk); on a quiet two-core machine two runs at one
thread each go side by side (``--jobs 2 --threads 1``).

``--compare REF OTHER [--labels A B]`` applies the same comparison to two existing sets of runs at one speed
(folders holding ``seedN/`` run folders, e.g. two settlings or two engines) and writes ``OUT/comparison.md`` /
``comparison.json`` (OUT default OTHER); it runs nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from fem_strain import atomic_path  # noqa: E402

STAGES_CM = (2, 6, 10)
#: (key of paper_reproduction.stage_record, label, format)
QUANTITIES = (("slope_deg", "surface slope (deg)", "{:.2f}"),
              ("forward_thrusts", "persistent forward thrusts", "{:.0f}"),
              ("wall_force_N_per_m", "wall force (N/m)", "{:.2f}"),
              # metrics.json's wall_force_x_mean_N_per_m (shortening.wall_force_window before the snapshot):
              # one snapshot's force jumps by several N/m as contacts at the wall slip
              ("wall_force_mean_N_per_m", "wall force, window mean (N/m)", "{:.2f}"))
#: shown beside them without a verdict: what a change has to be read against (the wall force's own scatter
#: inside the window, ``wall_force_x_std_N_per_m``) and the thrusts that the persistent count leaves out
CONTEXT = (("wall_force_std_N_per_m", "wall force, window std (N/m)", "{:.2f}"),
           ("forward_thrusts_raw", "forward thrusts in this snapshot alone", "{:.0f}"),
           ("back_thrusts", "persistent back thrusts", "{:.0f}"),
           ("pop_ups", "pop-ups", "{:.0f}"))


def run_name(scale: float, factor: float, seed: int) -> str:
    return f"s{scale:g}_v{factor:g}_seed{seed}"


def run_total(folder: Path) -> float | None:
    """The total shortening (full-size m) the run in folder was planned for (config.toml), or None."""
    import tomllib
    cfg = folder / "config.toml"
    if not cfg.is_file():
        return None
    return float(tomllib.loads(cfg.read_text())["shortening"]["shortening"])


def complete(folder: Path, shortening: float | None = None) -> bool:
    """All the run's snapshots are written (and, with ``shortening``, its total is at least that)."""
    met = folder / "metrics.json"
    if not met.is_file():
        return False
    m = json.loads(met.read_text())
    if shortening is not None and (run_total(folder) or 0.0) < shortening * (1 - 1e-12):
        return False
    return len(m["snapshots"]) - 1 >= len(m["run"]["snapshot_steps"])


def speed_config(runs: Path, factor: float, base: Path | None) -> Path:
    """A --config file: the user's overrides (if any) with target_inertial_number x factor."""
    import tomllib

    from dem.scenes.config import load_config
    cfg = load_config(base) if base is not None else load_config()
    user = tomllib.loads(base.read_text()) if base is not None else {}
    target = float(cfg["shortening"]["target_inertial_number"]) * factor
    if cfg["shortening"]["wall_speed"] != "auto":
        raise SystemExit("rate_test: shortening.wall_speed must be 'auto' (the factor scales the target "
                         "inertial number)")
    if "shortening" in user:
        raise SystemExit(f"rate_test: --config {base} has a [shortening] table; the rate test sets the speed "
                         "itself (target_inertial_number x factor): leave [shortening] out")
    lines = ([] if base is None else [base.read_text().rstrip(), ""]) + [
        "[shortening]", f"target_inertial_number = {target!r}"]
    path = runs / f"speed_v{factor:g}.toml"
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return path


def command(folder: Path, scale: float, seed: int, cfg_file: Path, threads: int,
            shortening: float | None = None) -> list:
    """The ``dem run`` argv that starts, resumes or (to a longer ``shortening``) extends the run in folder."""
    dem = [sys.executable, "-m", "dem.cli", "run"]
    total = ["--shortening", repr(shortening)] if shortening is not None else []
    planned = run_total(folder)
    if planned is not None:
        # a longer total extends the run; a shorter or equal one just resumes it (runs are not cut)
        extend = total if shortening is not None and shortening > planned else []
        return dem + ["--resume", str(folder), "--threads", str(threads), "--no-progress"] + extend
    return dem + ["sandbox", "--scale", str(scale), "--seed", str(seed), "--config", str(cfg_file),
                  "--out", str(folder), "--threads", str(threads), "--no-progress"] + total


def run_all(jobs: list, n_parallel: int, threads: int) -> None:
    """jobs: [(folder, argv)]; at most n_parallel at once; a failed run stops the test."""
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    pending, live = list(jobs), []
    while pending or live:
        while pending and len(live) < n_parallel:
            folder, argv = pending.pop(0)
            folder.parent.mkdir(parents=True, exist_ok=True)
            log = open(folder.parent / f"{folder.name}.log", "a")
            print(f"  start {folder.name} ({time.strftime('%H:%M:%S', time.gmtime())} UTC)", flush=True)
            live.append((folder, subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT), log,
                         time.perf_counter()))
        time.sleep(2.0)
        for item in list(live):
            folder, proc, log, t0 = item
            if proc.poll() is None:
                continue
            live.remove(item)
            log.close()
            if proc.returncode:
                for _, p, _, _ in live:
                    p.terminate()
                raise SystemExit(f"{folder.name} failed (exit {proc.returncode}): see {folder.parent}/{folder.name}.log")
            print(f"  done {folder.name}: {time.perf_counter() - t0:.0f} s", flush=True)


def compare(records: dict, seeds: list, factors: list, stages=STAGES_CM) -> dict:
    """records[(factor, seed)][cm] -> the stage records; the comparison of module docstring (the
    CONTEXT rows get the same numbers, never a verdict)."""
    ref, out = factors[0], {}
    judged = {key for key, _, _ in QUANTITIES}
    for cm in stages:
        for key, _, _ in QUANTITIES + CONTEXT:
            vals = {f: {s: (records.get((f, s)) or {}).get(cm, {}) or {} for s in seeds} for f in factors}
            vals = {f: {s: r.get(key) for s, r in v.items() if r.get(key) is not None} for f, v in vals.items()}
            row = {"per_seed": {str(f): {str(s): x for s, x in v.items()} for f, v in vals.items()}}
            for f, v in vals.items():
                row[f"mean_v{f:g}"] = statistics.fmean(v.values()) if v else None
                row[f"spread_v{f:g}"] = max(v.values()) - min(v.values()) if len(v) > 1 else None
            for f in factors[1:]:
                paired = {s: vals[f][s] - vals[ref][s] for s in seeds if s in vals[f] and s in vals[ref]}
                row[f"paired_change_v{f:g}"] = {str(s): d for s, d in paired.items()}
                m0, m1, spread = row[f"mean_v{ref:g}"], row[f"mean_v{f:g}"], row[f"spread_v{ref:g}"]
                change = None if m0 is None or m1 is None else m1 - m0
                row[f"change_of_mean_v{f:g}"] = change
                row[f"passes_v{f:g}"] = (None if key not in judged or change is None or spread is None or
                                         len(paired) < len(seeds) else bool(abs(change) < spread or change == 0))
            out[f"{cm}cm/{key}"] = row
    return out


def direction(records: dict, seeds: list, factors: list, stages=STAGES_CM) -> dict:
    """Per judged quantity and slower factor, over all ``stages``: the paired changes (slower minus reference,
    same seed and stage) counted lower / higher / equal, each seed's mean change over its stages, their mean,
    and the exact two-sided sign-flip p-value of the per-seed means (module docstring).  The verdict of
    :func:`compare` is untouched; this is what a systematic shift too small for the spread shows up in."""
    import itertools

    ref, out = factors[0], {}
    for key, _, _ in QUANTITIES:
        for f in factors[1:]:
            per_seed, pairs = {}, []
            for s in seeds:
                d = []
                for cm in stages:
                    a = ((records.get((ref, s)) or {}).get(cm) or {}).get(key)
                    b = ((records.get((f, s)) or {}).get(cm) or {}).get(key)
                    if a is not None and b is not None:
                        d.append(b - a)
                pairs += d
                if d:
                    per_seed[str(s)] = {"mean_change": statistics.fmean(d), "stages": len(d)}
            means = [v["mean_change"] for v in per_seed.values()]
            p = None
            if means and any(means):
                obs = abs(statistics.fmean(means))
                flips = list(itertools.product((1, -1), repeat=len(means)))
                p = sum(abs(statistics.fmean([g * m for g, m in zip(sg, means)])) >= obs * (1 - 1e-12)
                        for sg in flips) / len(flips)
            out[f"{key}/v{f:g}"] = {
                "lower": sum(d < 0 for d in pairs), "higher": sum(d > 0 for d in pairs),
                "equal": sum(d == 0 for d in pairs), "pairs": len(pairs), "per_seed": per_seed,
                "mean_of_seed_means": statistics.fmean(means) if means else None,
                "sign_flip_p": 1.0 if means and not any(means) else p}
    return out


def chance_failure_fraction(n_seeds: int, rho: float = 0.0, trials: int = 200_000, seed: int = 0) -> float:
    """The fraction of cells that fail the spread criterion when there is no rate effect at all: the
    reference runs' values are ``n_seeds`` independent normal draws, the slower runs' values the same seeds'
    with correlation ``rho`` (0: an independent realisation; > 0: the shared packing still shows) and the same
    scatter; a cell fails when ``|mean change| >= spread``.  Monte Carlo with a fixed generator (a continuous
    quantity: ties, as in thrust counts, pass and are not modelled)."""
    import numpy as np

    if n_seeds < 2 or not 0.0 <= rho < 1.0 or trials < 1:
        raise ValueError(f"chance_failure_fraction: need n_seeds >= 2, 0 <= rho < 1, trials >= 1; got "
                         f"{n_seeds}, {rho}, {trials}")
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((trials, n_seeds))
    b = rho * a + (1.0 - rho * rho) ** 0.5 * rng.standard_normal((trials, n_seeds))
    return float(np.mean(np.abs(b.mean(axis=1) - a.mean(axis=1)) >= np.ptp(a, axis=1)))


def markdown(cmp: dict, meta: dict, factors: list, labels: dict | None = None) -> str:
    """The report; ``labels`` names the run sets (default ``x<factor>``: wall-speed factors)."""
    ref, judged = factors[0], {key for key, _, _ in QUANTITIES}
    lab = {f: (labels or {}).get(f, f"x{f:g}") for f in factors}
    at = {f: f"in {lab[f]}" if labels else f"at {lab[f]}" for f in factors}
    if labels:
        lines = [f"# Two run sets: {' against '.join(lab[f] for f in factors[::-1])}, scale {meta['scale']:g}, "
                 f"seeds {', '.join(map(str, meta['seeds']))}", "",
                 "The rate test's criterion applied to two sets of runs at the same wall speed: a change passes "
                 f"when it moves the mean by less than the seed-to-seed spread of '{lab[ref]}'.", ""]
    else:
        lines = [f"# Rate test: wall speed x {' / '.join(f'{f:g}' for f in factors)}, scale {meta['scale']:g}, "
                 f"seeds {', '.join(map(str, meta['seeds']))}", "",
                 "Criterion (issue 11): halving the wall speed changes slope, thrust count and wall force by less "
                 "than the seed-to-seed spread (max - min over the seeds at the reference speed).", ""]
    for f in factors[1:]:
        lines += [f"| stage | quantity | per seed {at[ref]} | per seed {at[f]} | change per seed | "
                  f"change of the mean | spread ({lab[ref]}) | passes |", "|---|---|---|---|---|---|---|---|"]
        for cm in meta.get("stages", STAGES_CM):
            for key, label, fmt in QUANTITIES + CONTEXT:
                r = cmp.get(f"{cm}cm/{key}")
                if r is None:  # a comparison made before the row existed
                    continue

                def fm(v, fmt=fmt):
                    return "-" if v is None else fmt.format(v)
                a = " / ".join(fm(v) for v in r["per_seed"][str(ref)].values()) or "-"
                b = " / ".join(fm(v) for v in r["per_seed"][str(f)].values()) or "-"
                d = " / ".join(f"{v:+.2f}" for v in r[f"paired_change_v{f:g}"].values()) or "-"
                ch = r[f"change_of_mean_v{f:g}"]
                p = r[f"passes_v{f:g}"]
                verdict = ("(context)" if key not in judged
                           else "-" if p is None else "yes" if p else "no")
                lines.append(f"| {cm} cm | {label} | {a} | {b} | {d} | {'-' if ch is None else f'{ch:+.2f}'} | "
                             f"{fm(r[f'spread_v{ref:g}'])} | {verdict} |")
        lines.append("")
        lines += _direction_lines(cmp, meta, ref, f, at if labels else None)
    lines += ["Runs (wall speed, planned shortening steps, shortening reached (full-size cm) and its wall time):", ""]
    for name, r in meta["runs"].items():
        lines.append(f"- `{name}`: {r.get('wall_speed_m_per_s') or float('nan'):.4g} m/s, "
                     f"{r.get('shortening_steps') or 0:,} steps, reached {r.get('reached_cm') or 0:.0f} cm"
                     f"{'' if r.get('complete') else ' (incomplete)'} in "
                     f"{r.get('shorten_wall_seconds') or float('nan'):.0f} s, {r.get('particles') or 0:,} disks")
    return "\n".join(lines) + "\n"


def _direction_lines(cmp: dict, meta: dict, ref: float, f: float, at: dict | None = None) -> list:
    """The verdict count, its chance level, and the direction table (``meta["direction"]``) for factor f."""
    stages, judged = meta.get("stages", STAGES_CM), [key for key, _, _ in QUANTITIES]
    other = "the slower run" if at is None else "the compared run"   # None: a rate test (speed factors)
    at = at or {ref: f"at x{ref:g}", f: f"at x{f:g}"}
    verdicts = [(key, cmp.get(f"{cm}cm/{key}", {}).get(f"passes_v{f:g}")) for cm in stages for key in judged]
    failed = [k for k, v in verdicts if v is False]
    lines = [f"Cells judged: {sum(v is not None for _, v in verdicts)}, failed: {len(failed)}"
             + (" (" + ", ".join(f"{label} {failed.count(key)}" for key, label, _ in QUANTITIES
                                 if failed.count(key)) + ")" if failed else "") + "."]
    chance = meta.get("chance_failure")
    if chance:
        lines[-1] += (f" With {chance['n_seeds']} seeds and no rate effect at all, a continuous quantity's cell "
                      f"fails by chance in {100 * chance['rho_0']:.1f} % of cells ({other} an independent "
                      f"realisation) or {100 * chance['rho_0.5']:.1f} % (correlated 0.5 with the same seed's "
                      f"reference run); Monte Carlo of normal scatter, {chance['trials']:,} trials "
                      "(`chance_failure_fraction`); thrust counts tie and pass more often.")
    rows = [(key, label, (meta.get("direction") or {}).get(f"{key}/v{f:g}")) for key, label, _ in QUANTITIES]
    rows = [r for r in rows if r[2] and r[2]["pairs"]]
    if rows:
        lines += ["", f"Direction over the stages {', '.join(map(str, stages))} cm (no verdict; a systematic shift "
                  "smaller than the spread shows here): seed-stage pairs lower / higher / equal "
                  f"{at[f]} than {at[ref]}, each seed's mean change over its stages, and the exact sign-flip "
                  "p-value of those per-seed means (two-sided; the seeds are the replicates).", "",
                  f"| quantity | lower / higher / equal {at[f]} | mean change per seed (stages) | "
                  "mean of the seeds' means | sign-flip p |", "|---|---|---|---|---|"]
        for key, label, d in rows:
            per = " / ".join(f"{s}: {v['mean_change']:+.2f} ({v['stages']})" for s, v in d["per_seed"].items())
            m, p = d["mean_of_seed_means"], d["sign_flip_p"]
            lines.append(f"| {label} | {d['lower']} / {d['higher']} / {d['equal']} of {d['pairs']} | {per} | "
                         f"{'-' if m is None else f'{m:+.2f}'} | {'-' if p is None else f'{p:.2f}'} |")
    return lines + [""]


def run_summary(folder: Path, m: dict, shortening: float | None = None) -> dict:
    """The report's line about one run: its speed, planned steps, how far it got and in what wall time."""
    run = m["run"]
    return {"complete": complete(folder, shortening), "wall_speed_m_per_s": run.get("wall_speed_m_per_s"),
            "shortening_steps": (run.get("snapshot_steps") or [0])[-1],
            "shorten_wall_seconds": run.get("shorten_wall_seconds"), "particles": run.get("particles"),
            "reached_cm": 100 * max((x.get("shortening_m", 0.0) for x in m["snapshots"]), default=0.0)}


def chance_meta(n_seeds: int, trials: int = 200_000) -> dict:
    """``meta["chance_failure"]``: the chance failure fractions the report quotes."""
    return {"n_seeds": n_seeds, "trials": trials, "rho_0": chance_failure_fraction(n_seeds, 0.0, trials),
            "rho_0.5": chance_failure_fraction(n_seeds, 0.5, trials)}


def write_report(out: Path, stem: str, cmp: dict, meta: dict, md: str) -> None:
    """OUT/<stem>.json and OUT/<stem>.md, atomically; the markdown is printed too."""
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / f"{stem}.json") as tmp:
        Path(tmp).write_text(json.dumps({"meta": meta, "comparison": cmp}, indent=2))
    with atomic_path(out / f"{stem}.md") as tmp:
        Path(tmp).write_text(md)
    print(md)


def compare_sets(a) -> dict:
    """``--compare REF OTHER``: the report of :func:`main` for two run sets at one speed (their seedN/ folders)."""
    from paper_reproduction import stage_record
    labels = dict(zip((1.0, 2.0), a.labels or [d.name for d in a.compare]))
    records, runs = {}, {}
    for f, base in zip((1.0, 2.0), a.compare):
        for s in a.seeds:
            d = base / f"seed{s}"
            if not (d / "metrics.json").is_file():
                raise SystemExit(f"--compare: {d} holds no metrics.json")
            m = json.loads((d / "metrics.json").read_text())
            records[(f, s)] = {cm: stage_record(m, cm, d) for cm in a.stages}
            runs[f"{labels[f]}: seed{s}"] = run_summary(d, m)
    factors = [1.0, 2.0]
    cmp = compare(records, a.seeds, factors, a.stages)
    meta = {"scale": a.scale, "seeds": a.seeds, "sets": {labels[f]: str(b) for f, b in zip(factors, a.compare)},
            "stages": a.stages, "runs": runs, "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "direction": direction(records, a.seeds, factors, a.stages), "chance_failure": chance_meta(len(a.seeds))}
    write_report(a.out or a.compare[1], "comparison", cmp, meta, markdown(cmp, meta, factors, labels))
    return cmp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="dem run --scale (default 1: full size)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 0.5],
                    help="wall-speed factors, the first the reference (default 1 0.5)")
    ap.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "results" / "rate_runs")
    ap.add_argument("--out", type=Path, default=None, help="report folder (default: RUNS)")
    ap.add_argument("--threads", type=int, default=1, help="numba threads per run")
    ap.add_argument("--jobs", type=int, default=1, help="runs at once")
    ap.add_argument("--config", type=Path, default=None, help="TOML overrides for every run")
    ap.add_argument("--only-existing", action="store_true", help="report what the run folders hold; run nothing")
    ap.add_argument("--shortening", type=float, default=None, metavar="M",
                    help="total full-size shortening of each run in m (default: the configuration's, 0.10); "
                         "a finished shorter run in RUNS is extended to it")
    ap.add_argument("--stages", type=int, nargs="+", default=list(STAGES_CM),
                    help="full-size cm of shortening to compare at (default 2 6 10); snapshots fall every cm")
    ap.add_argument("--compare", nargs=2, metavar=("REF", "OTHER"), type=Path, default=None,
                    help="instead of a rate test: compare two existing run sets at the same speed (e.g. two "
                         "settlings), folders holding seedN/ run folders; runs nothing; --labels names them")
    ap.add_argument("--labels", nargs=2, metavar=("REF", "OTHER"), default=None,
                    help="names of the two --compare sets in the report (default: their folder names)")
    a = ap.parse_args(argv)
    if a.compare is not None:
        return compare_sets(a)
    if not (a.scale > 0 and a.threads >= 1 and a.jobs >= 1 and len(a.seeds) >= 2 and len(a.factors) >= 2
            and all(f > 0 for f in a.factors) and (a.shortening is None or a.shortening > 0)):
        raise SystemExit("need --scale > 0, --threads/--jobs >= 1, at least two seeds, two factors > 0 "
                         "and --shortening > 0")
    if a.config is not None and not a.config.is_file():
        raise SystemExit(f"--config {a.config}: no such file")
    from paper_reproduction import stage_record
    a.runs.mkdir(parents=True, exist_ok=True)
    out = a.out or a.runs
    folders = {(f, s): a.runs / run_name(a.scale, f, s) for f in a.factors for s in a.seeds}
    if not a.only_existing:
        cfgs = {f: speed_config(a.runs, f, a.config) for f in a.factors}
        jobs = [(d, command(d, a.scale, s, cfgs[f], a.threads, a.shortening)) for (f, s), d in folders.items()
                if not complete(d, a.shortening)]
        print(f"{len(jobs)} run(s) to do, {a.jobs} at a time, {a.threads} thread(s) each; load "
              f"{os.getloadavg()[0]:.2f}", flush=True)
        run_all(jobs, a.jobs, a.threads)
    records, runs = {}, {}
    for (f, s), d in folders.items():
        if not (d / "metrics.json").is_file():
            continue
        m = json.loads((d / "metrics.json").read_text())
        records[(f, s)] = {cm: stage_record(m, cm, d) for cm in a.stages}
        runs[d.name] = run_summary(d, m, a.shortening)
    cmp = compare(records, a.seeds, a.factors, a.stages)
    meta = {"scale": a.scale, "seeds": a.seeds, "factors": a.factors, "stages": a.stages, "runs": runs,
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "load_average": os.getloadavg(),
            "direction": direction(records, a.seeds, a.factors, a.stages), "chance_failure": chance_meta(len(a.seeds))}
    write_report(out, "rate_test", cmp, meta, markdown(cmp, meta, a.factors))
    return cmp


if __name__ == "__main__":
    main()
