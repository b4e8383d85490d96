"""Paper / ours / ideal / analytic, side by side: DIR/comparison.md from summary.json's content.

The paper's figures (Section V-C, mean over ten runs, mocap outage at x = 0, never cleared):
speed after 2 s of emergency hover 0.3 / 0.6 / 1.1 / 2.0 m/s from 0 / 1 / 2 / 4 m/s; from 8 m/s the
vehicle hits the floor before the 2 s are up, at 3.5 m/s on average: 80 % less kinetic energy.
"""

from __future__ import annotations

import math
from typing import Any

from arena.campaign.spec import Campaign, Case

PAPER_SPEED_AFTER_HOVER = {0.0: 0.3, 1.0: 0.6, 2.0: 1.1, 4.0: 2.0}  # m/s, Sec. V-C
PAPER_FLOOR = {8.0: {"impact_speed": 3.5, "ke_reduction": 0.8}}  # Sec. V-C
PAPER_SOURCE = "Mueller & D'Andrea 2012, Sec. V-C (mean of ten runs)"


def paper_figures(c: Campaign, case: Case) -> dict[str, Any] | None:
    """The paper's result for this case, if the case is one of Sec. V-A's experiments."""
    f = case.fault
    if (
        f is None
        or f.kind != "mocap_outage"
        or f.trigger != "x_crosses"
        or f.at != 0.0
        or f.duration is not None
        or f.corrupt_theta_deg != 0.0
        or f.corrupt_speed != 0.0
        or case.initial_climb != 0.0
        or case.height is not None
        or case.vehicle
        or case.firmware
    ):
        return None
    v = float(case.initial_speed)
    if v in PAPER_SPEED_AFTER_HOVER:
        return {"speed_after_hover": PAPER_SPEED_AFTER_HOVER[v], "source": PAPER_SOURCE}
    if v in PAPER_FLOOR:
        return {**PAPER_FLOOR[v], "outcome": "floor_in_hover", "source": PAPER_SOURCE}
    return None


def _num(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.{digits}f}"


def _mean_std(stats: dict[str, Any] | None, col: str, digits: int = 2, scale: float = 1.0) -> str:
    if not stats:
        return "—"
    m, s, n = stats["mean"][col], stats["std"][col], stats["n"][col]
    if m is None or (isinstance(m, float) and math.isnan(m)) or n == 0:
        return "—"
    text = f"{m * scale:.{digits}f}"
    if s is not None and not (isinstance(s, float) and math.isnan(s)):
        text += f" ± {s * scale:.{digits}f}"
    if n != stats["count"]:
        text += f" (n={n})"
    return text


def _outcomes(stats: dict[str, Any] | None) -> str:
    if not stats:
        return "—"
    return ", ".join(f"{k} {v}" for k, v in stats["outcomes"].items() if v)


def markdown(summary: dict[str, Any]) -> str:
    """The comparison tables (GitHub markdown)."""
    cases = summary["cases"]
    ideal = bool(summary.get("ideal_too"))
    lines = [
        f"# {summary['campaign']}: paper / ours / ideal / analytic",
        "",
        summary.get("description") or "",
        "",
        "Mean ± sample standard deviation over the trials of each case (n = trials where the "
        "value is defined). *Ours*: the campaign's error model; *ideal*: the same trials on the "
        "paper's ideal vehicle (no drag, inflow, motor lag, gyro bias or noise; exact thrust "
        "factors and motion capture); "
        "*analytic*: eq (25) with v(0) = v0 and v'(0) = g θ0. Paper: " + PAPER_SOURCE + ".",
        "",
        "## Speed after the emergency hover (m/s)",
        "",
        "| case | v0 (m/s) | paper | ours | ideal | analytic, θ0 = 0 | analytic, θ0 = trim "
        "| outcomes (ours) |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for e in cases:
        paper = e.get("paper") or {}
        trim = e["analytic_trim"]
        lines.append(
            f"| {e['name']} | {e['initial_speed']:g} | {_num(paper.get('speed_after_hover'), 1)} "
            f"| {_mean_std(e, 'speed_after_hover')} "
            f"| {_mean_std(e.get('ideal'), 'speed_after_hover') if ideal else '—'} "
            f"| {_num(e['analytic']['speed_after_hover'])} "
            f"| {_num(trim['speed_after_hover'])} (θ0 = {trim['theta0_deg']:.1f}°) "
            f"| {_outcomes(e)} |"
        )
    lines += [
        "",
        "## Floor contact",
        "",
        "| case | paper | ours: impact speed (m/s) | ours: KE reduction (%) "
        "| ours: time to floor (s) | ideal: impact speed (m/s) | ideal: outcomes |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for e in cases:
        paper = e.get("paper") or {}
        if "impact_speed" in paper:
            p = f"{paper['impact_speed']:g} m/s, KE −{paper['ke_reduction'] * 100:.0f} %"
        else:
            p = "not reported"
        lines.append(
            f"| {e['name']} | {p} | {_mean_std(e, 'impact_speed')} "
            f"| {_mean_std(e, 'ke_reduction', 0, 100.0)} | {_mean_std(e, 'time_to_floor')} "
            f"| {_mean_std(e.get('ideal'), 'impact_speed') if ideal else '—'} "
            f"| {_outcomes(e.get('ideal')) if ideal else '—'} |"
        )
    lines += [
        "",
        "## Overshoot, climb and drift (ours)",
        "",
        "The paper: the final velocity points opposite the initial one (overshoot), and the "
        "vehicle climbs slightly when entering the emergency controller from hover.",
        "",
        "| case | final v_x sign (−1 = opposite) | climb in hover (m) | max drift (m) "
        "| speed after hover, ideal − analytic (m/s) |",
        "|---|---:|---:|---:|---:|",
    ]
    for e in cases:
        gap = "—"
        if ideal and e["ideal"]["mean"]["speed_after_hover"] is not None:
            m = e["ideal"]["mean"]["speed_after_hover"]
            if not math.isnan(m):
                gap = f"{m - e['analytic']['speed_after_hover']:+.2f}"
        lines.append(
            f"| {e['name']} | {_mean_std(e, 'final_vx_sign')} "
            f"| {_mean_std(e, 'climb_in_hover', 3)} | {_mean_std(e, 'max_drift')} | {gap} |"
        )
    return "\n".join(lines) + "\n" + profiles_markdown(summary)


PROFILE_ROWS = (
    ("speed_after_hover", "speed after the 2 s hover (m/s)", 2),
    ("climb_in_hover", "height change in the hover (m)", 3),
    ("impact_speed", "touchdown speed (m/s)", 2),
    ("time_to_floor", "time to the floor (s)", 2),
    ("max_drift", "max drift (m)", 2),
)


def profiles_markdown(summary: dict[str, Any]) -> str:
    """Paper / our paper firmware / our aided firmware, per case: the tables a run with several
    firmware profiles adds to comparison.md ("" when it has one)."""
    names = summary.get("profiles") or []
    if not names:
        return ""
    lines = [
        "",
        "## Firmware profiles: paper / our paper firmware / our aided firmware",
        "",
        "The same trials (same seeds, same vehicles, same error model) flown with each profile; "
        "*ideal*: the paper's ideal vehicle under the paper firmware. "
        f"Soft: touchdowns at most {1.0:g} m/s.",
        "",
    ]
    cols = " | ".join(f"our {p} firmware" for p in names)
    for key, title, digits in PROFILE_ROWS:
        lines += [f"### {title}", "", f"| case | paper | {cols} | ideal |", "|---|---:|"]
        lines[-1] += "---:|" * (len(names) + 1)
        for e in summary["cases"]:
            paper = (e.get("paper") or {}).get(key)
            per = " | ".join(_mean_std(e["profiles"][p], key, digits) for p in names)
            ideal = _mean_std(e.get("ideal"), key, digits)
            lines.append(f"| {e['name']} | {_num(paper, 1)} | {per} | {ideal} |")
        lines.append("")
    lines += [
        "### Outcomes",
        "",
        f"| case | {' | '.join(f'our {p} firmware' for p in names)} "
        f"| soft touchdowns ({' / '.join(names)}) |",
        "|---|" + "---|" * (len(names) + 1),
    ]
    for e in summary["cases"]:
        per = " | ".join(_outcomes(e["profiles"][p]) for p in names)
        soft = " / ".join(
            f"{e['profiles'][p].get('touchdown_at_most_1', 0)} of {e['profiles'][p]['count']}"
            for p in names
        )
        lines.append(f"| {e['name']} | {per} | {soft} |")
    return "\n".join(lines) + "\n"
