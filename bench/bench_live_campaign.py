"""Live vs sim: fly one campaign file on both backends and print the agreement of the per-case
means (arena.campaign.live.TOLERANCE) and the wall time of each. Not a test.

    .venv/bin/python bench/bench_live_campaign.py [campaigns/live_smoke.toml] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from arena.campaign import live

ROOT = Path(__file__).resolve().parent.parent
ARENA = [sys.executable, "-c", "import sys; from arena.cli import main; sys.exit(main())"]


def run(file: str, out: Path, *extra: str) -> tuple[dict, float]:
    t0 = time.perf_counter()
    subprocess.run(
        [*ARENA, "campaign", "run", file, "--out", str(out), "--quiet", *extra],
        cwd=ROOT, check=True,
    )  # fmt: skip
    return json.loads((out / "summary.json").read_text()), time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("file", nargs="?", default="campaigns/live_smoke.toml")
    ap.add_argument("--repeat", type=int, default=1, help="live runs (one sim run)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sim, t_sim = run(a.file, Path(tmp) / "sim")
        print(f"sim: {t_sim:.1f} s wall")
        worst: dict[tuple, float] = {}
        for k in range(a.repeat):
            lv, t_live = run(a.file, Path(tmp) / f"live{k}", "--backend", "zenoh")
            rows = live.agreement(sim, lv)
            info = lv["live"]
            late = [v["late_steps"] for v in info["vehicles"].values()]
            lat = [v["truth_latency_ms"][1] for v in info["vehicles"].values()]
            print(
                f"\nlive run {k}: {t_live:.1f} s wall, late steps per trial <= {max(late)}, "
                f"truth latency p99 <= {max(lat):.1f} ms, retried {info['retried'] or 'none'}, "
                f"still disturbed {info['still_disturbed'] or 'none'}"
            )
            print(live.agreement_table(rows), end="")
            for r in rows:
                if r["diff"] is not None:
                    key = (r["case"], r["column"])
                    worst[key] = max(worst.get(key, 0.0), r["diff"])
        if a.repeat > 1:
            print("\nworst |live - sim| over the runs:")
            for (case, col), d in sorted(worst.items()):
                print(f"  {case:>8} {col:<22} {d:.4g}  (tolerance {live.TOLERANCE[col]:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
