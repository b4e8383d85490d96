"""What a newcomer meets at start-up: `arena up` from a cold kernel cache (a fresh clone) and warm.

For each run, `python -m arena up --vehicles N` on free loopback ports; the clock starts when the
process is spawned and stops when the launcher reports every vehicle in offboard flight. Also
timed: the dashboard's URL printed, and its HTTP port answering. "cold" points NUMBA_CACHE_DIR at
an empty directory, so every kernel is compiled, as after a clone or an edit of the model; "warm"
reuses that directory. Not a test: it prints its numbers (docs/performance.md keeps them).

    .venv/bin/python bench/bench_startup.py [--vehicles 6] [--runs 2]
"""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LIMIT = 300.0  # s: give up on a run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def answers(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def one_run(vehicles: int, cache: str) -> dict[str, float]:
    zport, dport = free_port(), free_port()
    env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONUNBUFFERED": "1"}
    argv = [sys.executable, "-m", "arena", "up", "--vehicles", str(vehicles)]
    argv += ["--router-port", str(zport), "--dashboard-port", str(dport)]
    t0 = time.monotonic()
    p = subprocess.Popen(
        argv, cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True
    )
    got: dict[str, float] = {}
    lines: list[str] = []

    def read() -> None:
        for line in p.stderr:
            lines.append(line)
            now = time.monotonic() - t0
            if "arena up: dashboard on" in line:
                got.setdefault("url", now)
            if re.search(r"all \d+ vehicles in offboard flight", line):
                got.setdefault("offboard", now)
            m = re.search(r"(compiled|loaded) in ([\d.]+) s", line)
            if m:
                got["kernels"] = got.get("kernels", 0.0) + float(m.group(2))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        while "offboard" not in got and time.monotonic() - t0 < LIMIT:
            if "http" not in got and answers(dport):
                got["http"] = time.monotonic() - t0
            if p.poll() is not None:
                raise RuntimeError("arena up exited:\n" + "".join(lines[-20:]))
            time.sleep(0.05)
        if "offboard" not in got:
            raise RuntimeError(f"not all in offboard flight after {LIMIT:g} s")
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
    return got


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--runs", type=int, default=2, help="warm runs after the cold one")
    a = ap.parse_args()
    print(
        f"arena up --vehicles {a.vehicles}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}"
    )
    print(f"{'run':<6} {'kernels s':>10} {'URL s':>8} {'HTTP s':>8} {'all offboard s':>15}")
    with tempfile.TemporaryDirectory(prefix="arena-bench-numba-") as cache:
        for k in range(1 + a.runs):
            r = one_run(a.vehicles, cache)
            name = "cold" if k == 0 else "warm"
            print(
                f"{name:<6} {r.get('kernels', math.nan):>10.1f} {r.get('url', math.nan):>8.1f}"
                f" {r.get('http', math.nan):>8.1f} {r['offboard']:>15.1f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
