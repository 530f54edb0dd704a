"""DEM engine speed on a shortening-like phase: particle-steps per second.

    python benchmarks/dem_speed.py [--scale S ...] [--steps N] [--threads T ...]
                                   [--repeats R] [--json PATH]

Scene: a dense packing of disks (radii uniform 0.3-0.6 mm, sand-like density
1560 kg/m^3) in a box 3.9 cm high and ``0.35 * S`` m long, settled under gravity
(S = 0.25, 1, 4 give about 4,300, 17,000 and 69,000 disks; S = 1 is the
full-size sandbox).  Settlement: kinetic energy below 1e-6 M g (1 mm), checked
every 1000 steps, at most 60,000 steps.  The settled packing is built once and cached under
``benchmarks/results/`` (gitignored), so settling is never timed.  The timed
phase is the shortening: the right wall moves inward by 1.07e-6 m per step (the
paper's PFC2D rate), with gravity and Cundall local damping on, as in the
sandbox.  Every configuration is run without bonds and with contact bonds
between all touching pairs (strong enough not to break), so the cost of the
bond kernel shows.  Reported: median over repeats of particle-steps per
second (wall clock), the speed-up of 2 threads over 1 (same run), contacts per
particle, and the process CPU time: on a shared machine the wall-clock rate
mostly measures the other processes, while particle-steps per CPU-second of a
one-thread run is the engine's own cost per core.

Anchor (DESIGN.md section 6, measured on this machine): LAMMPS GRANULAR
``gran/hooke/history`` 2D, 16,992 disks, 3.5 contacts per disk: 6.6 M
particle-steps/s on one core, 11.9 M on two MPI ranks.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from dem.materials import Material, MaterialTable  # noqa: E402
from dem.simulation import Simulation  # noqa: E402
from dem.state import ParticleState  # noqa: E402
from dem.walls import box_walls  # noqa: E402
from fem_strain import atomic_path  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
HEIGHT = 0.039
RHO = 1560.0
KN = 1e6            # N/m per disk (pair stiffness kn/2)
SETTLE_KN = 1e5     # softer for a cheaper settlement; re-relaxed at KN before timing
LAMMPS_1 = 6.6e6
LAMMPS_2 = 11.9e6


def materials(kn, cohesive=False):
    s = 1e3 if cohesive else 0.0
    return MaterialTable([Material("sand", RHO, kn=kn, friction=0.5, restitution=0.5,
                                   bond_normal_strength=s, bond_shear_strength=s),
                          Material("wall", 0.0, kn=np.inf, friction=0.35, restitution=0.5)])


def packing_path(scale):
    return RESULTS / f"dem_packing_s{scale:g}.npz"


def build_packing(scale, seed=0, log=print):
    """Settle a packing once (hex lattice of 1.2 mm spacing, fall, settle)."""
    path = packing_path(scale)
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    length = 0.35 * scale
    rng = np.random.default_rng(seed)
    a = 1.2e-3
    nx = int(length / a) - 1
    # lattice packing fraction ~0.53, settled ~0.83: start that much higher
    ny = int(HEIGHT * 0.83 / 0.53 / (a * math.sqrt(3) / 2)) + 1
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny))
    x = (ii + 0.5 + 0.5 * (jj % 2)) * a
    y = (jj + 0.6) * a * math.sqrt(3) / 2
    keep = x.ravel() < length - 0.6e-3
    pos = np.c_[x.ravel(), y.ravel()][keep]
    r = rng.uniform(3e-4, 6e-4, pos.shape[0])
    mats = materials(SETTLE_KN)
    st = ParticleState.create(pos, r, mats.densities)
    # serial kernels: the settlement is not timed, and a shared machine makes
    # thread barriers slow
    sim = Simulation(st, mats, box_walls(0.0, length, 0.0, 1.0, 1), gravity=(0, -9.81), local_damping=0.7,
                     parallel=False)
    ref = st.mass.sum() * 9.81 * 1e-3
    t0 = time.perf_counter()
    for k in range(60):
        sim.run(1000)
        ke = sim.kinetic_energy()
        log(f"    {sim.step} steps, KE/(M g 1mm) = {ke / ref:.2e}")
        if ke < 1e-6 * ref:
            break
    log(f"  settled {st.n} disks in {sim.step} steps ({time.perf_counter() - t0:.0f} s), KE/(M g 1mm) = {ke / ref:.2e}")
    d = dict(pos=sim.state.pos.copy(), radius=sim.state.radius.copy(), length=np.float64(length))
    RESULTS.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        np.savez(tmp, **d)
    return d


def relaxed_packing(scale, log=print):
    """The settled packing relaxed at the benchmark stiffness KN (cached): the
    common starting point of our runs and of LAMMPS's."""
    path = RESULTS / f"dem_relaxed_s{scale:g}.npz"
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    pack = build_packing(scale, log=log)
    mats = materials(KN)
    st = ParticleState.create(pack["pos"], pack["radius"], mats.densities)
    length = float(pack["length"])
    sim = Simulation(st, mats, box_walls(0.0, length, 0.0, 1.0, 1), gravity=(0, -9.81), local_damping=0.7,
                     parallel=False)
    ref = st.mass.sum() * 9.81 * 1e-3
    # the stiffer contacts push the soft-settled grains apart a little: give the
    # packing up to 20,000 steps to come back to rest
    for _ in range(20):
        sim.run(1000)
        if sim.kinetic_energy() < 1e-7 * ref:
            break
    log(f"  relaxed at kn = {KN:g} N/m: {sim.step} steps, KE/(M g 1mm) = {sim.kinetic_energy() / ref:.2e}, "
        f"{sim.contacts_per_particle():.2f} contacts/disk")
    d = dict(pos=sim.state.pos.copy(), radius=sim.state.radius.copy(), length=np.float64(length))
    with atomic_path(path) as tmp:
        np.savez(tmp, **d)
    return d


def make_sim(pack, bonds):
    mats = materials(KN, cohesive=bonds)
    st = ParticleState.create(pack["pos"], pack["radius"], mats.densities)
    length = float(pack["length"])
    sim = Simulation(st, mats, box_walls(0.0, length, 0.0, 1.0, 1), gravity=(0, -9.81), local_damping=0.7)
    if bonds:
        sim.make_bonds(tolerance=0.02)
    sim.set_wall_velocity("right", (-1.07e-6 / sim.dt, 0.0))
    sim.run(200)      # warm-up with the moving wall (and compilation), not timed
    return sim


def measure(pack, threads, bonds, steps, repeats):
    numba.set_num_threads(threads)
    sim = make_sim(pack, bonds)
    secs, cpus = [], []
    for _ in range(repeats):
        r0 = sim.kernel_calls["rebuild"]
        c0 = time.process_time()
        t0 = time.perf_counter()
        sim.run(steps)
        secs.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    n = sim.state.n
    sec = statistics.median(secs)
    cpu = statistics.median(cpus)
    return dict(particles=n, steps=steps, threads=threads, bonds=bonds,
                n_bonds=0 if sim.bonds is None else int(sim.bonds.n_intact),
                seconds=sec, seconds_all=secs, particle_steps_per_s=n * steps / sec,
                cpu_seconds=cpu, cpu_utilisation=cpu / sec,
                particle_steps_per_cpu_s=n * steps / cpu,
                contacts_per_particle=sim.contacts_per_particle(),
                rebuilds_per_1000_steps=1000.0 * (sim.kernel_calls["rebuild"] - r0) / steps,
                parallel_kernels=sim._use_parallel(), dt=sim.dt)


LAMMPS_INPUT = """# written by benchmarks/dem_speed.py: the same packing, same dt, skin and masses
units si
dimension 2
boundary f f p
atom_style sphere
newton off
comm_modify vel yes
read_data {data}
set group all density/disc {rho}
pair_style gran/hooke/history {kn} {kt} {gn} {gt} 0.5 1
pair_coeff * *
neighbor {skin} bin
neigh_modify delay 0 every 1 check yes
timestep {dt}
fix 1 all nve/sphere disc
fix 2 all enforce2d
fix 3 all gravity 9.81 vector 0 -1 0
fix 4 all wall/gran hooke/history {kwall} {ktwall} {gn} {gt} 0.35 1 yplane 0.0 NULL
fix 5 all wall/gran hooke/history {kwall} {ktwall} {gn} {gt} 0.35 1 xplane 0.0 NULL
variable dxw equal -{vwall}*time
region rw plane {length} 0 0 -1 0 0 move v_dxw NULL NULL units box
fix 6 all wall/gran/region hooke/history {kwall} {ktwall} {gn} {gt} 0.35 1 region rw
fix 7 all viscous {gamma}
compute c all contact/atom
compute cm all reduce ave c_c
thermo_style custom step atoms c_cm
thermo {steps}
run 200
run {steps}
"""


def run_lammps(pack, python, ranks, steps, dt, skin, workdir):
    """The same packing in LAMMPS (GRANULAR gran/hooke/history), timed by
    LAMMPS's own 'Loop time'.  Linear spring-dashpot with tangential history and
    Coulomb friction, like ours; masses set to rho pi r^2 (density/disc).
    LAMMPS has no Cundall local damping: ``fix viscous`` (relaxation time 100
    steps) keeps the packing quasi-static instead, so that the contact count
    stays comparable (without it the wall kicks the packing loose).  The moving
    wall is a moving region wall.  Returns a record or None."""
    import re
    import shutil
    import subprocess
    workdir.mkdir(parents=True, exist_ok=True)
    pos, rad = pack["pos"], pack["radius"]
    length = float(pack["length"])
    data = workdir / "packing.data"
    with open(data, "w") as fh:
        fh.write(f"LAMMPS data: dem_speed packing\n\n{len(rad)} atoms\n1 atom types\n\n"
                 f"-0.001 {length + 0.001} xlo xhi\n-0.001 0.2 ylo yhi\n-0.0005 0.0005 zlo zhi\n\nAtoms # sphere\n\n")
        for k in range(len(rad)):
            fh.write(f"{k + 1} 1 {2 * rad[k]:.17g} {RHO} {pos[k, 0]:.17g} {pos[k, 1]:.17g} 0\n")
    m_eff = RHO * math.pi * float(np.mean(rad**2)) / 2
    kn = KN / 2                                     # our series pair stiffness
    gn = 2 * 0.215 * math.sqrt(kn / m_eff)           # e = 0.5 at the mean effective mass
    inp = workdir / "in.dem"
    gamma = RHO * math.pi * float(np.mean(rad**2)) / (100 * dt)
    inp.write_text(LAMMPS_INPUT.format(data=data.name, rho=RHO, kn=kn, kt=kn, gn=gn, gt=gn, skin=skin, dt=dt,
                                       gamma=gamma,
                                       kwall=KN, ktwall=KN, length=length, vwall=1.07e-6 / dt, steps=steps))
    mpiexec = shutil.which("mpiexec")
    lmp = str(Path(python).with_name("lmp"))
    cmd = ([mpiexec, "-n", str(ranks)] if ranks > 1 else []) + [lmp, "-in", inp.name, "-log", "log.lammps",
                                                                "-screen", "none"]
    env = dict(os.environ)
    if "LAMMPS_LD_LIBRARY_PATH" in env:
        env["LD_LIBRARY_PATH"] = env["LAMMPS_LD_LIBRARY_PATH"]
    try:
        subprocess.run(cmd, cwd=workdir, env=env, check=True, timeout=3600, capture_output=True)
    except Exception as e:   # optional comparison: report, do not fail the benchmark
        print(f"  LAMMPS run failed: {e}")
        return None
    log_text = (workdir / "log.lammps").read_text()
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", log_text)
    sec, procs, nst, natoms = loops[-1]
    sec, nst, natoms = float(sec), int(nst), int(natoms)
    cpu_use = re.findall(r"([0-9.]+)% CPU use", log_text)
    cpu_frac = float(cpu_use[-1]) / 100 if cpu_use else float("nan")
    rows = re.findall(r"^\s*(\d+)\s+(\d+)\s+([0-9.eE+-]+)\s*$", log_text, re.M)
    cpp = float(rows[-1][2]) if rows else float("nan")
    return dict(code="lammps", particles=natoms, steps=nst, threads=int(procs), bonds=False, seconds=sec,
                particle_steps_per_s=natoms * nst / sec, contacts_per_particle=cpp,
                cpu_utilisation=cpu_frac, particle_steps_per_cpu_s=natoms * nst / (sec * cpu_frac * int(procs)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, action="append", help="sandbox scale(s) (default 0.25 1 4)")
    ap.add_argument("--steps", type=int, default=None, help="steps per repeat (default ~ 2e7 / N)")
    ap.add_argument("--threads", type=int, action="append", help="thread count(s) (default 1 2)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-bonds-comparison", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--lammps", metavar="PYTHON", default=None,
                    help="python of a venv with the PyPI 'lammps' package: run LAMMPS on the same packing "
                         "(1 and 2 MPI ranks) and report the ratio; LAMMPS_LD_LIBRARY_PATH is passed on")
    args = ap.parse_args(argv)
    scales = args.scale or [0.25, 1.0, 4.0]
    threads = args.threads or [1, 2]
    records = []
    print(f"numba {numba.__version__}, threading layer {numba.config.THREADING_LAYER}, "
          f"{os.cpu_count()} cpus; load average {os.getloadavg()[0]:.2f}", flush=True)
    for s in scales:
        pack = relaxed_packing(s)
        n = pack["pos"].shape[0]
        steps = args.steps or max(200, int(1e7 / n))
        for bonds in ([False] if args.no_bonds_comparison else [False, True]):
            for t in threads:
                rec = measure(pack, t, bonds, steps, args.repeats)
                rec["scale"] = s
                records.append(rec)
                print(f"  scale {s:g}: {rec['particles']} disks, {t} thread(s), bonds {'on ' if bonds else 'off'}: "
                      f"{rec['particle_steps_per_s'] / 1e6:6.2f} M particle-steps/s "
                      f"({rec['seconds']:.2f} s for {steps} steps, CPU use {100 * rec['cpu_utilisation']:.0f} %), "
                      f"{rec['contacts_per_particle']:.2f} contacts/disk", flush=True)
        if args.lammps:
            ours = [r for r in records if r["scale"] == s and not r["bonds"]]
            for t in threads:
                runs = [run_lammps(pack, args.lammps, t, steps, ours[0]["dt"], 0.25 * float(np.mean(pack["radius"])),
                                   RESULTS / f"lammps_s{s:g}_np{t}") for _ in range(args.repeats)]
                runs = [r for r in runs if r]
                if not runs:
                    continue
                rec = dict(runs[0], seconds=statistics.median(r["seconds"] for r in runs),
                           seconds_all=[r["seconds"] for r in runs], scale=s)
                rec["particle_steps_per_s"] = rec["particles"] * rec["steps"] / rec["seconds"]
                mine = [r for r in ours if r["threads"] == t]
                if mine:
                    rec["ours_over_lammps"] = mine[0]["particle_steps_per_s"] / rec["particle_steps_per_s"]
                records.append(rec)
                print(f"  LAMMPS {t} rank(s): {rec['particle_steps_per_s'] / 1e6:6.2f} M particle-steps/s, "
                      f"{rec['contacts_per_particle']:.2f} contacts/disk; ours / LAMMPS = "
                      f"{rec.get('ours_over_lammps', float('nan')):.2f}", flush=True)
    print()
    print(f"{'disks':>7} {'bonds':>5} {'thr':>3} {'M p-steps/s':>11} {'vs LAMMPS':>9} {'2thr/1thr':>9} {'cont/disk':>9}"
          f" {'CPU use':>7} {'M p-steps/CPU-s':>15}")
    for r in records:
        if r.get("code") == "lammps":
            print(f"{r['particles']:>7} {'LAMMPS':>5} {r['threads']:>3} {r['particle_steps_per_s'] / 1e6:>11.2f} "
                  f"{'':>9} {'':>9} {r['contacts_per_particle']:>9.2f}   ours/LAMMPS {r.get('ours_over_lammps', float('nan')):.2f}")
            continue
        base = [q for q in records if q["particles"] == r["particles"] and q["bonds"] == r["bonds"]
                and q["threads"] == 1 and q.get("code") != "lammps"]
        sp = r["particle_steps_per_s"] / base[0]["particle_steps_per_s"] if base else float("nan")
        lam = LAMMPS_1 if r["threads"] == 1 else LAMMPS_2
        r["speedup_vs_1_thread"] = sp
        r["ratio_vs_lammps_anchor"] = r["particle_steps_per_s"] / lam
        print(f"{r['particles']:>7} {('on' if r['bonds'] else 'off'):>5} {r['threads']:>3} "
              f"{r['particle_steps_per_s'] / 1e6:>11.2f} {r['ratio_vs_lammps_anchor']:>9.2f} {sp:>9.2f} "
              f"{r['contacts_per_particle']:>9.2f} {100 * r['cpu_utilisation']:>6.0f}% "
              f"{r['particle_steps_per_cpu_s'] / 1e6:>15.2f}")
    print("LAMMPS anchor: 6.6 M (1 core) / 11.9 M (2 ranks) particle-steps/s, 16,992 disks, 3.5 contacts/disk")
    if args.json:
        out = dict(benchmark="dem_speed", lammps_anchor=dict(one_core=LAMMPS_1, two_ranks=LAMMPS_2,
                                                             particles=16992, contacts_per_particle=3.5),
                   load_average=os.getloadavg(), records=records)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(out, indent=2))
    return records


if __name__ == "__main__":
    main()
