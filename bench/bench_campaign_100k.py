"""A large campaign end to end: `arena campaign run campaigns/sensitivity_100k.toml` (100 000
trials) in a fresh process, as a user runs it, measured by the kernel: wall time, CPU time and
peak resident memory of the command and of its chunk processes (getrusage of the children),
and the trials per second. Not a test: the figures go to docs/performance.md.

    .venv/bin/python bench/bench_campaign_100k.py [--file campaigns/sensitivity_100k.toml]
                                                  [--chunk N] [--jobs N] [--trials N]

``--trials N`` flies the file with N trials per case instead (a shorter run of the same cases).
Run it under the benchmark lock (flock /tmp/arena-bench.lock ...) on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "campaigns" / "sensitivity_100k.toml"
TARGET_WALL = 300.0  # s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--file", default=str(DEFAULT))
    ap.add_argument("--chunk", type=int)
    ap.add_argument("--jobs", type=int)
    ap.add_argument("--trials", type=int, help="trials per case instead of the file's")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        file = Path(a.file)
        if a.trials is not None:
            text = re.sub(r"(?m)^trials = \d+", f"trials = {a.trials}", file.read_text())
            file = Path(d) / file.name
            file.write_text(text)
        cmd = [sys.executable, "-m", "arena", "campaign", "run", str(file), "--out", f"{d}/out"]
        cmd += ["--chunk", str(a.chunk)] if a.chunk else []
        cmd += ["--jobs", str(a.jobs)] if a.jobs else []
        print(f"{' '.join(cmd[2:])}\ncpus: {os.cpu_count()}, load average {os.getloadavg()}")
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wall = time.perf_counter() - t0
        use = resource.getrusage(resource.RUSAGE_CHILDREN)
        err = p.stderr.decode(errors="replace").replace("\r", "\n").strip().splitlines()
        if p.returncode != 0:
            print("\n".join(err[-5:]))
            return p.returncode
        rows = sum(1 for _ in open(f"{d}/out/trials.csv")) - 1
    print(err[-1])
    print(
        f"\n{rows} trials: wall {wall:.1f} s ({rows / wall:.0f} trials/s), "
        f"CPU {use.ru_utime + use.ru_stime:.0f} s "
        f"({(use.ru_utime + use.ru_stime) / wall:.2f} cores)\n"
        f"peak RSS of the largest process (the command or one chunk process): "
        f"{use.ru_maxrss / 1024:.0f} MB\n"
        f"load average after: {os.getloadavg()}"
    )
    if a.trials is None and a.file == str(DEFAULT):
        print(f"target <= {TARGET_WALL:g} s: {'ok' if wall <= TARGET_WALL else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
