"""A campaign as ONE lockstep-simulator batch: every trial of every case (and, with ``ideal_too``,
the same trials on the ideal vehicle) along the leading axis, run in chunks so a progress bar can
advance, recorded at 100 Hz for the figure and the metrics that need a trajectory.

Each trial has a seed derived from (campaign seed, case index, trial index) by numpy's
SeedSequence. It seeds the simulator's per-vehicle streams (gyro noise, mocap noise, link jitter)
and a numpy Generator that draws the trial's residual calibration errors, so a trial's result does
not depend on the other cases, the trial counts or the thread count.

The set-up follows Section V-A: the vehicle flies a straight line along +x at initial_speed under
offboard control, starting lead_time before the trigger line, at the campaign height; the fault
starts when it crosses the line (not before lead_time).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from arena import sim
from arena.campaign.spec import IDEAL_VEHICLE, Campaign, Case
from arena.missions import CIRCLE, LINE
from arena.offboard import set_feedforward
from mocap.model import set_noise
from vehicle.config import Vehicle, firmware_fields
from vehicle.errormodel import draw_accel_bias, draw_errors, set_plant
from vehicle.firmware import LEARNT

REC_EVERY = 8  # steps between recorded rows: 800 Hz / 8 = 100 Hz
RECORD_EVERY = 4  # the flight recorder's rows (--record): 200 Hz; REC_EVERY is a multiple
CHUNK = 0.25  # s of simulated time per kernel call (one progress-bar tick)

VARIANTS = ("model", "ideal")


@dataclass(frozen=True)
class Trial:
    """One row of the batch."""

    index: int
    variant: str  # "model": the campaign's [vehicle]; "ideal": the paper's ideal vehicle
    case_index: int
    case: str
    trial: int
    seed: int
    initial_speed: float
    gyro_bias: tuple[float, float, float]  # rad/s, true (uncalibrated) bias drawn for this trial
    gamma: tuple[float, float, float, float]  # true thrust factors; the firmware assumes 1
    profile: str = "paper"  # the firmware profile it is flown with (vehicle.config.PROFILES)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s^2, true accelerometer bias


@dataclass
class Result:
    campaign: Campaign
    trials: list[Trial]
    batch: sim.Batch
    rec: np.ndarray  # (M, n, len(sim.REC_FIELDS)) float32, NaN after a trial stopped
    rec_every: int
    sim_seconds: float  # wall time spent in the simulator kernel
    flight: np.ndarray | None = None  # (M, n, NREC) at RECORD_EVERY, with --record


def trial_seed(seed: int, case_index: int, trial: int) -> int:
    """A 63-bit seed for one trial, independent of every other trial's."""
    state = np.random.SeedSequence([seed, case_index, trial]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def fault_fields(c: Campaign, case: Case) -> dict[str, float]:
    """A case's fault as the simulator's SIM fields: its kind, and the trigger both backends test
    with arena.stages.fault_due."""
    f = case.fault
    if f is None:
        return {"fault_kind": sim.NO_FAULT}
    out = {
        "fault_kind": sim.FAULT_KINDS.index(f.kind),
        "duration": math.inf if f.duration is None else f.duration,
        "corrupt_theta": math.radians(f.corrupt_theta_deg),
        "corrupt_vx": f.corrupt_speed,
    }
    if f.trigger == "time":
        out.update(trigger=sim.AT_TIME, trigger_value=f.at, not_before=0.0)
    elif c.start_x(case) < f.at:
        # it starts behind the line (sim.prepare puts it a mocap latency's flight ahead of its
        # mission start, where the ground station's delayed estimate is on the reference)
        out.update(trigger=sim.X_CROSSES, trigger_value=f.at, not_before=0.0)
    else:
        # a vehicle that starts on the line (hover) has already crossed it; the simulator's
        # x >= at test would fire on whichever mm-sized wobble first reaches the line after
        # lead_time, so fire at lead_time itself.
        out.update(trigger=sim.AT_TIME, trigger_value=c.lead_time, not_before=c.lead_time)
    return out


def blocks(c: Campaign, ideal_too: bool = False) -> list[tuple[str, str, int, int]]:
    """The batch layout as blocks of (profile, variant, case index, trials): profile-major, then
    variant, then case, each block the case's trials in order."""
    profiles = c.profiles_of()
    # the ideal vehicle is the reference of the paper's controller (eq (25)): flown once, with the
    # paper's firmware (the aided profile's drag observer needs a vehicle with drag)
    layout = [(p, "model") for p in profiles] + ([("paper", "ideal")] if ideal_too else [])
    return [(p, v, ci, c.trials_of(case)) for p, v in layout for ci, case in enumerate(c.case)]


def count(c: Campaign, ideal_too: bool = False) -> int:
    """How many trials the campaign flies."""
    return sum(n for *_, n in blocks(c, ideal_too))


def trials_of(
    c: Campaign, ideal_too: bool = False, start: int = 0, stop: int | None = None
) -> list[Trial]:
    """Trials ``start`` to ``stop`` (default: all) of the batch layout (:func:`blocks`). A
    trial's draws depend on its case and index only, so each profile flies the very same
    vehicles, and a slice holds the same trials as the whole."""
    out: list[Trial] = []
    stop = count(c, ideal_too) if stop is None else stop
    first = 0  # global index of the block's first trial
    for profile, variant, ci, n in blocks(c, ideal_too):
        if first >= stop:
            break
        case = c.case[ci]
        v = c.vehicle_of(case) if variant == "model" else IDEAL_VEHICLE
        for ti in range(max(0, start - first), min(n, stop - first)):
            seed = trial_seed(c.seed, ci, ti)
            bias, gamma = draw_errors(seed, v)
            out.append(
                Trial(
                    first + ti,
                    variant,
                    ci,
                    case.name,
                    ti,
                    seed,
                    case.initial_speed,
                    tuple(float(x) for x in bias),
                    tuple(float(x) for x in gamma),
                    profile,
                    tuple(float(x) for x in draw_accel_bias(seed, v)),
                )  # fmt: skip
            )
        first += n
    return out


def update_phase(seed: int, period: float) -> float:
    """When the trial's first state update goes out, in [0, period): the ground station's 10 Hz
    update clock runs on its own, so a fault meets it at a random point of its cycle -- and the
    age of the last update at the cut (0-100 ms of drag-blind propagation) moves the outcome by
    ~10 %. Drawn from the trial seed (a stream apart from draw_errors'), so it is deterministic."""
    return float(np.random.default_rng([seed, 1]).uniform(0.0, period))


def build(
    c: Campaign, ideal_too: bool = False, trials: list[Trial] | None = None
) -> tuple[sim.Batch, list[Trial]]:
    """A prepared batch (steady flight at each trial's start) and its rows: ``trials`` (default:
    every trial of the campaign), trial ``trials[j]`` on row j."""
    if trials is None:
        trials = trials_of(c, ideal_too)
    b = sim.new_batch(len(trials), seeds=np.array([t.seed for t in trials], dtype=np.int64))
    lk = c.link
    vehicle_of: dict[int, Vehicle] = {}  # each case's error model
    fw_of: dict[tuple[int, str], dict] = {}  # the firmware fields of a case and profile
    for i, t in enumerate(trials):
        case = c.case[t.case_index]
        if t.case_index not in vehicle_of:
            vehicle_of[t.case_index] = c.vehicle_of(case)
        v = vehicle_of[t.case_index] if t.variant == "model" else IDEAL_VEHICLE
        key = (t.case_index, t.profile)
        if key not in fw_of:
            fw_of[key] = firmware_fields(c.firmware_of(case), t.profile)
        fw_fields = fw_of[key]
        # the live vehicle process fills it alike
        set_plant(b.pp[i], v, t.gyro_bias, t.gamma, t.accel_bias)
        set_noise(b.mp[i], v)
        op = b.op[i]
        set_feedforward(op, v)
        op["update_period"] = 1.0 / lk.update_rate_hz
        b.ob[i]["t_next_update"] = update_phase(t.seed, 1.0 / lk.update_rate_hz)
        fp = b.fp[i]
        for key, value in fw_fields.items():
            fp[key] = value
        for link, name in ((b.link_cmd, "cmd"), (b.link_data, "data"), (b.link_mocap, "mocap")):
            link[i]["delay"] = getattr(lk, f"{name}_delay")
            link[i]["jitter"] = getattr(lk, f"{name}_jitter")
            link[i]["loss"] = getattr(lk, f"{name}_loss")
        mi = b.mission[i]
        mi["kind"] = LINE
        mi["p0"] = (c.start_x(case), 0.0, c.start_z(case))
        mi["v"] = (case.initial_speed, 0.0, case.initial_climb)
        for key, value in fault_fields(c, case).items():
            b.sim[i][key] = value
    b.pp["nets"] = c.nets
    if not c.nets:  # open space: the ground station keeps no arena volume either
        b.gp["arena_half"] = math.inf
        b.gp["arena_height"] = math.inf
    sim.prepare(b)
    learning_flight(b, c)
    return b, trials


LEARNING_FLIGHT = 20.0  # s of flight under motion capture before a trial, for the learner
LEARNING_CIRCLE = (2.0, 1.5)  # radius (m) and speed (m/s) of that flight


def learning_flight(b: sim.Batch, c: Campaign) -> None:
    """What a learning vehicle knows when its trial starts: the same vehicle (plant, errors,
    firmware, links) first flies LEARNING_FLIGHT s of circles under motion capture, no fault, and
    its learner keeps what it identified (vehicle.firmware.LEARNT), as a live vehicle keeps it
    from its earlier flights. A circle flown at a fixed heading sweeps the body-frame airspeed
    through +-1.5 m/s on both axes: the drag and the speed terms are excited, not only the
    biases."""
    rows = np.flatnonzero(b.fp["learning"])
    if not len(rows):
        return
    lf = sim.new_batch(len(rows), seeds=b.ps["rng"][rows].astype(np.int64) & 0x7FFFFFFF)
    for name in ("pp", "fp", "mp", "op", "link_cmd", "link_data", "link_mocap"):
        getattr(lf, name)[:] = getattr(b, name)[rows]
    r, speed = LEARNING_CIRCLE
    lf.mission["kind"] = CIRCLE
    lf.mission["p0"] = np.column_stack(
        [np.zeros(len(rows)), np.zeros(len(rows)), b.mission["p0"][rows, 2]]
    )
    lf.mission["a"][:, 0] = r
    lf.mission["a"][:, 1] = speed
    lf.pp["nets"] = False
    lf.gp["arena_half"] = math.inf
    lf.gp["arena_height"] = math.inf
    sim.prepare(lf)
    # on the circle at its start: at (r, 0), moving along +y
    lf.ps["pos"][:, 0] += r
    lf.ps["vel"][:, 1] = speed
    lf.ob["pos"][:, 0] += r
    lf.ob["vel"][:, 1] = speed
    sim.run(lf, LEARNING_FLIGHT)
    for name in LEARNT:
        b.fw[name][rows] = lf.fw[name]


def simulate(
    b: sim.Batch,
    duration: float,
    progress: Callable[[float], None] | None = None,
    chunk: float = CHUNK,
    rec_every: int = REC_EVERY,
) -> np.ndarray:
    """Step the batch to ``duration`` in chunks of ``chunk`` s; return the 100 Hz recording.

    The result does not depend on ``chunk``: each vehicle resumes from its own step index.
    """
    dt = float(b.fp["dt"][0])
    n_steps = int(round(duration / dt))
    b.gp["t_end"] = duration
    rec = sim.recording(b, duration, rec_every)
    per_call = max(1, int(round(chunk / dt)))
    k = 0
    while k < n_steps:
        k = min(n_steps, k + per_call)
        sim.advance(b, k, rec_every, rec)
        if progress is not None:
            progress(k / n_steps)
        if bool(sim.over(b).all()):
            break
    if progress is not None:
        progress(1.0)
    return rec


def run(
    c: Campaign,
    ideal_too: bool = False,
    progress: Callable[[float], None] | None = None,
    record: bool = False,
) -> Result:
    """Fly the campaign. ``record``: also keep the states at RECORD_EVERY (200 Hz) for the flight
    recorder (Result.flight); the metrics still read the 100 Hz rows, every second of them."""
    b, trials = build(c, ideal_too or c.ideal_too)
    t0 = time.perf_counter()
    every = RECORD_EVERY if record else REC_EVERY
    rec = simulate(b, c.duration, progress, rec_every=every)
    flight = rec if record else None
    if record:
        rec = np.ascontiguousarray(rec[:, :: REC_EVERY // RECORD_EVERY])
    return Result(c, trials, b, rec, REC_EVERY, time.perf_counter() - t0, flight)
