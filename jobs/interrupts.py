"""Ctrl-C at random moments across ingest (with its stages) and estimate: one line, the previous
state intact, the next run completes (README, "Interrupts").

    python jobs/interrupts.py [--trials 20] [--seed 1] [--workdir DIR]

Each trial copies a warehouse that holds two of the three files of the `tiny` simulation, starts
`radar-bias ingest` (the third file, then the stages) or `radar-bias estimate` in its own process
group, sends SIGINT to the group (what a terminal's Ctrl-C does) at a moment drawn uniformly over
the command's measured run time, then checks: exit 130 and one line on stderr; the visible state is
the one before, or (ingest) includes the new file whole; no `_tmp/`; the same command run again
exits 0 and gives the state of an uninterrupted run. Prints one row per trial and a summary.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, env=ENV, **kw)


def state(wh: Path) -> dict:
    """What a reader sees: files, plots, stage rows, versions (and that they agree)."""
    sys.path.insert(0, str(ROOT))
    from pipeline.warehouse import Warehouse

    w = Warehouse.open(wh)
    row = w.query(
        "SELECT (SELECT count(*) FROM manifest) AS files, (SELECT count(*) FROM plots) AS plots, "
        "(SELECT coalesce(sum(n_accepted), 0) FROM manifest) AS committed, (SELECT count(*) FROM tracks) AS tracks, "
        "(SELECT count(*) FROM encounter_plots) AS encounter_plots, (SELECT count(*) FROM versions) AS versions"
    ).row(0, named=True)
    row["generation"] = w.stage_generation()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="interrupts-"))
    sim = work / "sim"
    if not sim.exists():
        assert cli("simulate", "tiny", str(sim), "--seed", "3").returncode == 0
    logs = sorted((sim / "logs").glob("*.csv.gz"))
    sites = str(sim / "sites.toml")
    base = work / "base"
    if not base.exists():
        assert cli("ingest", *map(str, logs[:2]), "--radars", sites, "--warehouse", str(base)).returncode == 0
    commands = {
        "ingest": lambda wh: ["ingest", str(sim / "logs"), "--radars", sites, "--warehouse", str(wh)],
        "estimate": lambda wh: ["estimate", "--algorithm", "parametric", "--variant", "linearized", "--warehouse", str(wh)],
    }
    reference, duration = {}, {}
    for name, make in commands.items():  # uninterrupted runs: the state to reach and the time a run takes
        wh = work / f"ref-{name}"
        if (wh / "duration.txt").exists():  # from an earlier run of this script in the same workdir
            duration[name] = float((wh / "duration.txt").read_text())
            reference[name] = state(wh)
            continue
        shutil.rmtree(wh, ignore_errors=True)
        shutil.copytree(base, wh)
        t0 = time.perf_counter()
        done = cli(*make(wh))
        duration[name] = time.perf_counter() - t0
        assert done.returncode == 0, done.stderr
        reference[name] = state(wh)
        (wh / "duration.txt").write_text(str(duration[name]))
    before = state(base)
    rng = random.Random(args.seed)
    print(f"machine shared; uninterrupted: ingest {duration['ingest']:.1f} s, estimate {duration['estimate']:.1f} s")
    print("| trial | command | SIGINT at s | exit | stderr lines | line | state after | _tmp left | re-run | final = uninterrupted |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    ok = 0
    for trial in range(1, args.trials + 1):
        name = rng.choice(sorted(commands))
        at = rng.uniform(0.0, 0.8 * duration[name])  # runs vary with the load: the duration follows the last whole runs
        wh = work / f"trial-{trial}"
        shutil.rmtree(wh, ignore_errors=True)
        shutil.copytree(base, wh, ignore=shutil.ignore_patterns("_tmp"))
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *commands[name](wh)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True)
        time.sleep(at)
        ended_before = proc.poll() is not None
        finished_first = ended_before and proc.returncode == 0  # exit 0 after a signal would be a signal ignored
        if not ended_before:
            os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=600)
        lines = err.strip().splitlines()
        tmp_left = (wh / "_tmp").exists() and any((wh / "_tmp").iterdir())  # before this script's own reads
        after = state(wh)
        if name == "estimate":  # nothing, or (finished before the signal) one whole version
            intact = after == before or (proc.returncode == 0 and after == reference[name])
        else:  # each file all or nothing; stages of one generation (the old, or the new after its files)
            intact = after["plots"] == after["committed"] and after["files"] in (before["files"], reference[name]["files"]) \
                and (after["generation"] == before["generation"] or after["tracks"] == reference[name]["tracks"])
        t0 = time.perf_counter()
        rerun = cli(*commands[name](wh))
        if name == "estimate" or ended_before:  # a whole run: how long one takes now (the load varies)
            duration[name] = 0.5 * duration[name] + 0.5 * (time.perf_counter() - t0)
        final = state(wh)
        expect = dict(reference[name], versions=after["versions"] + 1) if name == "estimate" else reference[name]
        same = {k: v for k, v in final.items() if k != "generation"} == {k: v for k, v in expect.items() if k != "generation"}
        good = (finished_first or (proc.returncode == 130 and len(lines) == 1)) and intact and not tmp_left \
            and rerun.returncode == 0 and same
        ok += good
        print(f"| {trial} | {name} | {at:.1f}{' (had ended)' if ended_before else ''} | {proc.returncode} | {len(lines)} | {lines[0] if lines else ''} | "
              f"{'intact' if intact else 'NOT INTACT ' + str(after)} | {'yes' if tmp_left else 'no'} | "
              f"{rerun.returncode} | {'yes' if same else 'NO ' + str(final)} |", flush=True)
        shutil.rmtree(wh, ignore_errors=True)
    print(f"\n{ok} of {args.trials} trials as required (one line and exit 130, or finished before the signal; "
          f"state intact; no _tmp; the re-run completes to the uninterrupted state)")


if __name__ == "__main__":
    main()
