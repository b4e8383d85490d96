"""The ground station's stage machine: what it does with each vehicle, as records and one kernel.

The same compiled rules run in the lockstep simulator (every step, inside its batch kernel), in
the live ground station (`arena offboard`) and in a live campaign, so the ground station is
written once, as the vehicle's firmware is:

=========  =======================================================================================
stage      the ground station ...
=========  =======================================================================================
WAIT       waits for the vehicle: heard, seen by mocap, idle after its power-on calibration
TAKEOFF    climbs it vertically to the flight height
TRANSIT    (trial) flies it to the start of its line
HOLD       (trial) holds it there until the trial is released
MISSION    flies its mission: hover, circle or shuttle about its pad, or a trial's line
LANDING    lands it with the regular controller (Sec. III: its data channel is silent)
LANDED     motors to idle on the floor, still under offboard control
GROUNDED   stops commanding it; takes it off again once it is heard, seen and on the floor with
           its motors idle or off (its entry gate may have cut them while the data link was down)
DONE       (trial) the trial is over: no more commands
LOST       lost control: commands with the mocap-ok flag down, so its fail-safe takes over at once
           (Sec. IV-C), until the fail-safe has landed it or cut its motors
DOWN       stops commanding it; it stays down until it is powered on again (it reports its power-on
           calibration), then WAIT
=========  =======================================================================================

A vehicle not heard for ``data_silence`` s has lost its data channel: it is landed with the
regular controller, since the fail-safe could no longer rely on fresh onboard estimates (Sec. III).
When its data link is back it takes off again, whether it idles or its own entry gate cut its
motors on the floor meanwhile (its last update grew older than 2 s).

A vehicle under offboard control that mocap sees outside the arena volume (closer than
``net_clearance`` to a net or the ceiling: a vehicle caught by a net is outside it), or moving
faster than its task ever asks plus ``speed_margin``, has lost control (LOST): the regular
controller evidently does not hold it, so the fail-safe takes over. A vehicle its own fail-safe
already flies is not judged so: a fall after its entry gate cut the motors is the fail-safe's
doing, and it takes off again from the floor like any emergency landing. No vehicle is taken
off, or taken over in flight, outside the volume.

A vehicle met already flying (a restarted ground station) is taken over where it is. After an
emergency landing, once mocap sees it again, it takes off again. A trial (task TRIAL) flies one
line and ends ``t_after`` s after it came to rest on the floor after its fault, or at ``t_end``.

What the station knows of a vehicle comes in through three fields its caller keeps up to date:
``t_heard`` (the last time it heard the vehicle over the data channel), ``phase`` and
``calibrating`` (as the vehicle last reported them); mocap comes from the offboard estimator.
"""

from __future__ import annotations

import math

from arena import estimator as est
from arena import missions, offboard
from vehicle.jit import jit
from vehicle.phases import (
    CRASH_LANDING,
    EMERGENCY_HOVER,
    IDLE,
    MOTORS_OFF,
    OFFBOARD,
    SOFT_LANDING,
)
from vehicle.records import Field, RecordSpec

WAIT, TAKEOFF, TRANSIT, HOLD, MISSION, LANDING, LANDED, GROUNDED, DONE, LOST, DOWN = range(11)
STAGES = (
    "wait",
    "takeoff",
    "transit",
    "hold",
    "mission",
    "landing",
    "landed",
    "grounded",
    "done",
    "lost",
    "down",
)

HOVER, CIRCLE, SHUTTLE, TRIAL = range(4)
TASKS = ("hover", "circle", "line", "trial")
"""What a vehicle flies in its MISSION stage (``line``: a shuttle between two waypoints)."""

NO_PHASE = -1  # the vehicle has not reported its phase yet
HELD = 1e12  # a line mission's start time while it is held at its first point
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

GROUND_PARAMS = RecordSpec(
    "ground_params",
    [
        Field("task", HOVER, "i8", doc="HOVER | CIRCLE | SHUTTLE | TRIAL"),
        Field("height", 1.0, doc="flight height, m"),
        Field("speed", 1.0, doc="m/s along circles and shuttle lines"),
        Field("radius", 0.6, doc="circle radius, m"),
        Field("length", 1.0, doc="shuttle line length, m"),
        Field("takeoff_speed", 0.6, doc="m/s, vertical"),
        Field("land_speed", 0.5, doc="m/s, vertical"),
        Field("transit_speed", 1.5, doc="m/s, pad -> a trial's line"),
        Field("data_silence", 0.5, doc="s not heard: data channel lost, land (Sec. III)"),
        Field("retakeoff", True, "?", doc="take off again after an emergency landing"),
        Field("cmd_phase", 0.0, doc="this vehicle's slot in the command period, s"),
        Field("start", 0.0, shape=(3,), doc="TRIAL: where its line starts, m"),
        Field("velocity", 0.0, shape=(3,), doc="TRIAL: the line's velocity, m/s"),
        Field("t_after", 1.0, doc="TRIAL: s at rest after the fault before it ends"),
        Field("t_end", math.inf, doc="TRIAL: it ends at this trial time at the latest, s"),
        Field("arena_half", 5.0, doc="the nets hang at |x|, |y| = this, m (vehicle.plant)"),
        Field("arena_height", 10.0, doc="the ceiling, m"),
        Field("net_clearance", 0.1, doc="m: the arena volume ends this short of nets and ceiling"),
        Field("speed_margin", 4.0, doc="m/s above the fastest its task asks: lost control"),
    ],
)

GROUND_STATE = RecordSpec(
    "ground_state",
    [
        Field("stage", WAIT, "i8"),
        Field("t_stage", 0.0, doc="when the stage began, s"),
        Field("t_leg", 0.0, doc="duration of the current takeoff or transit leg, s"),
        Field("home", 0.0, shape=(2,), doc="the pad its missions fly about, m"),
        Field("has_home", False, "?"),
        Field("t_heard", -math.inf, doc="last time the vehicle was heard (data channel), s"),
        Field("phase", NO_PHASE, "i8", doc="its phase as last reported"),
        Field("calibrating", False, "?", doc="it reported its power-on calibration running"),
        Field("landings", 0, "i8", doc="data-channel landings ordered"),
        Field("losses", 0, "i8", doc="times it was found out of control (LOST)"),
        Field("t_rest", math.nan, doc="TRIAL: since when it rests on the floor, s"),
    ],
)


@jit
def commanding(stage: int) -> bool:
    """The stages in which the vehicle is commanded: TAKEOFF through LANDED, and LOST."""
    return TAKEOFF <= stage <= LANDED or stage == LOST


@jit
def command(gs, ob, op, mi, t: float, cmd) -> bool:
    """The command due now for a commanded vehicle (arena.offboard.command_due, ~60 Hz): fills
    cmd = (c, p, q, r, mocap_ok) and returns True; on the floor (LANDED) the motors idle; LOST:
    the mocap-ok flag is down, so the firmware flies on its fail-safe (Sec. IV-C)."""
    if not commanding(gs.stage) or not offboard.command_due(ob, op, mi, t, cmd):
        return False
    if gs.stage == LANDED or gs.stage == LOST:
        for j in range(4):
            cmd[j] = 0.0
    if gs.stage == LOST:
        cmd[4] = 0.0
    return True


@jit
def asked_speed(gp, mi) -> float:
    """The fastest the vehicle's task ever asks it to move, m/s: its climb, its descent, the
    speed of its mission (a trial: its transit and its line), and that of the reference it flies
    now."""
    v = max(gp.takeoff_speed, gp.land_speed)
    if gp.task == CIRCLE or gp.task == SHUTTLE:
        v = max(v, gp.speed)
    elif gp.task == TRIAL:
        w = gp.velocity
        v = max(v, gp.transit_speed, math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    if mi.kind == missions.LINE:
        v = max(v, math.sqrt(mi.v[0] * mi.v[0] + mi.v[1] * mi.v[1] + mi.v[2] * mi.v[2]))
    elif mi.kind == missions.CIRCLE or mi.kind == missions.WAYPOINTS:
        v = max(v, abs(mi.a[1]))
    return v


@jit
def inside(gp, ob) -> bool:
    """The vehicle's estimated position lies in the arena volume, ``net_clearance`` short of the
    nets and the ceiling."""
    lim = gp.arena_half - gp.net_clearance
    return (
        abs(ob.pos[0]) < lim
        and abs(ob.pos[1]) < lim
        and ob.pos[2] < gp.arena_height - gp.net_clearance
    )


@jit
def lost_control(gp, ob, mi) -> bool:
    """Outside the arena volume, or faster than its task ever asks plus ``speed_margin``."""
    if not inside(gp, ob):
        return True
    # |v| <= sqrt(3) max |v_i| and the task asks at least its climb or descent: a vehicle slower
    # than that bound is within the margin, decided without the square roots
    w = max(abs(ob.vel[0]), abs(ob.vel[1]), abs(ob.vel[2]))
    if SQRT3_UP * w <= max(gp.takeoff_speed, gp.land_speed) + gp.speed_margin:
        return False
    v = math.sqrt(ob.vel[0] ** 2 + ob.vel[1] ** 2 + ob.vel[2] ** 2)
    return v > asked_speed(gp, mi) + gp.speed_margin


SQRT3_UP = math.sqrt(3.0) * (1.0 + 1e-12)  # above sqrt(3) by more than the rounding of |v|


@jit
def _lose(gs, ob, t: float) -> None:
    """Lost control: the flagged command goes out at once (arena.offboard.command_due)."""
    ob.t_next_ctrl = t
    gs.losses += 1
    _set(gs, LOST, t)


@jit
def _flying(phase: int) -> bool:
    return (
        phase == OFFBOARD
        or phase == EMERGENCY_HOVER
        or phase == CRASH_LANDING
        or phase == SOFT_LANDING
    )


@jit
def _set(gs, stage: int, t: float) -> None:
    gs.stage = stage
    gs.t_stage = t


@jit
def _line(mi, x: float, y: float, z: float, vx: float, vy: float, vz: float, t: float) -> None:
    mi.kind = missions.LINE
    mi.p0[0] = x
    mi.p0[1] = y
    mi.p0[2] = z
    mi.v[0] = vx
    mi.v[1] = vy
    mi.v[2] = vz
    mi.t_start = t
    mi.yaw = 0.0


@jit
def stagger(gp, ob, op, t: float) -> None:
    """Start the vehicle's 60 Hz commands on its own slot of the period (``cmd_phase``), so the
    vehicles of one process, taking off in the same tick, do not send their commands in bursts."""
    ob.t_next_ctrl = t + (gp.cmd_phase - t) % op.period


def cmd_phase(index: int, period: float) -> float:
    """The command slot of the index-th vehicle: golden-ratio spacing, even for any number."""
    return ((index * GOLDEN) % 1.0) * period


@jit
def take_off(gs, gp, ob, op, mi, t: float) -> None:
    """A vertical climb from where the vehicle is to the flight height, on its own command slot."""
    if gs.stage == WAIT and not gs.has_home:
        gs.home[0] = ob.pos[0]
        gs.home[1] = ob.pos[1]
        gs.has_home = True
    z0 = max(0.0, ob.pos[2])
    _line(mi, ob.pos[0], ob.pos[1], z0, 0.0, 0.0, gp.takeoff_speed, t)
    for j in range(3):
        ob.integral[j] = 0.0
    stagger(gp, ob, op, t)
    gs.t_leg = (gp.height - z0) / gp.takeoff_speed
    _set(gs, TAKEOFF, t)


@jit
def _mission(gs, gp, mi, t: float) -> None:
    """The task about the vehicle's home at the flight height."""
    hx, hy = gs.home[0], gs.home[1]
    mi.t_start = t
    for j in range(3):
        mi.v[j] = 0.0
    if gp.task == CIRCLE:
        mi.kind = missions.CIRCLE
        mi.p0[0] = hx - gp.radius  # the circle passes through home
        mi.p0[1] = hy
        mi.p0[2] = gp.height
        mi.a[0] = gp.radius
        mi.a[1] = gp.speed
    elif gp.task == SHUTTLE:
        mi.kind = missions.WAYPOINTS
        for j in range(mi.wp.shape[0]):
            for c in range(3):
                mi.wp[j, c] = 0.0
        mi.wp[0, 0] = hx - 0.5 * gp.length  # centred on home, along x
        mi.wp[0, 1] = hy
        mi.wp[0, 2] = gp.height
        mi.wp[1, 0] = hx + 0.5 * gp.length
        mi.wp[1, 1] = hy
        mi.wp[1, 2] = gp.height
        mi.n_wp = 2
        mi.a[0] = 0.0
        mi.a[1] = gp.speed
    else:
        mi.kind = missions.HOVER
        mi.p0[0] = hx
        mi.p0[1] = hy
        mi.p0[2] = gp.height
    _set(gs, MISSION, t)


@jit
def _transit(gs, gp, mi, t: float) -> None:
    """From the top of the climb to the start of the trial's line."""
    ax, ay, az = mi.p0[0], mi.p0[1], gp.height
    dx, dy, dz = gp.start[0] - ax, gp.start[1] - ay, gp.start[2] - az
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    k = gp.transit_speed / dist if dist > 1e-6 else 0.0
    _line(mi, ax, ay, az, dx * k, dy * k, dz * k, t)
    gs.t_leg = dist / gp.transit_speed
    _set(gs, TRANSIT, t)


@jit
def _hold(gs, gp, mi, t: float) -> None:
    """At the start of the trial's line, moving with it once released (:func:`release`)."""
    s, v = gp.start, gp.velocity
    _line(mi, s[0], s[1], s[2], v[0], v[1], v[2], HELD)
    _set(gs, HOLD, t)


@jit
def _land(gs, gp, ob, mi, t: float) -> None:
    missions.land(mi, ob.pos[0], ob.pos[1], ob.pos[2], t, gp.land_speed)
    gs.landings += 1
    _set(gs, LANDING, t)


@jit
def supervise(gs, gp, ob, op, mi, t: float) -> None:
    """One pass of the rules for one vehicle at ground-station time t."""
    st = gs.stage
    if st == DONE:
        return
    heard = t - gs.t_heard < gp.data_silence
    seen = est.mocap_ok(ob, op, t)
    z = ob.pos[2]
    ph = gs.phase
    el = t - gs.t_stage
    ops = gp.task != TRIAL
    if seen and ph == OFFBOARD and commanding(st) and st != LOST and lost_control(gp, ob, mi):
        _lose(gs, ob, t)  # the regular controller does not hold it: the fail-safe takes over
        return
    if st == WAIT:
        # idle, or its entry gate cut the motors on the floor while we were away (a router
        # restart): the firmware hands control back from either
        resting = ph == IDLE or at_rest(z < 0.15, ph)
        if heard and seen and resting and not gs.calibrating and inside(gp, ob):
            take_off(gs, gp, ob, op, mi, t)
        elif ops and heard and seen and gs.has_home and z > 0.3 and _flying(ph):
            if lost_control(gp, ob, mi):
                return  # not taken over out of the volume, or racing
            # met flying (our restart, a router restart): take it over where it is, the
            # estimator has re-converged
            for j in range(3):
                ob.integral[j] = 0.0
            stagger(gp, ob, op, t)
            _mission(gs, gp, mi, t)
    elif st == TAKEOFF or st == TRANSIT or st == HOLD or st == MISSION:
        if not heard:
            _land(gs, gp, ob, mi, t)  # Sec. III: data channel lost -> land normally
        elif st == TAKEOFF and el >= gs.t_leg:
            if ops:
                _mission(gs, gp, mi, t)
            else:
                _transit(gs, gp, mi, t)
        elif st == TRANSIT and el >= gs.t_leg:
            _hold(gs, gp, mi, t)
        elif (
            ops
            and gp.retakeoff
            and (st == TAKEOFF or st == MISSION)
            and seen
            and (ph == IDLE or ph == MOTORS_OFF)
            and z < 0.15
            and el > 1.0
            and inside(gp, ob)
        ):
            take_off(gs, gp, ob, op, mi, t)  # an emergency landing ended on the floor
    elif st == LANDING:
        if ops and (z < 0.02 or el > (z + 1.0) / gp.land_speed + 5.0):
            _set(gs, LANDED, t)
    elif st == LANDED:
        if el > 0.5:
            _set(gs, GROUNDED, t)  # stop commanding: the vehicle idles
    elif st == GROUNDED:
        # its data link is back: fly it again, whether it idles or its entry gate cut its motors
        # while no update came (gate_update_age); the firmware hands control back from either
        if heard and seen and (ph == IDLE or ph == MOTORS_OFF) and z < 0.15 and el > 1.0:
            if inside(gp, ob):
                take_off(gs, gp, ob, op, mi, t)
    elif st == LOST:
        if ph == IDLE or ph == MOTORS_OFF:
            _set(gs, DOWN, t)  # the fail-safe landed it, or its gate cut the motors
    elif st == DOWN:
        if gs.calibrating:
            _set(gs, WAIT, t)  # powered on again: start from scratch


@jit
def release(gs, mi, t_start: float, t: float) -> None:
    """At time t, start a held trial's line at t_start (both ground-station time)."""
    if gs.stage != HOLD:
        return  # lost meanwhile: it stays with its fail-safe
    mi.t_start = t_start
    _set(gs, MISSION, t)


@jit
def at_rest(on_floor: bool, phase: int) -> bool:
    """Landed and at rest: on the floor with the motors idle or off."""
    return on_floor and (phase == IDLE or phase == MOTORS_OFF)


@jit
def trial_end(gs, gp, resting: bool, onset: bool, tau: float, dt: float) -> bool:
    """After trial time tau (one step of dt): end the trial (stage DONE) once it has rested on
    the floor ``t_after`` s after its fault's onset, or at ``t_end``. True when it ended."""
    if gs.stage == DONE:
        return True
    if onset:
        if resting and math.isnan(gs.t_rest):
            gs.t_rest = tau
        if not resting:
            gs.t_rest = math.nan
    over = tau + dt >= gp.t_end
    if onset and not math.isnan(gs.t_rest) and tau - gs.t_rest >= gp.t_after:
        over = True
    if over:
        _set(gs, DONE, tau)
    return over


AT_TIME, X_CROSSES = 0, 1
TRIGGERS = ("time", "x_crosses")


@jit
def fault_due(trigger: int, value: float, not_before: float, tau: float, x: float) -> bool:
    """A trial's fault starts at trial time ``value`` (AT_TIME) or when x reaches ``value``
    (X_CROSSES), not before ``not_before``."""
    if tau < not_before:
        return False
    if trigger == AT_TIME:
        return tau >= value
    return x >= value
