"""How a campaign's trials are laid out on the live fleet: flights of parallel lanes.

A flight is up to ``MAX_PARALLEL`` trials flown at once (consecutive trials of the layout, any
cases), each by its own vehicle on its own lane: parallel lines along +x, ``LANE_SPACING`` m apart
in y. Trial clock 0 is the moment the line's reference passes the simulator's start point
``x0 = at - v * lead_time`` at the campaign height. The simulator starts in steady flight there;
live, the reference starts moving ``RUNUP`` s earlier (clipped to stay inside the nets), so the
vehicle has converged to the line speed by trial time 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from arena.campaign.runner import LEARNING_FLIGHT, Trial, fault_fields
from arena.campaign.spec import IDEAL_VEHICLE, Campaign, Vehicle
from channels.args import UsageError
from vehicle.config import firmware_fields

RUNUP = 2.0  # s of line flight before trial time 0 (the simulator starts in steady flight)
X_LIMIT = 4.5  # m: the run-up starts inside this
TAKEOFF_SPEED = 1.0  # m/s, vertical
TRANSIT_SPEED = 1.5  # m/s, pad -> run-up start
LANE_SPACING = 1.0  # m between parallel lines (y)
MAX_PARALLEL = 8  # trials flown at once


@dataclass
class Lane:
    """One trial flown by one live vehicle, and what was recorded of it."""

    trial: Trial
    vid: str
    lane_y: float
    start_x: float  # the simulator's start point x0
    runup: float  # s of reference motion before trial time 0
    fault: dict  # the trial's fault as the simulator takes it (runner.fault_fields)
    index: int = -1  # its row in the ground station's records
    cmd_pub: Any = None
    upd_pub: Any = None
    t_inject: float = math.nan  # monotonic
    fault_id: str = ""
    tau_stop: float = math.nan  # trial clock
    t_tel_rx: float = -math.inf
    phase: str = ""
    last_x: float = -math.inf
    ki: Any = None  # the integral gains, while the run-up flies without them
    steps: int = 0  # the vehicle process's step counters (telemetry)
    late: int = 0
    late0: int = 0
    late_at_onset: int = 0  # late steps of the vehicle process within ONSET_WINDOW of the onset
    lost: bool = False  # the ground station found it out of control (arena.stages LOST)
    latency_ms: tuple = (math.nan, math.nan)  # truth: median, p99 above the fastest nearby
    truth: list = field(default_factory=list)  # (t_veh, recv, x, y, z, qw, qx, qy, qz, vx, vy, vz)
    # (t_veh, recv, phase, x, y, z, vx, vy, vz, phi, theta, late_steps of the process)
    tel: list = field(default_factory=list)
    trans: dict = field(default_factory=dict)  # (t, src, dst, reason) -> None, vehicle clock
    poses: list = field(default_factory=list)  # capture times (monotonic, the mocap's clock)

    @property
    def run_start(self) -> tuple[float, float]:
        """(x, y) where the run-up of its line starts."""
        return self.start_x - self.trial.initial_speed * self.runup, self.lane_y


@dataclass
class Flight:
    """Trials flown at once, one vehicle process hosting their vehicles."""

    index: int
    lanes: list[Lane]
    T0: float = math.nan  # monotonic time of trial clock 0
    global_outage: bool = False  # every lane's fault is one fleet-wide mocap outage


def lane_offsets(k: int) -> list[float]:
    spacing = LANE_SPACING if k <= 9 else 8.0 / (k - 1)
    return [spacing * (j - 0.5 * (k - 1)) for j in range(k)]


def plan_flights(
    c: Campaign, trials: list[Trial], max_parallel: int = MAX_PARALLEL, first: int = 0
) -> list[Flight]:
    """The flights of ``trials``, numbered from ``first``; vehicle ids ``f<flight>v<lane>``."""
    out: list[Flight] = []
    for b0 in range(0, len(trials), max_parallel):
        chunk = trials[b0 : b0 + max_parallel]
        ys = lane_offsets(len(chunk))
        lanes = []
        for j, t in enumerate(chunk):
            case = c.case[t.case_index]
            x0 = c.start_x(case)
            v = case.initial_speed
            runup = 0.0 if v <= 0.0 else max(0.0, min(RUNUP, (x0 + X_LIMIT) / v))
            vid = f"c{first + len(out):02d}v{j + 1:02d}"
            lanes.append(Lane(t, vid, ys[j], x0, runup, fault_fields(c, case)))
        faults = [c.case[s.trial.case_index].fault for s in lanes]
        shared = (
            all(f is not None and f.kind == "mocap_outage" for f in faults)
            and all(f.trigger == "time" for f in faults)
            and len({(f.at, f.duration) for f in faults}) == 1
        )
        out.append(Flight(first + len(out), lanes, global_outage=shared))
    return out


def trial_vehicle(c: Campaign, t: Trial) -> Vehicle:
    """The error model trial t flies: its case's [vehicle], or the ideal one (runner.build)."""
    return c.vehicle_of(c.case[t.case_index]) if t.variant == "model" else IDEAL_VEHICLE


def mocap_noise(c: Campaign) -> tuple[float, float]:
    """(m, deg): what the campaign's live mocap service measures with, its [vehicle]'s noise."""
    return c.vehicle.mocap_pos_noise, c.vehicle.mocap_att_noise_deg


def firmware_params(c: Campaign, t: Trial | None = None) -> dict[str, float]:
    """Trial t's [firmware] (its case's, with its profile) as FIRMWARE_PARAMS overrides (as
    arena.campaign.runner.build); without a trial, the campaign's own."""
    fw = c.firmware if t is None else c.firmware_of(c.case[t.case_index])
    return {
        **firmware_fields(fw, None if t is None else t.profile),
        # the simulator's trials never hold a still hover long enough to recalibrate the gyros
        # (Sec. V-B); the live line-up does, and a calibration over the settling (or the run-up)
        # leaves a bias estimate that tilts the emergency hover
        "auto_calibrate": False,
    }


def check_campaign(c: Campaign) -> list[str]:
    """Refuse what cannot be flown live (UsageError); return warnings for what is approximated."""
    for i, case in enumerate(c.case):
        f = case.fault
        if f is not None and (f.corrupt_theta_deg != 0.0 or f.corrupt_speed != 0.0):
            raise UsageError(
                f"case {case.name!r} ($.case[{i}].fault): corrupt_theta_deg / corrupt_speed "
                "cannot be applied to a live vehicle (no API writes its onboard estimate); "
                "use --backend sim"
            )
    for i, case in enumerate(c.case):
        if case.initial_climb != 0.0 or case.height is not None:
            raise UsageError(
                f"case {case.name!r} ($.case[{i}]): initial_climb and a case height are the "
                "simulator's (the live line-up flies level at the campaign height); use "
                "--backend sim"
            )
        v = case.vehicle or {}
        if "mocap_pos_noise" in v or "mocap_att_noise_deg" in v:
            raise UsageError(
                f"case {case.name!r} ($.case[{i}].vehicle): one live mocap service measures every "
                "trial: a case cannot change its noise; use --backend sim"
            )
    notes = []
    if any(p != "paper" for p in c.profiles_of()) and any(
        c.firmware_of(k).aided.learning for k in c.case
    ):
        notes.append(
            "aided vehicles learn in their own take-off and run-up only (the simulator gives "
            f"them {LEARNING_FLIGHT:g} s of circles first), and keep nothing between flights"
        )
    if not c.nets:
        notes.append(
            "nets = false (open space) is the simulator's: the live arena has its nets, and they "
            "catch a vehicle that reaches them"
        )
    flown = [("model", c.vehicle)] + ([("ideal", IDEAL_VEHICLE)] if c.ideal_too else [])
    noise = mocap_noise(c)
    other = [
        f"{name} trials {v.mocap_pos_noise:g} m, {v.mocap_att_noise_deg:g} deg"
        for name, v in flown
        if (v.mocap_pos_noise, v.mocap_att_noise_deg) != noise
    ]
    if other:
        notes.append(
            f"the live mocap service measures every trial with the [vehicle] noise ({noise[0]:g}"
            f" m, {noise[1]:g} deg), not the mocap noise the simulator gives them ("
            + "; ".join(other)
            + "); the plant error model is flown as given"
        )
    for case in c.case:
        v = case.initial_speed
        if v > 0.0 and (c.start_x(case) + X_LIMIT) / v < 1.0:
            notes.append(
                f"case {case.name!r}: only {max(0.0, (c.start_x(case) + X_LIMIT) / v):.2f} s of "
                f"run-up fit in the arena before x0 = {c.start_x(case):.2f} m: the live vehicle "
                "will not have settled at the line speed by trial time 0"
            )
    return notes
