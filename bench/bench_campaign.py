"""Time `arena campaign run campaigns/paper_fig5.toml` end to end, and the simulation separately.

    .venv/bin/python bench/bench_campaign.py [--file campaigns/paper_fig5.toml] [--repeat 5]
                                             [--no-cold]

Every measurement runs in a fresh process, as a user would run the command:
  * end to end: the `arena campaign run FILE --out TMP --quiet` wall time (interpreter start,
    imports, numba cache load, simulation, metrics, files, figure);
  * stages: the same steps timed one by one inside a process, the figure drawn in it too (the
    command draws it in a process of its own, started with the command, so that matplotlib's
    import and the figure's layout overlap the simulation: end to end is less than the sum);
  * warm = numba's on-disk cache is filled (the normal case), cold = an empty cache
    (NUMBA_CACHE_DIR pointed at a fresh directory, so the shared cache is not touched): the
    kernel is compiled in that run.
Targets: end to end <= 1.5 s, simulation < 2 s, with the cache warm.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "campaigns" / "paper_fig5.toml"
TARGET_TOTAL, TARGET_SIM = 1.5, 2.0


def stages(file: str, out: str) -> dict:
    """Time each step of the command in this process (called in a child process)."""
    t = {}
    t0 = time.perf_counter()
    from arena.campaign import compare, fig5, metrics, runner, spec

    t["import"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    c = spec.load(file)
    t["load"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    b, trials = runner.build(c, c.ideal_too)
    t["build"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    rec = runner.simulate(b, c.duration)
    t["simulate"] = time.perf_counter() - t1
    r = runner.Result(c, trials, b, rec, runner.REC_EVERY, t["simulate"])
    t1 = time.perf_counter()
    rows = metrics.trial_rows(r)
    summary = metrics.summarize(r, rows, file)
    t["metrics"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    Path(out).mkdir(parents=True, exist_ok=True)
    metrics.write_trials_csv(Path(out) / "trials.csv", rows)
    metrics.write_summary_json(Path(out) / "summary.json", summary)
    (Path(out) / "comparison.md").write_text(compare.markdown(summary))
    t["write"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    fig5.write(Path(out) / "fig5.png", r, rows)
    t["figure"] = time.perf_counter() - t1
    t["total"] = time.perf_counter() - t0
    steps = int(b.sim["k"].sum())
    t["vehicles"] = len(trials)
    t["vehicle_steps"] = steps
    t["vehicle_steps_per_s"] = steps / t["simulate"]
    return t


def _env(cold_dir: str | None) -> dict:
    env = dict(os.environ)
    if cold_dir is not None:
        env["NUMBA_CACHE_DIR"] = cold_dir
    return env


def end_to_end(file: str, cold_dir: str | None = None) -> float:
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "arena.cli", "campaign", "run", file, "--out", out, "--quiet"],
            check=True,
            cwd=ROOT,
            env=_env(cold_dir),
        )
        return time.perf_counter() - t0


def stages_in_child(file: str, cold_dir: str | None = None) -> dict:
    with tempfile.TemporaryDirectory() as out:
        p = subprocess.run(
            [sys.executable, __file__, "--stages", "--file", file, "--out", out],
            check=True,
            cwd=ROOT,
            env=_env(cold_dir),
            capture_output=True,
            text=True,
        )
        return json.loads(p.stdout)


STAGES = ("import", "load", "build", "simulate", "metrics", "write", "figure", "total")


def _row(label: str, t: dict) -> str:
    return f"{label:<6}" + "".join(f"{t[k]:>9.2f}" for k in STAGES)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(DEFAULT))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-cold", action="store_true")
    ap.add_argument("--stages", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.stages:
        print(json.dumps(stages(a.file, a.out)))
        return

    print(
        f"campaign: {os.path.relpath(a.file, ROOT)}   cpus: {os.cpu_count()}   "
        f"load average: {os.getloadavg()[0]:.1f}"
    )
    stages_in_child(a.file)  # fill the cache if it is not
    walls = [end_to_end(a.file) for _ in range(a.repeat)]
    warm = [stages_in_child(a.file) for _ in range(a.repeat)]
    best = min(warm, key=lambda t: t["total"])
    cold = cold_wall = None
    if not a.no_cold:
        with tempfile.TemporaryDirectory() as d:
            cold_wall = end_to_end(a.file, d)
        with tempfile.TemporaryDirectory() as d:
            cold = stages_in_child(a.file, d)

    print(f"\n{best['vehicles']} vehicles, {best['vehicle_steps']:,} vehicle-steps of 1.25 ms")
    print("\nstages (s), fresh process each; best of", a.repeat)
    print(f"{'':<6}" + "".join(f"{k:>9}" for k in STAGES))
    print(_row("warm", best))
    if cold is not None:
        print(_row("cold", cold))
    sim = [t["simulate"] for t in warm]
    print(
        f"\nsimulation, warm: median {statistics.median(sim):.3f} s, best {min(sim):.3f} s "
        f"({best['vehicle_steps_per_s']:.3g} vehicle-steps/s)"
        f"   target < {TARGET_SIM:g} s: {'ok' if min(sim) < TARGET_SIM else 'MISSED'}"
    )
    print(
        f"end to end `arena campaign run`, warm: median {statistics.median(walls):.2f} s, "
        f"best {min(walls):.2f} s   target <= {TARGET_TOTAL:g} s: "
        f"{'ok' if statistics.median(walls) <= TARGET_TOTAL else 'MISSED'} (median)"
        f"   load average now {os.getloadavg()[0]:.1f}"
    )
    if cold_wall is not None:
        print(
            f"end to end, cold numba cache: {cold_wall:.2f} s "
            f"(simulation {cold['simulate']:.2f} s of it in the stage run)"
        )


if __name__ == "__main__":
    main()
