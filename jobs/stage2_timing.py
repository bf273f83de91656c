"""Stage 2 alone, timed: the synthetic system of issue 16's bound (600 km x 600 km at 10 km cells,
8 radars: 57,600 unknowns, 8,640 encounters; ``benchmark.synthetic_system``) solved as the
benchmark's row "stage 2 alone" does (fixed lambda, sandwich sds by 48 probes), several times.

    PYTHONPATH=<tree> python jobs/stage2_timing.py [--side 60] [--repeats 3] [--no-sandwich]
        [--split [--no-prior-scale]]

Prints, per repeat, the factorise + solve seconds and the whole call's (with the sds; wall, and
this process's CPU: all its threads), then the best and the median; the cells are built once,
before, and not timed (by a tree without ``synthetic_system``, once per repeat by its
``synthetic_solve``, which times the solve alone as well). ``--side 21`` gives
7,056 unknowns, under ``field_solve.EXACT_DIAGONAL_MAX``: the exact sds from every column of
M^-1 (the network-day's case). ``--split``: the split stage 2 with its prior scale (as the estimators
run it; ``--no-prior-scale`` without). Run it with PYTHONPATH pointing at two trees, back to back, to
compare them; the first repeat includes any compilation the cache does not already hold.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def _timed_synthetic_solve(benchmark, args):
    """An older tree's ``synthetic_solve``, with the CPU time of its ``solve_field`` call alone (the
    module's function wrapped while it runs; ``synthetic_solve`` imports it at each call)."""
    from pipeline.estimators import field_solve

    plain = field_solve.solve_field

    def timed(*a, **k):
        c0 = time.process_time()
        try:
            return plain(*a, **k)
        finally:
            _timed_synthetic_solve.cpu = time.process_time() - c0

    field_solve.solve_field = timed
    try:
        return benchmark.synthetic_solve(args.side, args.radars, sandwich=not args.no_sandwich)
    finally:
        field_solve.solve_field = plain


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=60, help="cells per side (10 km cells): 60 is 600 km")
    parser.add_argument("--radars", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-sandwich", action="store_true", help="sds from the inverse diagonal, no encounter scores")
    parser.add_argument("--split", action="store_true",
                        help="the split stage 2 (a range and an azimuth constant per radar plus a smooth residual, "
                             "nonparametric.constant_terms), its azimuth constants' mean gauged")
    parser.add_argument("--no-prior-scale", action="store_true",
                        help="with --split: the sandwich's prior part at lambda itself, not the scale the residual "
                             "shows (field_solve._prior_precision_lanczos: EM's fixed point from the factor at lambda)")
    args = parser.parse_args()

    import pipeline
    from pipeline.estimators.field_solve import solve_field
    from pipeline.jobs import benchmark

    t0 = time.perf_counter()
    if hasattr(benchmark, "synthetic_system"):
        sets, scores = benchmark.synthetic_system(args.side, args.radars, sandwich=not args.no_sandwich,
                                                  **({"split": True} if args.split else {}))
        print(f"{2 * args.radars * len(sets):,} unknowns, cells built in {time.perf_counter() - t0:.2f} s (not timed)")
    else:  # an older tree: its synthetic_solve builds the same cells (same seed) before timing the solve
        sets = scores = None
        print("cells built by each repeat's synthetic_solve (not timed)")
    print(f"code: {pipeline.__file__}")
    totals, cpus, solves, first = [], [], [], None
    for i in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        if sets is None:
            _, sol, total = _timed_synthetic_solve(benchmark, args)
            cpu = _timed_synthetic_solve.cpu
        else:
            sol = solve_field(sets, gauge="mean", reference=None, method="fixed", fallback=1e-2, n_probes=48, scores=scores,
                              **({"common_constants": (1,)} if args.split else {}),
                              **({"prior_scale": False} if args.no_prior_scale else {}))
            total, cpu = time.perf_counter() - t0, time.process_time() - c0
        totals.append(total)
        cpus.append(cpu)
        solves.append(sol.solve_s)
        first = sol if first is None else first
        assert np.array_equal(sol.shift, first.shift) and np.array_equal(sol.sd, first.sd), "a repeat differs"
        print(f"repeat {i + 1}: factorise + solve {sol.solve_s:.2f} s, with the sds {total:.2f} s wall, "
              f"{cpu:.2f} s CPU of this process ({sol.sd_method})")
    print(f"best {min(totals):.2f} s, median {statistics.median(totals):.2f} s wall with the sds "
          f"(CPU best {min(cpus):.2f} s); factorise + solve best {min(solves):.2f} s")
    print(f"field checksum: sum|shift| {np.abs(first.shift).sum():.12e}, sum sd {first.sd.sum():.12e}")


if __name__ == "__main__":
    main()
