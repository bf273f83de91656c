"""The simulator's peak memory and time for a scenario (issue 19: a network-day within 2 GB).

    python jobs/simulator_memory.py OUT_DIR [--scenario network] [--scale 1] [--seed 1]

Simulates the scenario (its flights times ``--scale``), writes it as a user receives it
(``write_simulation``: logs, truth tables, trajectories) into OUT_DIR, and prints the plots,
the one-second samples flown, the times and the process's peak RSS (``getrusage``) after
simulating and after writing. Run it alone in a fresh process: the peak is of the whole process.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time

from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import scenario_by_name, simulate


def peak_gib() -> float:
    """This process's peak resident set size so far, GiB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="folder for the simulation's files")
    parser.add_argument("--scenario", default="network")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply the scenario's flights")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    base = scenario_by_name(args.scenario)
    scenario = dataclasses.replace(base, n_flights=max(2, int(round(base.n_flights * args.scale))))
    t0, c0 = time.perf_counter(), time.process_time()
    sim = simulate(scenario, seed=args.seed)
    t1, c1 = time.perf_counter(), time.process_time()
    print(f"simulated {sim.plots.height:,} plots from {sim.traffic.n_samples:,} samples in {t1 - t0:.1f} s "
          f"({c1 - c0:.1f} s CPU); peak RSS {peak_gib():.2f} GiB", flush=True)
    write_simulation(sim, args.out)
    print(f"written in {time.perf_counter() - t1:.1f} s; peak RSS {peak_gib():.2f} GiB")


if __name__ == "__main__":
    main()
