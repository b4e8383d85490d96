"""How Fig. 5 depends on the two values the paper does not give: the hub height and lambda.

    .venv/bin/python bench/fig5_sensitivity.py [--trials 200] [--seed 2012]

campaigns/paper_fig5.toml is flown with many trials per case (so the means are the model's, not
one draw of ten) while one value at a time is varied: the hub height h (the lever of the rotor
drag, vehicle.hummingbird.HUB_HEIGHT, an estimate) and the rate-estimator filter lambda of (18).
Each row prints the per-case means beside the paper's Sec. V-C figures and the worst relative
deviation, so README can show how much of the agreement rests on each value.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import msgspec
import numpy as np

from arena.campaign import metrics, runner, spec
from arena.campaign.compare import PAPER_FLOOR, PAPER_SPEED_AFTER_HOVER

ROOT = Path(__file__).resolve().parents[1]
FILE = ROOT / "campaigns" / "paper_fig5.toml"
HUB_HEIGHTS = (0.0, 0.03, 0.05, 0.07)  # m
LAMBDAS = (0.8, 0.9, 0.95)


def means(c: spec.Campaign) -> dict[str, float]:
    """Per-case means of the Sec. V-C quantities, keyed like the paper's figures."""
    rows = metrics.trial_rows(runner.run(c))
    out: dict[str, float] = {}
    for v0 in PAPER_SPEED_AFTER_HOVER:
        out[f"{v0:g} m/s"] = float(
            np.nanmean([r["speed_after_hover"] for r in rows if r["initial_speed"] == v0])
        )
    for v0 in PAPER_FLOOR:
        sel = [r for r in rows if r["initial_speed"] == v0]
        out[f"{v0:g} impact"] = float(np.nanmean([r["impact_speed"] for r in sel]))
        out[f"{v0:g} KE"] = float(np.nanmean([r["ke_reduction"] for r in sel]))
        out[f"{v0:g} floor<2s"] = sum(r["outcome"] == "floor_in_hover" for r in sel) / len(sel)
    return out


def paper() -> dict[str, float]:
    """The paper's figures in the same keys (floor<2 s: 'the vehicle will hit the floor')."""
    p = {f"{v0:g} m/s": v for v0, v in PAPER_SPEED_AFTER_HOVER.items()}
    for v0, f in PAPER_FLOOR.items():
        p[f"{v0:g} impact"] = f["impact_speed"]
        p[f"{v0:g} KE"] = f["ke_reduction"]
        p[f"{v0:g} floor<2s"] = math.nan
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="trials per case (paper: 10)")
    ap.add_argument("--seed", type=int, default=2012)
    a = ap.parse_args()
    base = msgspec.structs.replace(spec.load(FILE), trials=a.trials, seed=a.seed, ideal_too=False)
    ref = paper()
    keys = list(ref)
    print(f"{FILE.name}, {a.trials} trials per case, seed {a.seed}")
    print(f"{'variant':<22}" + "".join(f"{k:>12}" for k in keys) + f"{'worst':>8}")
    print(f"{'paper':<22}" + "".join(f"{ref[k]:>12.2f}" for k in keys))
    variants = [(f"h = {h:.2f} m", {"hub_height": h}, {}) for h in HUB_HEIGHTS]
    variants += [(f"lambda = {lam}", {}, {"lambda_": lam}) for lam in LAMBDAS]
    for label, veh, fw in variants:
        c = msgspec.structs.replace(
            base,
            vehicle=msgspec.structs.replace(base.vehicle, **veh),
            firmware=msgspec.structs.replace(base.firmware, **fw),
        )
        m = means(c)
        dev = [abs(m[k] / ref[k] - 1.0) for k in keys if not math.isnan(ref[k])]
        print(
            f"{label:<22}" + "".join(f"{m[k]:>12.2f}" for k in keys) + f"{max(dev):>7.0%}",
            flush=True,
        )


if __name__ == "__main__":
    main()
