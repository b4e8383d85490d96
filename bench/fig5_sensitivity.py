"""How Fig. 5 depends on values the paper does not give: hub height, lambda, a thrust offset.

    .venv/bin/python bench/fig5_sensitivity.py [--trials 200] [--seed 2012] [--seeds 30]

campaigns/paper_fig5.toml is flown with many trials per case (so the means are the model's, not
one draw of ten) while one value at a time is varied: the hub height h (the lever of the rotor
drag, vehicle.hummingbird.HUB_HEIGHT, an estimate), the rate-estimator filter lambda of (18), and
a persistent collective thrust offset (thrust_factor_offset on all four rotors: one vehicle whose
rotors give more than its firmware believes, the only source of the paper's "slight climb when
entering from hover" this model has).
Each row prints the per-case means beside the paper's Sec. V-C figures and the worst relative
deviation, so docs/campaigns.md can show how much of the agreement rests on each value.

``--seeds S`` then flies the campaign as it is (ten trials per case) under S other seeds and prints,
per figure, the spread of a ten-trial mean and how often it lands within +-30 % of the paper's: the
paper's own figures are ten-run means, so this is the scatter any comparison with them carries.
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
OFFSETS = (0.0025, 0.005, 0.01)  # collective gamma - 1, the same for every trial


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
    climbs = [r["climb_in_hover"] for r in rows if r["initial_speed"] == 0.0]
    out["0 climb m"] = float(np.mean(climbs))  # the paper: "slightly upwards", no figure
    out["0 climbs"] = float(np.mean([x > 0 for x in climbs]))  # the paper: "consistently"
    return out


def paper() -> dict[str, float]:
    """The paper's figures in the same keys (floor<2 s: 'the vehicle will hit the floor')."""
    p = {f"{v0:g} m/s": v for v0, v in PAPER_SPEED_AFTER_HOVER.items()}
    for v0, f in PAPER_FLOOR.items():
        p[f"{v0:g} impact"] = f["impact_speed"]
        p[f"{v0:g} KE"] = f["ke_reduction"]
        p[f"{v0:g} floor<2s"] = math.nan
    p["0 climb m"] = p["0 climbs"] = math.nan
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200, help="trials per case (paper: 10)")
    ap.add_argument("--seed", type=int, default=2012)
    ap.add_argument("--seeds", type=int, default=0, help="then fly 10-trial campaigns, seeds 1..S")
    a = ap.parse_args()
    base = msgspec.structs.replace(spec.load(FILE), trials=a.trials, seed=a.seed, ideal_too=False)
    ref = paper()
    keys = list(ref)
    print(f"{FILE.name}, {a.trials} trials per case, seed {a.seed}")
    print(f"{'variant':<22}" + "".join(f"{k:>12}" for k in keys) + f"{'worst':>8}")
    print(f"{'paper':<22}" + "".join(f"{ref[k]:>12.2f}" for k in keys))
    variants = [(f"h = {h:.2f} m", {"hub_height": h}, {}) for h in HUB_HEIGHTS]
    variants += [(f"lambda = {lam}", {}, {"lambda_": lam}) for lam in LAMBDAS]
    variants += [(f"offset = {d:+.2%}", {"thrust_factor_offset": (d,) * 4}, {}) for d in OFFSETS]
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
    if a.seeds:
        seed_scatter(msgspec.structs.replace(base, trials=spec.load(FILE).trials), a.seeds)


def seed_scatter(c: spec.Campaign, n_seeds: int) -> None:
    """Per figure: 5 / 50 / 95 % of the ten-trial mean over seeds 1..n_seeds, and the share of
    seeds within +-30 % of the paper's figure (all of them at once: the 'all' row)."""
    ref = paper()
    keys = [k for k in ref if not math.isnan(ref[k])]
    runs = [means(msgspec.structs.replace(c, seed=s)) for s in range(1, n_seeds + 1)]
    print(f"\n{c.trials} trials per case, seeds 1..{n_seeds}: the ten-trial mean's scatter")
    print(f"{'figure':<12}{'paper':>8}{'5 %':>8}{'50 %':>8}{'95 %':>8}{'in +-30 %':>11}")
    ok_all = np.ones(n_seeds, dtype=bool)
    for k in keys:
        x = np.array([m[k] for m in runs])
        ok = np.abs(x / ref[k] - 1.0) <= 0.3
        ok_all &= ok
        q = np.nanpercentile(x, [5, 50, 95])
        print(f"{k:<12}{ref[k]:>8.2f}" + "".join(f"{v:>8.2f}" for v in q) + f"{ok.mean():>11.0%}")
    climbs = np.array([m["0 climbs"] for m in runs])
    print(f"{'all':<12}{'':>32}{ok_all.mean():>11.0%}")
    print(
        f"hover trials that climb: {np.mean(climbs):.0%}; seeds with >= 8 of 10: "
        f"{np.mean(climbs >= 0.8):.0%}"
    )


if __name__ == "__main__":
    main()
