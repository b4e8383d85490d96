"""How closely a live run agrees with the simulator on the same campaign file.

An absolute tolerance per column of the per-case means. The differences come from

* the 60 Hz command phase: the emergency starts on the first command with the flag down, a
  uniform 0-16.7 ms after the mocap timeout (the simulator's phase is the same every trial);
* mocap timing: the mocap service applies a fault at its next frame (<= 5 ms after the event,
  hence t_onset) and stamps each pose with the time its truth was valid; the ground loop runs
  every 2 ms;
* OS scheduling: on a loaded 2-core host the 800 Hz vehicle loop runs late (counted in
  late_steps) and catches up in bursts; commands and updates then arrive bunched;
* the trial's start: live, the vehicle comes off a 2 s run-up; the simulator starts in settled
  steady flight (arena.sim.prepare), which the run-up reaches.

The firmware's own timers (hover 2 s, crash landing from the last height) run on the vehicle's
clock and agree to a few steps. The worst differences measured are in docs/campaigns.md
(campaigns/live_smoke.toml, bench/bench_live_campaign.py).
"""

from __future__ import annotations

from arena.campaign.live.ground import MOCAP_TIMEOUT, SIM_MOCAP_TIMEOUT

TOLERANCE: dict[str, float] = {
    "speed_after_hover": 0.08,  # m/s
    "impact_speed": 0.05,  # m/s
    "onset_speed": 0.08,  # m/s: the run-up's residual
    "time_to_floor": 0.05,  # s
    "time_offboard": 0.03,  # s: detection delay
    "time_emergency_hover": 0.01,  # s
    "time_crash_landing": 0.02,  # s
    "max_drift": 0.15,  # m: hover drift runs up to 2x the simulator's on a loaded host
    # m: the emergency hover holds no height (30): climb is the open-loop integral of vz over
    # 2 s, so the 1-2 cm/s vertical velocity the live ground station's tracking can leave at
    # onset (the simulator starts from exact steady flight, vz = 0) moves it by 2-4 cm
    "climb_in_hover": 0.05,
    "t_onset": 0.10,  # s
}

LANDING_BOUNDARY = frozenset({"landed", "floor_in_landing"})
"""Two outcomes split by one time: floor contact before or after 0.1 s ahead of the crash
landing's planned end (arena.campaign.metrics). A trial whose contact lies a few ms from it falls
on either side by the timing noise above, so one trial per case may cross it (time_to_floor
still has to agree within its tolerance)."""


def outcomes_agree(sim: dict[str, int], live: dict[str, int]) -> bool:
    """The same outcome counts, but for at most one trial across the landing boundary."""
    if sim == live:
        return True
    names = set(sim) | set(live)
    others = [n for n in names if n not in LANDING_BOUNDARY]
    if any(sim.get(n, 0) != live.get(n, 0) for n in others):
        return False
    swapped = abs(sim.get("landed", 0) - live.get("landed", 0))
    total = sum(sim.get(n, 0) for n in LANDING_BOUNDARY)
    return swapped <= 1 and total == sum(live.get(n, 0) for n in LANDING_BOUNDARY)


def agreement(sim_summary: dict, live_summary: dict, tolerance: dict | None = None) -> list[dict]:
    """Per case and column: sim mean, live mean, |difference|, tolerance, within it.

    The difference of time_offboard and time_to_floor is taken after the expected offset
    ``mocap_timeout_s - SIM_MOCAP_TIMEOUT`` (the live ground station detects the outage later).

    Outcomes are compared as counts (``column`` "outcomes"): the same, but for one trial per case
    across the landing boundary (:func:`outcomes_agree`)."""
    tol = TOLERANCE if tolerance is None else tolerance
    lag = live_summary.get("live", {}).get("mocap_timeout_s", MOCAP_TIMEOUT) - SIM_MOCAP_TIMEOUT
    expected = {"time_offboard": lag, "time_to_floor": lag}  # the later detection, by design
    out = []
    for cs, cl in zip(sim_summary["cases"], live_summary["cases"], strict=True):
        out.append(
            dict(
                case=cs["name"], column="outcomes", sim=cs["outcomes"], live=cl["outcomes"],
                diff=None, tol=0, ok=outcomes_agree(cs["outcomes"], cl["outcomes"]),
            )
        )  # fmt: skip
        for col, t in tol.items():
            a, b = cs["mean"].get(col), cl["mean"].get(col)
            if a is None and b is None:
                continue
            if a is None or b is None:
                out.append(dict(case=cs["name"], column=col, sim=a, live=b, diff=None, tol=t,
                                ok=False))  # fmt: skip
                continue
            d = abs(float(b) - float(a) - expected.get(col, 0.0))
            out.append(dict(case=cs["name"], column=col, sim=a, live=b, diff=d, tol=t, ok=d <= t))
    return out


def agreement_table(rows: list[dict]) -> str:
    lines = [
        "| case | column | sim | live | abs diff | tolerance | ok |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if r["column"] == "outcomes":
            f = lambda o: ", ".join(f"{k} {v}" for k, v in o.items() if v) or "-"  # noqa: E731
            lines.append(f"| {r['case']} | outcomes | {f(r['sim'])} | {f(r['live'])} | "
                         f"| same ±1 landing | {'yes' if r['ok'] else 'NO'} |")  # fmt: skip
            continue
        g = lambda x: "-" if x is None else f"{x:.4g}"  # noqa: E731
        lines.append(
            f"| {r['case']} | {r['column']} | {g(r['sim'])} | {g(r['live'])} | {g(r['diff'])} | "
            f"{r['tol']:g} | {'yes' if r['ok'] else 'NO'} |"
        )
    return "\n".join(lines) + "\n"
