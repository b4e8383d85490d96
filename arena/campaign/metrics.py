"""Per-trial metrics of a campaign (DIR/trials.csv) and their per-case summary (DIR/summary.json).

Times are seconds after the fault's onset unless named otherwise; speeds are |v| in m/s of the
true (simulated) state. Both files are written atomically, and the same campaign and seed give
byte-identical files (fixed column order, floats as '%.6g', JSON with fixed key order).
"""

from __future__ import annotations

import csv
import json
import math
from array import array
from dataclasses import dataclass
from typing import Any

import numpy as np

from arena.atomic import atomic_write
from arena.campaign import analytic, compare
from arena.campaign.runner import Result, Trial
from arena.campaign.spec import Campaign
from arena.sim import Rec
from vehicle.firmware import transitions
from vehicle.phases import (
    CRASH_LANDING,
    EMERGENCY_HOVER,
    IDLE,
    MOTORS_OFF,
    OFFBOARD,
    R_CAUSE_CLEARED,
    R_HOVER_ELAPSED,
    R_LANDING_ELAPSED,
    R_LANDING_TIMEOUT,
    REASONS,
    SOFT_LANDING,
)

SOFT_TOUCHDOWN = 1.0  # m/s: a touchdown at most this fast is soft (the aided profile's target)
LANDING_TOLERANCE = 0.1  # s: a touchdown this close to the planned end of the landing is on time

OUTCOMES = {
    "landed": "the Fig. 4 sequence ran to its end: floor contact after the planned crash landing "
    "(motors idle; impact_speed shows any drop) or within 0.1 s of its planned end",
    "floor_in_landing": "reached the floor more than 0.1 s before the crash landing's planned end "
    "(lower than the last measured height, or sinking)",
    "floor_in_hover": "hit the floor during the emergency hover (the paper's 8 m/s case)",
    "ballistic": "the entry gate refused the estimate: motors off, ballistic fall",
    "net": "caught by a net or the ceiling of the arena: its rotors stopped there and it fell to "
    "the floor below (vehicle.plant), whatever the fault did",
    "recovered": "handed back to the offboard controller (the cause cleared) before any floor "
    "contact",
    "airborne": "still in the air at the end of the run",
    "landed_by_ground": "landed by the ground station's regular controller, no emergency: what "
    "Sec. III prescribes when only the data channel fails",
    "no_fault": "the fault never started (or the case has none)",
}

# (name, unit, one-line meaning): the CSV header in order, and the column list of docs/campaigns.md
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("case", "", "case name from the campaign file"),
    ("variant", "", "model = the campaign's [vehicle]; ideal = the paper's ideal vehicle"),
    ("seed", "", "trial seed, from (campaign seed, case index, trial index)"),
    ("trial", "", "trial index within the case, from 0"),
    ("initial_speed", "m/s", "commanded speed along +x before the fault"),
    ("outcome", "", "how the trial ended: " + ", ".join(OUTCOMES)),
    (
        "speed_after_hover",
        "m/s",
        "|v| when the emergency hover ended (the paper's Sec. V-C "
        "figure); nan if it did not run its full time",
    ),  # fmt: skip
    ("impact_speed", "m/s", "|v| at the first floor contact after onset; nan if none"),
    ("ke_reduction", "", "1 - impact_speed^2 / onset_speed^2; nan if onset speed < 0.1 m/s"),
    ("time_to_floor", "s", "first floor contact, after onset"),
    (
        "max_drift",
        "m",
        "largest horizontal distance from the onset position, to the end of the run",
    ),
    ("climb_in_hover", "m", "z at the end of the emergency hover minus z at onset"),
    (
        "final_vx_sign",
        "",
        "sign of v_x at the end of the hover relative to the initial "
        "velocity: -1 = overshoot (points opposite); nan from hover",
    ),  # fmt: skip
    ("time_offboard", "s", "time under offboard control after onset (detection delay, recovery)"),
    ("time_emergency_hover", "s", "time in emergency hover"),
    ("time_crash_landing", "s", "time in crash landing"),
    ("time_idle", "s", "time idle (motors off after the landing) until the run stopped"),
    ("time_motors_off", "s", "time with the motors cut by the entry gate"),
    (
        "gate_reason",
        "",
        "entry-gate verdict at the first emergency: passed, gate_update_age, "
        "gate_angle, gate_speed, not_flying; empty if no emergency",
    ),  # fmt: skip
    ("t_onset", "s", "simulated time the fault started"),
    ("onset_speed", "m/s", "|v| at onset"),
    (
        "left_arena",
        "",
        "1 if the vehicle reached the arena's nets (|x| or |y| = 5 m) or ceiling (10 m): caught "
        "there (outcome net); in open space (nets = false), crossed them",
    ),
    (
        "gyro_bias_p",
        "rad/s",
        "true gyro bias, roll axis, drawn for this trial (the firmware assumes 0)",
    ),
    ("gyro_bias_q", "rad/s", "same, pitch axis"),
    ("gyro_bias_r", "rad/s", "same, yaw axis"),
    ("gamma_1", "", "true thrust factor of rotor 1 (+x) drawn for this trial (firmware: 1)"),
    ("gamma_2", "", "same, rotor 2 (+y)"),
    ("gamma_3", "", "same, rotor 3 (-x)"),
    ("gamma_4", "", "same, rotor 4 (-y)"),
)
# with a profile other than the paper's in the run, trials.csv gains these (a paper-only run's
# file stays as it was, byte for byte)
AIDED_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("profile", "", "firmware profile the trial was flown with: paper, aided"),
    ("time_soft_landing", "s", "time in the aided profile's soft landing"),
    (
        "landing_timeout",
        "",
        "1 if the soft landing ended by its timeout instead of a detected touchdown",
    ),
)
NAMES = tuple(c[0] for c in COLUMNS)
AIDED_NAMES = NAMES[:2] + ("profile",) + NAMES[2:] + ("time_soft_landing", "landing_timeout")
TEXT_COLUMNS = ("case", "variant", "profile", "outcome", "gate_reason", "recording")
ID_COLUMNS = ("seed", "trial")
STAT_COLUMNS = tuple(n for n in NAMES if n not in TEXT_COLUMNS + ID_COLUMNS)


def names_of(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The trials.csv columns of these rows: the paper's set, or with the aided columns; and,
    for a recorded run (--record), ``recording``: the trial's topic prefix in trials.mcap."""
    names = AIDED_NAMES if any(r.get("profile", "paper") != "paper" for r in rows) else NAMES
    return (*names, "recording") if rows and "recording" in rows[0] else names


def _first(tr, t_from: float, pred) -> tuple[float, int, int, int] | None:
    for row in tr:
        if row[0] >= t_from and pred(row):
            return row
    return None


def phase_at(tr, t: float, final_phase: int) -> int:
    """The phase in force during the step that starts at t (transitions log, oldest first)."""
    ph = tr[0][1] if tr else final_phase
    for tt, _, dst, _ in tr:
        if tt <= t:
            ph = dst
        else:
            break
    return ph


def _interp(rec: np.ndarray, col: int, t: float) -> float:
    ok = ~np.isnan(rec[:, 0])
    ts = rec[ok, 0].astype(float)
    if not len(ts) or not (ts[0] <= t <= ts[-1]):
        return math.nan
    return float(np.interp(t, ts, rec[ok, col].astype(float)))


_T, _X, _Y, _Z, _VX = Rec.t, Rec.x, Rec.y, Rec.z, Rec.vx
PHASE_NAMES = ("offboard", "emergency_hover", "crash_landing", "idle", "motors_off", "soft_landing")


@dataclass
class Flown:
    """What one flown trial leaves behind, whichever backend flew it: the input of :func:`row`.

    Times are on the trial clock. The simulator measures the exact state at every step
    (:func:`from_batch`); a live trial is measured from its recording (:func:`from_recording`).
    """

    trial: Trial
    rec: np.ndarray  # Rec columns on the trial clock, oldest first (NaN rows: not recorded)
    transitions: list  # (t, src, dst, reason) of the supervisor, oldest first
    final_phase: int  # the phase at the end of the run
    t_onset: float  # when the fault took effect; NaN: it never did
    onset_pos: np.ndarray  # (3,) true position at onset
    onset_speed: float  # |v| at onset
    phase_time: np.ndarray  # (5,) s in each phase from onset to the end of the run
    max_drift: float  # largest horizontal distance from the onset position
    speed_after_hover: float  # |v| as the emergency hover ended; NaN if it did not run its time
    t_impact: float  # first floor contact after onset; NaN if none
    v_impact: float  # |v| at that contact
    left_arena: bool  # reached the nets or the ceiling (open space: crossed them)
    caught: bool  # caught by a net or the ceiling (outcome net)
    landing_time: float  # the crash landing's planned duration, s (NaN: unknown)
    dt: float  # onboard step, s


def _first_impact(rec: np.ndarray, ps, t_on: float, dt_rec: float) -> tuple[float, float]:
    """(time, speed) of the first floor contact after onset.

    The plant keeps the exact time and speed of its latest touchdown (a lift-off re-arms it), so
    when the recording shows an earlier contact the recording's value is used instead (to within
    one recorded interval).
    """
    t_plant, v_plant = float(ps["impact_t"]), float(ps["impact_speed"])
    ts = rec[:, 0]
    hit = np.flatnonzero((ts >= t_on) & (rec[:, _Z] <= 0.0))
    if not len(hit):
        return (t_plant, v_plant) if t_plant >= t_on else (math.nan, math.nan)
    j = int(hit[0])
    t_rec = float(ts[j])
    if t_plant >= t_on and t_plant <= t_rec + dt_rec * 1.01:
        return t_plant, v_plant
    prev = rec[max(j - 1, 0)]
    return t_rec, float(np.sqrt(np.sum(prev[_VX : _VX + 3].astype(float) ** 2)))


def from_batch(r: Result, t: Trial, i: int | None = None) -> Flown:
    """A simulated trial, on row ``i`` of the batch (default: its index): the kernel's exact
    measurements (arena.sim._observe) and the plant's touchdown, with the 100 Hz recording for
    what needs a trajectory."""
    b = r.batch
    i = t.index if i is None else i
    s, ps, fw = b.sim[i], b.ps[i], b.fw[i]
    dt = float(b.fp["dt"][i])
    rec = r.rec[i]
    t_on = float(s["t_onset"])
    t_imp, v_imp = (math.nan, math.nan)
    if not math.isnan(t_on):
        t_imp, v_imp = _first_impact(rec, ps, t_on, r.rec_every * dt)
    return Flown(
        trial=t,
        rec=rec,
        transitions=transitions(fw),
        final_phase=int(fw["phase"]),
        t_onset=t_on,
        onset_pos=np.asarray(s["onset_pos"], dtype=float),
        onset_speed=float(s["onset_speed"]),
        phase_time=np.asarray(s["phase_time"], dtype=float),
        max_drift=float(s["max_drift"]),
        speed_after_hover=float(s["speed_after_hover"]),
        t_impact=t_imp,
        v_impact=v_imp,
        left_arena=bool(ps["left_arena"]),
        caught=bool(ps["caught"]) or not math.isnan(float(ps["caught_t"])),
        landing_time=float(fw["landing_time"]),
        dt=dt,
    )


def row(f: Flown) -> dict[str, Any]:
    """The metrics of one trial (a trials.csv row, unformatted), for either backend."""
    t, tr, rec, dt = f.trial, f.transitions, f.rec, f.dt
    out: dict[str, Any] = dict.fromkeys(AIDED_NAMES, math.nan)
    out.update(
        case=t.case, variant=t.variant, profile=t.profile, seed=t.seed, trial=t.trial,
        initial_speed=t.initial_speed, gate_reason="", left_arena=int(f.left_arena),
        gyro_bias_p=t.gyro_bias[0], gyro_bias_q=t.gyro_bias[1], gyro_bias_r=t.gyro_bias[2],
        gamma_1=t.gamma[0], gamma_2=t.gamma[1], gamma_3=t.gamma[2], gamma_4=t.gamma[3],
    )  # fmt: skip
    for ph, name in enumerate(PHASE_NAMES):
        out[f"time_{name}"] = float(f.phase_time[ph]) if ph < len(f.phase_time) else 0.0
    out["landing_timeout"] = int(any(x[3] == R_LANDING_TIMEOUT for x in tr))
    t_on = f.t_onset
    if math.isnan(t_on):
        out["outcome"] = "net" if f.caught else "no_fault"
        return out
    out.update(t_onset=t_on, onset_speed=f.onset_speed, max_drift=f.max_drift)
    out["speed_after_hover"] = f.speed_after_hover

    entry = _first(tr, t_on, lambda x: x[1] == OFFBOARD)
    gate_failed = entry is not None and entry[2] == MOTORS_OFF
    if entry is not None:
        out["gate_reason"] = "passed" if entry[2] == EMERGENCY_HOVER else REASONS[entry[3]]
    hover_end = _first(tr, t_on, lambda x: x[1] == EMERGENCY_HOVER and x[3] == R_HOVER_ELAPSED)
    handback = _first(tr, t_on, lambda x: x[2] == OFFBOARD and x[3] == R_CAUSE_CLEARED)

    t_imp, v_imp = f.t_impact, f.v_impact
    if not math.isnan(t_imp):
        out["impact_speed"] = v_imp
        out["time_to_floor"] = t_imp - t_on
        if f.onset_speed >= 0.1:
            out["ke_reduction"] = 1.0 - v_imp**2 / f.onset_speed**2
    if hover_end is not None and (math.isnan(t_imp) or hover_end[0] < t_imp):
        t_he = hover_end[0]
        out["climb_in_hover"] = _interp(rec, _Z, t_he) - float(f.onset_pos[2])
        if t.initial_speed > 0.0:
            out["final_vx_sign"] = float(np.sign(_interp(rec, _VX, t_he)))

    if handback is not None and (math.isnan(t_imp) or handback[0] < t_imp):
        outcome = "recovered"
    elif gate_failed:
        outcome = "ballistic"
    elif not math.isnan(t_imp):
        phase = phase_at(tr, t_imp - 0.5 * dt, f.final_phase)
        outcome = {
            EMERGENCY_HOVER: "floor_in_hover",
            CRASH_LANDING: "landed",
            IDLE: "landed",
            SOFT_LANDING: "landed",
            MOTORS_OFF: "ballistic",
            OFFBOARD: "landed_by_ground",
        }[phase]
        if phase == CRASH_LANDING:
            end = _first(tr, t_imp - 0.5 * dt, lambda x: x[3] == R_LANDING_ELAPSED)
            if end is None and hover_end is not None and not math.isnan(f.landing_time):
                end = (hover_end[0] + f.landing_time,)  # the run stopped before the landing did
            if end is not None and end[0] - t_imp > LANDING_TOLERANCE:
                outcome = "floor_in_landing"
    else:
        outcome = "airborne"
    out["outcome"] = "net" if f.caught else outcome
    return out


def trial_rows(r: Result) -> list[dict[str, Any]]:
    """The trials.csv rows of a simulator run."""
    return [row(from_batch(r, t, i)) for i, t in enumerate(r.trials)]


def _fmt(name: str, value: Any) -> str:
    if name in TEXT_COLUMNS:
        return str(value)
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    return f"{float(value):.6g}"


def write_trials_csv(path, rows: list[dict[str, Any]]) -> None:
    """DIR/trials.csv, atomically."""
    with atomic_write(path, newline="") as f:
        w = TrialsWriter(f, names_of(rows))
        w.write(rows)


class TrialsWriter:
    """trials.csv rows written as they come, under a header fixed in advance (``names``, e.g.
    from :func:`names_of`): a campaign flown in chunks streams its rows through one."""

    def __init__(self, f, names: tuple[str, ...]) -> None:
        self.names = names
        self.w = csv.writer(f, lineterminator="\n")
        self.w.writerow(names)

    def write(self, rows: list[dict[str, Any]]) -> None:
        names = self.names
        for row in rows:
            self.w.writerow([_fmt(n, row[n]) for n in names])


NUMERIC = tuple(n for n in AIDED_NAMES if n not in TEXT_COLUMNS + ID_COLUMNS)
"""Every column summary.json has statistics of, in trials.csv order."""


class _Group:
    """The trials of one case, variant and profile, column by column."""

    def __init__(self, aided: bool) -> None:
        self.aided = aided  # flown with a profile other than the paper's: the aided columns too
        self.count = 0
        self.outcomes = dict.fromkeys(OUTCOMES, 0)
        self.columns = {n: array("d") for n in NUMERIC}

    def add(self, row: dict[str, Any]) -> None:
        self.count += 1
        if row["outcome"] in self.outcomes:
            self.outcomes[row["outcome"]] += 1
        for n, col in self.columns.items():
            col.append(float(row[n]))

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "count": self.count,
            "outcomes": dict(self.outcomes),
            "mean": {},
            "std": {},
            "n": {},
        }
        if self.aided:
            imp = np.frombuffer(self.columns["impact_speed"], dtype=float)
            out["touchdown_at_most_1"] = int(np.count_nonzero(imp <= SOFT_TOUCHDOWN))
        names = AIDED_NAMES if self.aided else NAMES
        for name in (n for n in names if n not in TEXT_COLUMNS + ID_COLUMNS):
            x = np.frombuffer(self.columns[name], dtype=float)
            x = x[~np.isnan(x)]
            out["n"][name] = int(len(x))
            out["mean"][name] = float(np.mean(x)) if len(x) else math.nan
            out["std"][name] = float(np.std(x, ddof=1)) if len(x) > 1 else math.nan
        return out


class Tally:
    """What summary.json needs of every trial, in columns per (case index, variant, profile), in
    the order the rows come: a campaign's rows can be streamed through it and dropped."""

    def __init__(self) -> None:
        self.groups: dict[tuple[int, str, str], _Group] = {}

    def add(self, case_index: int, row: dict[str, Any]) -> None:
        profile = row.get("profile", "paper")
        key = (case_index, row["variant"], profile)
        if key not in self.groups:
            self.groups[key] = _Group(profile != "paper")
        self.groups[key].add(row)

    def stats(self, case_index: int, variant: str, profile: str) -> dict[str, Any] | None:
        g = self.groups.get((case_index, variant, profile))
        return None if g is None else g.stats()

    def typical(self, case_index: int, profile: str) -> int:
        """Which model trial (its index in the case) has the case's median speed after the
        hover, as fig5 picks it (the first when none has one)."""
        x = np.frombuffer(self.groups[(case_index, "model", profile)].columns["speed_after_hover"])
        ok = np.flatnonzero(~np.isnan(x))
        if not len(ok):
            return 0
        order = ok[np.lexsort((ok, x[ok]))]
        return int(order[(len(order) - 1) // 2])


def _fault_dict(case) -> dict[str, Any] | None:
    f = case.fault
    if f is None:
        return None
    return {
        "kind": f.kind,
        "trigger": f.trigger,
        "at": f.at,
        "duration": f.duration,
        "corrupt_theta_deg": f.corrupt_theta_deg,
        "corrupt_speed": f.corrupt_speed,
    }


def summarize(r: Result, rows: list[dict[str, Any]], source: str = "") -> dict[str, Any]:
    """The summary.json document of a run and its rows (:func:`summary_of`)."""
    tally = Tally()
    for row, t in zip(rows, r.trials, strict=True):
        tally.add(t.case_index, row)
    profiles = list(dict.fromkeys(t.profile for t in r.trials))
    ideal_too = any(t.variant == "ideal" for t in r.trials)
    return summary_of(r.campaign, profiles, ideal_too, tally, source)


def summary_of(
    c: Campaign, profiles: list[str], ideal_too: bool, tally: Tally, source: str = ""
) -> dict[str, Any]:
    """The summary.json document: per case, the statistics of every numeric column per variant,
    the paper's figure where there is one, and the prediction of eq (25)."""
    fw = c.firmware
    cases = []
    aided = profiles != ["paper"]
    for ci, case in enumerate(c.case):
        entry: dict[str, Any] = {
            "name": case.name,
            "index": ci,
            "initial_speed": case.initial_speed,
            "fault": _fault_dict(case),
        }
        entry.update(tally.stats(ci, "model", profiles[0]) or {})
        ideal = tally.stats(ci, "ideal", "paper")
        if ideal:
            entry["ideal"] = ideal
        if aided:
            entry["profiles"] = {p: tally.stats(ci, "model", p) for p in profiles}
        theta_trim = analytic.trim_pitch(c.vehicle_of(case), case.initial_speed)
        entry["analytic"] = analytic.prediction(
            case.initial_speed, fw.zeta, fw.omega_n, fw.hover_time, 0.0
        )
        entry["analytic_trim"] = analytic.prediction(
            case.initial_speed, fw.zeta, fw.omega_n, fw.hover_time, theta_trim
        )
        entry["paper"] = compare.paper_figures(c, case)
        cases.append(entry)
    return {
        "campaign": c.name,
        "description": c.description,
        "source": source,
        "backend": "sim",
        "seed": c.seed,
        "duration": c.duration,
        "lead_time": c.lead_time,
        "height": c.height,
        "ideal_too": ideal_too,
        **({"profiles": profiles} if aided else {}),
        "nets": c.nets,
        "outcomes": OUTCOMES,
        "columns": {name: {"unit": unit, "meaning": doc} for name, unit, doc in COLUMNS},
        "cases": cases,
    }


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float):
        return None if math.isnan(x) or math.isinf(x) else x
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    return x


def write_summary_json(path, summary: dict[str, Any]) -> None:
    """DIR/summary.json, atomically (NaN -> null)."""
    text = json.dumps(_nan_to_none(summary), indent=2, allow_nan=False) + "\n"
    with atomic_write(path) as f:
        f.write(text)


# ------------------------------------------------------------ a trial measured from a recording


def _rec_speed(rec: np.ndarray, j: int) -> float:
    return float(np.sqrt(np.sum(rec[j, _VX : _VX + 3].astype(float) ** 2)))


def _rec_interp_speed(rec: np.ndarray, t: float) -> float:
    v = [_interp(rec, _VX + k, t) for k in range(3)]
    return float(math.sqrt(sum(x * x for x in v)))


def from_recording(
    t: Trial,
    rec: np.ndarray,
    tr: list[tuple[float, int, int, int]],
    final_phase: int,
    t_onset: float,
    t_stop: float,
    *,
    dt: float = 1.25e-3,
    landing_time: float = math.nan,
    lane_y: float = 0.0,
) -> Flown:
    """A trial flown live, measured from plain recorded arrays with the definitions the
    simulator measures by (arena.sim._observe).

    ``rec`` rows are Rec columns (only t, x, y, z, vx, vy, vz are used) on the trial clock,
    positions relative to the trial's own line (y = 0 on its line), oldest first, at the truth
    rate (``lane_y``: where its line lies in the arena); ``tr`` is the transitions log (t, src,
    dst, reason) on the same clock; ``final_phase`` the last phase seen; ``t_onset`` when the
    fault took effect (NaN: it never did); ``t_stop`` when the run stopped. What a recording
    cannot give exactly is estimated:

    * the first floor contact lies between the last sample above the floor and the first at
      z <= 0 after onset, extrapolating the last interval's height and acceleration (the plant's
      exact touchdown is not published);
    * the time per phase comes from the transitions; speeds and the onset position are
      interpolated at the logged times;
    * a net or the ceiling caught the vehicle if its true position ever reached one (the plant
      stops it exactly there); the live arena always has its nets.
    """
    from arena.campaign.spec import ARENA_HALF, ARENA_HEIGHT

    ok = ~np.isnan(rec[:, 0])
    rec = rec[ok]
    rec = rec[rec[:, 0] <= t_stop + 1e-9]
    ts = rec[:, 0].astype(float)
    reach = 1e-6  # m: the plant puts a caught vehicle on the net itself
    out_of = (
        (np.abs(rec[:, _X]) >= ARENA_HALF - reach)
        | (np.abs(rec[:, _Y] + lane_y) >= ARENA_HALF - reach)
        | (rec[:, _Z] >= ARENA_HEIGHT - reach)
    )
    flown = Flown(
        trial=t,
        rec=rec,
        transitions=tr,
        final_phase=final_phase,
        t_onset=math.nan,
        onset_pos=np.full(3, math.nan),
        onset_speed=math.nan,
        phase_time=np.zeros(len(PHASE_NAMES)),
        max_drift=math.nan,
        speed_after_hover=math.nan,
        t_impact=math.nan,
        v_impact=math.nan,
        left_arena=bool(out_of.any()),
        caught=bool(out_of.any()),
        landing_time=landing_time,
        dt=dt,
    )
    t_on = float(t_onset)
    if math.isnan(t_on) or not len(ts):
        return flown
    # time per phase from onset to the end of the run
    edges = [t_on] + [x[0] for x in tr if t_on < x[0] < t_stop] + [t_stop]
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b > a:
            flown.phase_time[phase_at(tr, a, final_phase)] += b - a
    flown.t_onset = t_on
    flown.onset_pos = np.array([_interp(rec, _X + k, t_on) for k in range(3)])
    flown.onset_speed = _rec_interp_speed(rec, t_on)
    after = ts >= t_on
    drift = np.hypot(rec[after, _X] - flown.onset_pos[0], rec[after, _Y] - flown.onset_pos[1])
    flown.max_drift = float(drift.max()) if len(drift) else 0.0

    hit = np.flatnonzero(after & (rec[:, _Z] <= 0.0))
    if len(hit):
        j = int(hit[0])
        t_imp = float(ts[j])
        v_imp = _rec_speed(rec, max(j - 1, 0))
        p = j - 1
        vz = float(rec[p, _VX + 2]) if p >= 1 else 0.0
        if p >= 1 and vz < 0.0 and ts[p] > ts[p - 1] and ts[p] >= t_on:
            # between two samples: touch down where the last one was heading, at the speed it
            # was accelerating to (linear in the last recorded interval)
            dt_t = min(max(float(rec[p, _Z]), 0.0) / -vz, float(ts[j] - ts[p]))
            v0 = rec[p, _VX : _VX + 3].astype(float)
            acc = (v0 - rec[p - 1, _VX : _VX + 3].astype(float)) / float(ts[p] - ts[p - 1])
            t_imp = float(ts[p]) + dt_t
            v_imp = float(np.sqrt(np.sum((v0 + acc * dt_t) ** 2)))
        flown.t_impact, flown.v_impact = t_imp, v_imp

    to_landing = _first(tr, t_on, lambda x: x[1] == EMERGENCY_HOVER and x[2] == CRASH_LANDING)
    if to_landing is not None and (math.isnan(flown.t_impact) or to_landing[0] < flown.t_impact):
        flown.speed_after_hover = _rec_interp_speed(rec, to_landing[0])
    return flown
