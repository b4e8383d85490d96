"""Wall time of the command-line tools against a flying fleet: `arena status`, `arena inject`.

Starts `python -m arena up --vehicles N --no-dashboard` (secure, a private state directory) on a
free loopback port, waits until every vehicle flies, then runs each tool ``--runs`` times as a
user would (a new process each time) and prints the median and the worst. `arena --help` gives
the share of Python start-up and imports. Not a test: docs/performance.md keeps the figures.

    .venv/bin/python bench/bench_tools.py [--vehicles 4] [--runs 10]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from channels import credentials  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--runs", type=int, default=10)
    a = ap.parse_args(argv)
    state = Path(tempfile.mkdtemp(prefix="bench-tools-"))
    env = {**os.environ, credentials.STATE_ENV: str(state)}
    port = free_port()
    ep = ["--connect", f"tcp/127.0.0.1:{port}"]
    arena = [sys.executable, "-m", "arena"]
    up = subprocess.Popen(
        [*arena, "up", "--vehicles", str(a.vehicles), "--no-dashboard", "--router-port", str(port)],
        cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    flying = threading.Event()
    lines: list[str] = []

    def read() -> None:
        for line in up.stderr:
            lines.append(line)
            if re.search(r"all \d+ vehicles in offboard flight", line):
                flying.set()

    threading.Thread(target=read, daemon=True).start()
    tools = {
        "arena --help (start-up, imports)": [*arena, "--help"],
        "arena status": [*arena, "status", *ep],
        "arena inject occlusion v01 --for 0.2": [
            *arena, "inject", "occlusion", "v01", "--for", "0.2", *ep,
        ],
        "arena inject list": [*arena, "inject", "list", *ep],
        "arena inject clear": [*arena, "inject", "clear", *ep],
    }  # fmt: skip
    try:
        if not flying.wait(300):
            raise RuntimeError("the fleet did not fly:\n" + "".join(lines[-20:]))
        time.sleep(2.0)  # the fleet settled
        print(f"{a.vehicles} vehicles flying; {a.runs} runs of each tool, wall time:")
        for name, cmd in tools.items():
            times = []
            for _ in range(a.runs):
                t0 = time.monotonic()
                subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True)
                times.append(time.monotonic() - t0)
                time.sleep(0.3)
            print(f"  {name:<40} median {statistics.median(times):.2f} s, max {max(times):.2f} s")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
