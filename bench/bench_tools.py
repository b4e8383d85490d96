"""Wall time of the command-line tools against a flying fleet: `arena status`, `arena inject`.

Starts `python -m arena up --vehicles N --no-dashboard` (secure, a private state directory) on a
free loopback port, waits until every vehicle flies, then runs each tool ``--runs`` times as a
user would (a new process each time) and prints the median and the worst. `arena --help` gives
the share of Python start-up and imports. Not a test: docs/performance.md keeps the figures.

    .venv/bin/python bench/bench_tools.py [--vehicles 4] [--runs 10]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.live_helpers import ARENA, ArenaUp  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--runs", type=int, default=10)
    a = ap.parse_args(argv)
    up = ArenaUp(a.vehicles, "--no-dashboard", state=Path(tempfile.mkdtemp(prefix="bench-tools-")))
    tools = {
        "arena --help (start-up, imports)": [*ARENA, "--help"],
        "arena status": up.tool("status"),
        "arena inject occlusion v01 --for 0.2": up.tool(
            "inject", "occlusion", "v01", "--for", "0.2"
        ),
        "arena inject list": up.tool("inject", "list"),
        "arena inject clear": up.tool("inject", "clear"),
    }
    try:
        up.wait_flying()
        time.sleep(2.0)  # the fleet settled
        print(f"{a.vehicles} vehicles flying; {a.runs} runs of each tool, wall time:")
        for name, cmd in tools.items():
            times = []
            for _ in range(a.runs):
                t0 = time.monotonic()
                subprocess.run(cmd, cwd=ROOT, env=up.env, check=True, capture_output=True)
                times.append(time.monotonic() - t0)
                time.sleep(0.3)
            print(f"  {name:<40} median {statistics.median(times):.2f} s, max {max(times):.2f} s")
    finally:
        up.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
