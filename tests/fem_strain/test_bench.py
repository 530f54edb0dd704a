"""The error-against-run-time report: schema, internal consistency, Pareto front, PNG."""
import json
import statistics

import numpy as np
import pytest

from fem_strain.benchmark.runner import (FIELDS, OPTION_SETS, QUICK, band_table, bench_main, gauge_table, option_sets,
                                         pareto_front)

KEYS = {"method", "options", "deformation", "layout", "n_particles", "field", "rms", "rms_interior",
        "rms_boundary", "max_error", "time_s", "peak_mem_mb", "n_flagged", "pareto"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    p, q = d / "b.json", d / "b.png"
    assert bench_main(["--quick", "--json", str(p), "--plot", str(q), "--no-progress"]) == 0
    return json.loads(p.read_text()), q


def test_quick_schema_and_png(quick):
    recs, png = quick
    runs = {(r["layout"], r["n_particles"], r["deformation"], r["method"], r["options_label"]) for r in recs}
    n_sets = sum(len(option_sets(m, d, 10000)) for m in OPTION_SETS for d in QUICK["deformations"])
    assert len(runs) == 2 * 2 * n_sets  # 2 layouts x 2 sizes x (option sets per deformation)
    assert {"paper", "mls h=1s", "idw h=1s"} <= {r["options_label"] for r in recs if r["method"] == "fd"}
    assert any(r["options_label"].startswith("gauge=") for r in recs if r["deformation"] == "noisy_nonlinear")
    assert len(recs) == len(runs) * len(FIELDS)
    for r in recs:
        assert KEYS <= set(r)
        assert r["field"] in FIELDS and r["method"] in OPTION_SETS
        assert r["time_s"] > 0 and r["rms"] >= 0 and r["max_error"] >= r["rms"] * (1 - 1e-12)
        assert r["time_s"] == statistics.median(r["times_s"])
        # the overall RMS is the count-weighted combination of the interior and boundary ones
        nb, nv = r["n_boundary"], r["n_valid"]
        total = (r["rms_interior"] ** 2 * (nv - nb) + r["rms_boundary"] ** 2 * nb) / nv
        assert np.isclose(r["rms"] ** 2, total, rtol=1e-9)
        assert r["n_valid"] + r["n_flagged"] == r["n_particles"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_quick_errors_are_sane(quick):
    recs, _ = quick
    by = {(r["layout"], r["n_particles"], r["method"], r["options_label"], r["field"]): r for r in recs
          if r["deformation"] == "nonlinear"}
    # FEM with patch recovery is first order or better: 10x particles cut its error at least 2.5x (smooth map)
    for lay in ("jittered", "packing"):
        n_small, n_big = sorted({r["n_particles"] for r in recs if r["layout"] == lay})
        for f in FIELDS:
            small = by[(lay, n_small, "fem", "ppr", f)]["rms"]
            big = by[(lay, n_big, "fem", "ppr", f)]["rms"]
            assert big < small / 2.5
    assert any(r["pareto"] for r in recs if r["method"] == "fem")
    # the report's claims at N = 1e4: MLS-FD beats the paper's FD in the boundary band (measured ~1/50 on the
    # smooth map), the adaptive recovery beats area averaging in the band, a gauge beats the default on noise
    for lay in ("jittered", "packing"):
        n_big = max(r["n_particles"] for r in recs if r["layout"] == lay)
        for f in FIELDS:
            mls = by[(lay, n_big, "fd", "mls h=1s", f)]
            paper = by[(lay, n_big, "fd", "paper", f)]
            assert mls["rms_boundary"] < paper["rms_boundary"] / 3
    runs = {(r["layout"], r["n_particles"], r["deformation"], r["method"], r["options_label"]): r
            for r in recs if r["field"] == "E12"}
    for lay in ("jittered", "packing"):
        n_big = max(r["n_particles"] for r in recs if r["layout"] == lay)
        ada = runs[(lay, n_big, "band4", "fem", "adaptive")]
        avg = runs[(lay, n_big, "band4", "fem", "average")]
        assert ada["rms_interior"] < avg["rms_interior"] and ada["rms_boundary"] < avg["rms_boundary"]
        noisy = {k[4]: r["rms"] for k, r in runs.items() if k[:4] == (lay, n_big, "noisy_nonlinear", "fem")}
        assert min(v for k, v in noisy.items() if k.startswith("gauge=")) < noisy["adaptive"] / 3
    assert "band4" in band_table(recs) and "best fem" in gauge_table(recs)


def test_pareto_front_against_brute_force():
    rng = np.random.default_rng(0)
    t, e = rng.uniform(0, 1, 60), rng.uniform(0, 1, 60)
    front = pareto_front(t, e)
    brute = [not np.any((t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i]))) for i in range(60)]
    np.testing.assert_array_equal(front, brute)


def test_bad_flags_exit_with_a_message(capsys):
    with pytest.raises(SystemExit):
        bench_main(["--methods", "fem,voronoi", "--sizes", "1e3"])
    assert "voronoi" in capsys.readouterr().err
