"""A campaign against the live fleet: `arena campaign run FILE --backend zenoh [--connect EP]`.

The SAME campaign file as the lockstep simulator, flown by real vehicle processes over Zenoh in
real time, with the faults injected over Zenoh (:mod:`arena.faults`), and the same per-trial
metrics (:func:`arena.campaign.metrics.record_row`, the recorded-array twin of ``trial_row``)
written to the same trials.csv / summary.json (``"backend": "zenoh"``, plus a ``"live"`` block).

Processes
    Spawned mode (default): a router on a free loopback port, the mocap service, and per batch
    one vehicle process hosting the batch's K vehicles. With ``--connect EP`` the router is an
    existing one: only our own mocap service and vehicle processes are started, connected to it.
    Every child runs in its own process group (and gets SIGTERM if we die, PR_SET_PDEATHSIG);
    all are stopped (SIGTERM to the group, SIGKILL after a grace) on return, on an exception, on
    Ctrl-C and on SIGTERM.

Arena name and ids
    Everything happens in a private arena ``campaign-<6 hex>`` (key prefix), vehicle ids
    ``c<batch>v<nn>``. A separate arena is required with ``--connect``: the existing ground
    station (`arena offboard`, arena.ground) adopts every vehicle whose liveliness token or
    telemetry appears under *its* arena (``alive/vehicle/*``, ``vehicle/*/telemetry``), so in the
    fleet's arena it would command our vehicles too, and a global ``mocap-outage`` would hit the
    whole fleet. In our own arena nobody else commands them, faults touch only our vehicles, and
    the existing mocap service does not see them, so we bring our own. (The dashboard of the
    fleet's arena does not show them either.)

Ground station
    The offboard controller runs in this process: :class:`arena.ground.Ground` holds the
    offboard records (estimator + controller + missions, the very compiled functions of the
    simulator), and this module's loop replaces `arena offboard`'s stage machine with the
    campaign's: wait for the power-on calibration, take off vertically, fly to the trial's run-up
    start, hold, then all vehicles of the batch start their line missions together. No new Zenoh
    API is needed. Commands go through :class:`channels.transport.LinkedPublisher` with the
    campaign's [link] cmd / data delay, jitter and loss (less ``LIVE_LATENCY``, what the real
    path already costs), and mocap frames are used ``mocap_delay`` after their capture time, so
    the state updates are about as old as the firmware's N = 21 steps assume.

Mission (Sec. V-A, as arena.campaign.runner)
    Trial clock 0 is the moment the line reference passes the simulator's start point
    ``x0 = at - v * lead_time`` at the campaign height. The simulator starts in steady flight
    there; live, the reference starts moving ``RUNUP`` s earlier (clipped to stay inside the
    nets), so the vehicle has converged to the line speed by trial time 0: the run-up flies
    without the position integral (its ~4 s mode would still lag the line) and the integral
    starts from zero at trial time 0, as in the simulator's steady flight. Trials fly parallel
    lines along +x spaced ``LANE_SPACING`` m in y; every position is recorded relative to its own
    line (y - y_line), so trials.csv means what it means for the simulator. Up to
    ``MAX_PARALLEL`` trials fly at once (a batch: consecutive trials of the layout, any cases).

Faults (arena.faults kinds)
    mocap_outage / occlusion -> ``occlude <vid>`` (for that vehicle the same effect: no frames,
    state updates stop, the mocap-ok flag drops), or one global ``mocap-outage`` when every trial
    of the batch has a mocap fault with the same time trigger and duration; command_loss ->
    ``cmd-cut <vid>``; data_loss -> ``data-cut <vid>`` (our update publisher and the vehicle's
    telemetry). Durations are the faults' own. x_crosses triggers are detected from the truth
    stream (200 Hz), not before lead_time; a vehicle starting on the line (hover) faults at
    lead_time, as in the simulator. ``corrupt_theta_deg`` / ``corrupt_speed`` cannot be applied
    live (no API writes the onboard estimate) and are refused with a one-line error.
    The onset (t_onset) is when the fault took effect: for mocap faults the capture time of the
    first missing frame (the mocap service applies faults at its next frame, <= 5 ms after the
    event), for link faults the moment our publisher went down. As in the simulator, the ground
    station lands a vehicle whose telemetry has been silent ``DATA_SILENCE`` s (Sec. III).

Recording and clocks
    Per vehicle: truth (200 Hz: true pose and velocity), telemetry (40 Hz: phase, estimate and the
    last 8 transitions, accumulated) and mocap capture times. The vehicle stamps truth and
    transitions with its own clock; it is mapped to ours (time.monotonic) by the minimum
    receive-minus-send offset over the batch's truth samples (loopback: within ~1 ms). The run of
    a trial stops, as in the simulator, ``T_AFTER`` s after it came to rest on the floor (idle or
    motors off) or at the campaign's duration.

Disturbed trials
    The host, not the fail-safe, can decide a trial: on a loaded 2-core machine a vehicle process
    that falls > 50 ms behind meets the command timeout in its catch-up burst, a stalled mocap
    service trips the mocap-lost flag. A trial that left offboard control before its fault, or
    whose mocap gap did not last the fault's duration, or whose vehicle process ran more than
    ``LATE_AT_ONSET`` steps late around the onset, is flown again (``RETRIES``); summary.json
    lists the retries (``live.retried``) and what is still disturbed (``live.still_disturbed``),
    with per-vehicle late steps (also around the onset) and truth latency. The ground loop runs
    with the garbage collector off, and the offboard's mocap timeout is 50 ms, as `arena offboard`
    (the simulator's 20 ms trips on every scheduling hiccup): agreement() expects the +30 ms in
    time_offboard and time_to_floor.

The vehicle model
    Each live vehicle flies its trial's error model: the campaign's [vehicle] (or the ideal
    vehicle for an ``ideal`` trial), with the very gyro bias and thrust factors the simulator
    draws for that trial's seed (runner.trials_of), handed to the vehicle process per vehicle
    (vehicle.process.run's ``errors``) and mapped onto PLANT_PARAMS by the simulator's own
    arena.errormodel.set_plant; trials.csv reports those draws. The gyro noise is the same
    density but another realisation (the vehicle process seeds its streams by vehicle id). The
    drawn bias is the residual of the power-on calibration, so the live gyro takes it once that
    calibration is over. The ground station feeds the trial's drag forward
    (Vehicle.feedforward(), as the simulator). The [firmware] parameters are passed through
    (``firmware_params``), with the stationary-hover gyro recalibration off (the line-up hover
    would recalibrate, the simulator's trials never do). The mocap service measures with the
    campaign [vehicle]'s mocap noise (``mocap_noise``, passed as `arena mocap --model`); it is
    one service for all trials, so ``ideal`` twins (exact mocap in the simulator) are flown with
    a warning when that noise is not zero.
    With ``--connect`` the campaign still flies its own vehicle processes (above), with this
    model; the existing fleet's vehicles, and whatever model they were started with, take no
    part.
"""

from __future__ import annotations

import collections
import gc
import json
import math
import os
import re
import secrets
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from arena.campaign.runner import Trial, trials_of
from arena.campaign.spec import IDEAL_VEHICLE, Campaign, Vehicle


def mocap_noise(c: Campaign) -> tuple[float, float]:
    """(m, deg): what the campaign's live mocap service measures with, its [vehicle]'s noise."""
    return c.vehicle.mocap_pos_noise, c.vehicle.mocap_att_noise_deg


RUNUP = 2.0  # s of line flight before trial time 0 (the simulator starts in steady flight)
X_LIMIT = 4.5  # m: the run-up starts inside this
TAKEOFF_SPEED = 1.0  # m/s, vertical
TRANSIT_SPEED = 1.5  # m/s, pad -> run-up start
SETTLE = 1.5  # s of hold at the run-up start before the batch starts
LANE_SPACING = 1.0  # m between parallel lines (y)
MAX_PARALLEL = 8  # trials flown at once
T_AFTER = 1.0  # s of rest after the landing before the run stops (arena.sim t_after)
DATA_SILENCE = 0.5  # s of telemetry silence before the ground lands a vehicle (sim data_silence)
LOOP_PERIOD = 0.002  # s, the ground loop
LIVE_LATENCY = 0.002  # s the real path already adds to a command / update (loop + transport)
# s, the offboard's mocap-lost timeout. The simulator's is 20 ms (OFFBOARD_PARAMS: 4 frames);
# live, a descheduled mocap service or router on a shared 2-core host stalls that long every few
# seconds and the whole batch enters a spurious emergency, so 50 ms, as `arena offboard`
# (arena.ground.MissionSpec). The fail-safe then starts SIM_DETECTION_LAG s later than in the
# simulator: agreement() expects that offset in time_offboard and time_to_floor.
MOCAP_TIMEOUT = 0.05
SIM_MOCAP_TIMEOUT = 0.02  # arena.offboard OFFBOARD_PARAMS.mocap_timeout, what the simulator uses
SIM_DETECTION_LAG = MOCAP_TIMEOUT - SIM_MOCAP_TIMEOUT
READY_TIMEOUT = 60.0  # s for a batch's vehicles to start, calibrate, take off and line up
LINGER = 0.3  # s after the last run stopped, for the last telemetry
FRAME_PERIOD = 1.0 / 200.0
ONSET_WINDOW = 0.25  # s either side of the onset for the late-step count
# more late steps than this around the onset: the handover met a vehicle loop catching up in
# bursts (commands and updates bunched); measured, such runs give the outliers (a 1 m/s vehicle
# climbing 0.1-0.3 m in the hover), runs with 0-3 late steps there agree with the simulator
LATE_AT_ONSET = 8
RETRIES = 2  # a trial the host disturbed is flown again this many times at most

WAIT, TAKEOFF, TRANSIT, HOLD, RUN, DONE = range(6)


class LiveError(RuntimeError):
    """The live fleet could not fly the campaign (a process died, a vehicle never lined up)."""


# --------------------------------------------------------------------------------- processes


class Processes:
    """Children in their own process groups; :meth:`close` stops every one of them."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.children: list = []
        self.stopped: set[str] = set()

    def start(self, name: str, argv: list[str]):
        from arena import launcher

        log = open(self.logdir / f"{name}.log", "ab")
        try:
            child = launcher.spawn(launcher.Child(name, argv), stdout=log, stderr=log)
        finally:
            log.close()
        self.children.append(child)
        return child

    def stop(self, child) -> None:
        from arena import launcher

        self.stopped.add(child.name)
        if child.proc is not None:
            launcher.stop_group(child.proc, grace=3.0)

    def close(self) -> None:
        for child in reversed(self.children):
            self.stop(child)

    def pids(self) -> list[int]:
        return [c.proc.pid for c in self.children if c.proc is not None]

    def dead(self) -> list[str]:
        """Children that exited although we did not stop them."""
        return [
            c.name
            for c in self.children
            if c.proc is not None and c.proc.poll() is not None and c.name not in self.stopped
        ]

    def log(self, name: str) -> str:
        try:
            return (self.logdir / f"{name}.log").read_text(errors="replace")[-2000:]
        except OSError:
            return ""


def trial_vehicle(c: Campaign, t: Trial) -> Vehicle:
    """The error model trial t flies: the campaign's [vehicle], or the ideal one (runner.build)."""
    return c.vehicle if t.variant == "model" else IDEAL_VEHICLE


def vehicle_errors(c: Campaign, slots: list) -> list[dict]:
    """Per vehicle of a batch: its trial's model and drawn errors, as JSON for vehicle_main."""
    from vehicle.config import to_builtins

    return [
        {
            "model": to_builtins(trial_vehicle(c, s.trial)),
            "gyro_bias": list(s.trial.gyro_bias),
            "gamma": list(s.trial.gamma),
        }
        for s in slots
    ]


def vehicle_main() -> None:
    """Child entry point: ``python -c '...vehicle_main()' JSON`` runs vehicle.process.run with
    the campaign's firmware parameters and each vehicle's trial errors (the `arena vehicle` CLI
    exposes --cmd-timeout and one --model for all its vehicles, drawn per vehicle id, not per
    trial seed)."""
    import msgspec

    from arena import vehicle_process
    from vehicle.errormodel import ErrorDraw

    a = json.loads(sys.argv[1])
    draws = [
        ErrorDraw(
            msgspec.convert(e["model"], Vehicle), np.array(e["gyro_bias"]), np.array(e["gamma"])
        )
        for e in a["errors"]
    ]
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(
        vehicle_process.run(
            a["ids"],
            a["connect"],
            a["arena"],
            firmware_params=a["firmware_params"],
            draws=draws,
        )
    )


def firmware_params(c: Campaign) -> dict[str, float]:
    """The campaign's [firmware] as FIRMWARE_PARAMS overrides (as arena.campaign.runner.build)."""
    from vehicle.config import firmware_fields

    return {
        **firmware_fields(c.firmware),
        # the simulator's trials never hold a still hover long enough to recalibrate the gyros
        # (Sec. V-B); the live line-up does, and a calibration over the settling (or the run-up)
        # leaves a bias estimate that tilts the emergency hover
        "auto_calibrate": False,
    }


def check_campaign(c: Campaign) -> list[str]:
    """Refuse what cannot be flown live (UsageError); return warnings for what is approximated."""
    from channels.args import UsageError

    for i, case in enumerate(c.case):
        f = case.fault
        if f is not None and (f.corrupt_theta_deg != 0.0 or f.corrupt_speed != 0.0):
            raise UsageError(
                f"case {case.name!r} ($.case[{i}].fault): corrupt_theta_deg / corrupt_speed "
                "cannot be applied to a live vehicle (no API writes its onboard estimate); "
                "use --backend sim"
            )
    notes = []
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


# ------------------------------------------------------------------------------------ a batch


@dataclass
class Slot:
    """One trial flown by one live vehicle."""

    trial: Trial
    vid: str
    lane_y: float
    start_x: float  # the simulator's start point x0
    runup: float  # s of reference motion before trial time 0
    stage: int = WAIT
    t_stage: float = 0.0  # ground clock
    t_leg: float = 0.0  # duration of the current leg, s
    pad: tuple = (0.0, 0.0)
    t_hold: float = math.nan  # monotonic
    track: Any = None
    cmd_pub: Any = None
    upd_pub: Any = None
    t_inject: float = math.nan  # monotonic
    fault_id: str = ""
    landing_ordered: bool = False
    rest_since: float = math.nan
    tau_stop: float = math.nan  # trial clock
    t_tel_rx: float = -math.inf
    phase: str = ""
    last_x: float = -math.inf
    ki: Any = None  # the integral gains, while the run-up flies without them
    steps: int = 0  # the vehicle process's step counters (telemetry)
    late: int = 0
    late0: int = 0
    late_at_onset: int = 0  # late steps of the vehicle process within ONSET_WINDOW of the onset
    latency_ms: tuple = (math.nan, math.nan)  # truth: median, p99 above the fastest nearby
    truth: list = field(default_factory=list)  # (t_veh, recv, x, y, z, qw, qx, qy, qz, vx, vy, vz)
    # (t_veh, recv, phase, x, y, z, vx, vy, vz, phi, theta, late_steps of the process)
    tel: list = field(default_factory=list)
    trans: dict = field(default_factory=dict)  # (t, src, dst, reason) -> None, vehicle clock
    poses: list = field(default_factory=list)  # capture times (monotonic, the mocap's clock)
    pose_x: list = field(default_factory=list)  # measured x (for the timing diagnostics)


@dataclass
class Batch:
    index: int
    slots: list[Slot]
    T0: float = math.nan  # monotonic time of trial clock 0
    global_outage: bool = False


def lanes(k: int) -> list[float]:
    spacing = LANE_SPACING if k <= 9 else 8.0 / (k - 1)
    return [spacing * (j - 0.5 * (k - 1)) for j in range(k)]


def plan_batches(
    c: Campaign, trials: list[Trial], max_parallel: int = MAX_PARALLEL, first: int = 0
) -> list[Batch]:
    out: list[Batch] = []
    for b0 in range(0, len(trials), max_parallel):
        chunk = trials[b0 : b0 + max_parallel]
        ys = lanes(len(chunk))
        slots = []
        for j, t in enumerate(chunk):
            case = c.case[t.case_index]
            x0 = c.start_x(case)
            v = case.initial_speed
            runup = 0.0 if v <= 0.0 else max(0.0, min(RUNUP, (x0 + X_LIMIT) / v))
            vid = f"c{first + len(out):02d}v{j + 1:02d}"
            slots.append(Slot(t, vid, ys[j], x0, runup))
        faults = [c.case[s.trial.case_index].fault for s in slots]
        shared = (
            all(f is not None and f.kind in ("mocap_outage", "occlusion") for f in faults)
            and all(f.kind == "mocap_outage" for f in faults)
            and all(f.trigger == "time" for f in faults)
            and len({(f.at, f.duration) for f in faults}) == 1
        )
        out.append(Batch(first + len(out), slots, global_outage=shared))
    return out


class Fleet:
    """The campaign's side of the live arena: session, subscriptions, ground records."""

    def __init__(self, c: Campaign, session, arena: str, mocap_timeout: float = MOCAP_TIMEOUT):
        import zenoh

        from channels import keys
        from channels.fault_board import FaultBoard

        self.c = c
        self.session = session
        self.arena = arena
        self.mocap_timeout = mocap_timeout
        self.tels = session.declare_subscriber(
            keys.telemetry(arena, "*"), zenoh.handlers.FifoChannel(100_000)
        )
        self.truths = session.declare_subscriber(
            keys.truth(arena, "*"), zenoh.handlers.FifoChannel(200_000)
        )
        self.poses = session.declare_subscriber(
            keys.mocap(arena, "*"), zenoh.handlers.FifoChannel(100_000)
        )
        self.board = FaultBoard(session, arena, serve=False, fetch=False)
        self.max_gap = 0.0  # s, the longest pause of the ground loop (scheduling)

    def close(self) -> None:
        for h in (self.tels, self.truths, self.poses):
            try:
                h.undeclare()
            except Exception:
                pass
        self.board.close()

    # ----------------------------------------------------------------- links
    def _apply_links(self, s: Slot) -> None:
        from channels.link import reset_link, set_link

        lk = self.c.link
        tab = self.board.table
        for ch, pub in (("cmd", s.cmd_pub), ("data", s.upd_pub)):
            if pub is None:
                continue
            st = tab.link_state(s.vid, ch)
            base = getattr(lk, f"{ch}_delay")
            reset_link(pub.link)
            set_link(
                pub.link,
                delay=max(st["delay"], base - LIVE_LATENCY, 0.0),
                jitter=max(st["jitter"], getattr(lk, f"{ch}_jitter")),
                loss=max(st["loss"], getattr(lk, f"{ch}_loss")),
                down=st["down"],
            )

    # ----------------------------------------------------------------- faults
    def _inject(self, b: Batch, s: Slot, now: float) -> None:
        from channels import fault_board

        f = self.c.case[s.trial.case_index].fault
        # a mocap outage of one trial's vehicle is an occlusion: the same effect on that vehicle
        kind = "occlusion" if f.kind == "mocap_outage" else f.kind
        if b.global_outage:
            ev = fault_board.inject(
                self.session, self.arena, "mocap_outage", "", f.duration, source="campaign"
            )
            self.board.table.apply(ev)
            for o in b.slots:
                o.t_inject, o.fault_id = now, ev.id
            return
        ev = fault_board.inject(
            self.session, self.arena, kind, s.vid, f.duration, source="campaign"
        )
        self.board.table.apply(ev)  # our own publishers go down now, not on the echo
        s.t_inject, s.fault_id = now, ev.id
        if kind in ("command_loss", "data_loss"):
            self._apply_links(s)

    def _due(self, s: Slot, tau: float) -> bool:
        c = self.c
        f = c.case[s.trial.case_index].fault
        if f is None or not math.isnan(s.t_inject) or tau < 0.0:
            return False
        if f.trigger == "time":
            return tau >= f.at
        if tau < c.lead_time:
            return False
        return s.start_x >= f.at or s.last_x >= f.at

    # ----------------------------------------------------------------- one batch
    def fly(
        self,
        b: Batch,
        procs: Processes,
        vehicle_child,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        """Fly one batch to its end. The garbage collector is off meanwhile: a full collection
        over the growing recordings stalls the loop for tens of ms, longer than the vehicles'
        50 ms command timeout (every vehicle then enters a spurious emergency)."""
        was = gc.isenabled()
        gc.disable()
        try:
            self._fly(b, procs, vehicle_child, progress)
        finally:
            if was:
                gc.enable()

    def _fly(self, b: Batch, procs: Processes, vehicle_child, progress) -> None:
        from arena import ground, missions
        from arena.offboard import set_feedforward
        from channels import keys
        from channels import messages as msg
        from channels import session as zs
        from channels.link import LinkedPublisher
        from vehicle.phases import PHASES

        c = self.c
        k = len(b.slots)
        g = ground.Ground(ground.MissionSpec(mocap_timeout=self.mocap_timeout), capacity=k)
        frames = np.zeros((4096, 9))
        upd = np.zeros((4096, 10))
        due = np.zeros(4096, dtype=np.bool_)
        ground.warm_up(g, frames, upd, due)
        base = time.monotonic()
        by_id: dict[str, Slot] = {}
        for s in b.slots:
            s.track = g.add(s.vid, 1.0)
            s.cmd_pub = LinkedPublisher(
                zs.command_publisher(self.session, keys.cmd(self.arena, s.vid))
            )
            s.upd_pub = LinkedPublisher(
                zs.data_publisher(self.session, keys.update(self.arena, s.vid))
            )
            self._apply_links(s)
            by_id[s.vid] = s
        g.op["update_period"] = 1.0 / c.link.update_rate_hz
        for s in b.slots:  # the drag of the vehicle each trial flies, fed forward as simulated
            set_feedforward(g.op[s.track.index], trial_vehicle(c, s.trial))
        pending: collections.deque = collections.deque()
        mocap_hold = max(0.0, c.link.mocap_delay - LIVE_LATENCY)
        h = c.height
        t_ready_limit = time.monotonic() + READY_TIMEOUT
        t_end = math.inf
        kstep = 0
        t_prev = time.monotonic()
        decode, Telemetry, Truth, Pose = msg.decode, msg.Telemetry, msg.Truth, msg.MocapPose
        Rejected = msg.RejectedMessage

        def mission(i, kind, p0, v, t_start):
            m = g.mission[i]
            m["kind"] = kind
            m["p0"] = p0
            m["v"] = v
            m["t_start"] = t_start
            m["yaw"] = 0.0

        while True:
            kstep += 1
            deadline = base + kstep * LOOP_PERIOD
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
                now = time.monotonic()
            elif now - deadline > 0.25:
                base = now - kstep * LOOP_PERIOD
            tg = now - base + 1.0  # ground clock, as arena.ground
            if now - t_prev > self.max_gap:
                self.max_gap = now - t_prev
            t_prev = now
            # ------------------------------------------------------------ inputs
            while (smp := self.tels.try_recv()) is not None:
                try:
                    tel = decode(smp.payload.to_bytes(), Telemetry)
                except Rejected:
                    continue
                s = by_id.get(tel.id)
                if s is None:
                    continue
                s.t_tel_rx = now
                s.phase = tel.phase
                s.steps, s.late = tel.steps, tel.late_steps
                g.telemetry(tel, tg)
                s.tel.append(
                    (tel.t, now, PHASES.index(tel.phase) if tel.phase in PHASES else -1,
                     tel.x, tel.y, tel.z, tel.vx, tel.vy, tel.vz, tel.phi, tel.theta,
                     tel.late_steps)
                )  # fmt: skip
                for tr in tel.transitions:
                    s.trans[(tr.t, tr.src, tr.dst, tr.reason)] = None
            while (smp := self.truths.try_recv()) is not None:
                try:
                    vid, _ = keys.parse(smp.key_expr, self.arena)
                    tr = decode(smp.payload.to_bytes(), Truth)
                except (ValueError, Rejected):
                    continue
                s = by_id.get(vid)
                if s is None:
                    continue
                s.last_x = tr.x
                s.truth.append(
                    (tr.t, now, tr.x, tr.y, tr.z, tr.qw, tr.qx, tr.qy, tr.qz, tr.vx, tr.vy, tr.vz)
                )
            while (smp := self.poses.try_recv()) is not None:
                try:
                    vid, _ = keys.parse(smp.key_expr, self.arena)
                    p = decode(smp.payload.to_bytes(), Pose)
                except (ValueError, Rejected):
                    continue
                s = by_id.get(vid)
                if s is None:
                    continue
                s.poses.append(p.t)
                s.pose_x.append(p.x)
                pending.append((p.t + mocap_hold, s.track.index, p))
            # frames due -> state updates out (10 Hz each)
            n = 0
            while pending and pending[0][0] <= now and n < len(frames):
                _, i, p = pending.popleft()
                f = frames[n]
                f[0] = i
                f[1] = p.t
                f[2:9] = (p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz)
                n += 1
            if n:
                ground.ingest(g.os, g.op, frames, n, tg, upd, due)
                for j in np.flatnonzero(due[:n]):
                    s = b.slots[int(frames[j, 0])]
                    u = upd[j].tolist()
                    s.upd_pub.put(
                        msg.encode(
                            msg.StateUpdate(
                                seq=int(g.os["upd_seq"][s.track.index]),
                                x=u[0], y=u[1], z=u[2], vx=u[3], vy=u[4], vz=u[5],
                                phi=u[6], theta=u[7], psi=u[8], stationary=bool(u[9] > 0.5),
                            )
                        ),
                        now,
                    )  # fmt: skip
            if self.board.poll():
                for s in b.slots:
                    self._apply_links(s)
            # ------------------------------------------------------------ stages
            for s in b.slots:
                i, trk = s.track.index, s.track
                el = tg - s.t_stage
                if s.stage == WAIT:
                    fresh = tg - trk.t_telemetry <= 0.5
                    if fresh and trk.phase == "idle" and trk.reason != "calibrating":
                        if g.mocap_ok(i, tg):
                            p = g.os["pos"][i]
                            s.pad = (float(p[0]), float(p[1]))
                            z0 = max(0.0, float(p[2]))
                            mission(i, missions.LINE, (p[0], p[1], z0), (0, 0, TAKEOFF_SPEED), tg)
                            g.os["integral"][i] = 0.0
                            g.stagger(trk, tg)  # its own command phase: no bursts
                            g.set_stage(trk, ground.TAKEOFF, tg)
                            s.stage, s.t_stage, s.t_leg = TAKEOFF, tg, (h - z0) / TAKEOFF_SPEED
                elif s.stage == TAKEOFF and el >= s.t_leg:
                    d = np.array([s.start_x - s.trial.initial_speed * s.runup, s.lane_y, h])
                    a = np.array([s.pad[0], s.pad[1], h])
                    dist = float(np.linalg.norm(d - a))
                    v = (d - a) / dist * TRANSIT_SPEED if dist > 1e-6 else np.zeros(3)
                    mission(i, missions.LINE, tuple(a), tuple(v), tg)
                    s.stage, s.t_stage, s.t_leg = TRANSIT, tg, dist / TRANSIT_SPEED
                elif s.stage == TRANSIT and el >= s.t_leg:
                    x_run = s.start_x - s.trial.initial_speed * s.runup
                    v0 = (s.trial.initial_speed, 0.0, 0.0)
                    mission(i, missions.LINE, (x_run, s.lane_y, h), v0, 1e12)  # hold at p0
                    s.stage, s.t_stage, s.t_hold = HOLD, tg, now
                elif s.stage == RUN:
                    tau = now - b.T0
                    if s.ki is not None and tau >= 0.0:
                        # trial time 0: the full controller from a zero integral, as simulated
                        g.op["ki"][i] = s.ki
                        g.os["integral"][i] = 0.0
                        s.ki = None
                        s.late0 = s.late
                    if self._due(s, tau):
                        self._inject(b, s, now)
                    if not s.landing_ordered and now - s.t_tel_rx >= DATA_SILENCE and tau > 0.0:
                        # Sec. III: the data channel is silent, land with the regular controller
                        s.landing_ordered = True
                        p = g.os["pos"][i]
                        missions.land(g.mission[i], p[0], p[1], p[2], tg, 0.5)
                    z = s.truth[-1][4] if s.truth else math.inf
                    resting = (
                        not math.isnan(s.t_inject)
                        and z <= 0.0
                        and s.phase in ("idle", "motors_off")
                    )
                    if not resting:
                        s.rest_since = math.nan
                    elif math.isnan(s.rest_since):
                        s.rest_since = now
                    if (not math.isnan(s.rest_since) and now - s.rest_since >= T_AFTER) or (
                        tau >= c.duration
                    ):
                        s.tau_stop = min(tau, c.duration)
                        s.stage = DONE
                        g.set_stage(trk, ground.GROUNDED, tg)  # stop commanding
            # the batch starts when every vehicle has held its run-up start for SETTLE s
            if math.isnan(b.T0):
                if (
                    all(s.stage == HOLD for s in b.slots)
                    and now - max(s.t_hold for s in b.slots) >= SETTLE
                ):
                    lead = max(s.runup for s in b.slots)
                    b.T0 = now + 0.05 + lead
                    for s in b.slots:
                        i = s.track.index
                        g.mission[i]["t_start"] = tg + 0.05 + lead - s.runup
                        # run-up on PD + velocity feed-forward: the integral's slow mode
                        # (~4 s) would still lag the line at trial time 0; the simulator's
                        # trial starts in steady flight with a zero integral (ideal vehicle)
                        s.ki = g.op["ki"][i].copy()
                        g.op["ki"][i] = 0.0
                        g.os["integral"][i] = 0.0
                        s.stage = RUN
                elif now > t_ready_limit:
                    late = [
                        f"{s.vid} ({('wait', 'takeoff', 'transit', 'hold')[s.stage]}, "
                        f"phase {s.phase or '-'})"
                        for s in b.slots
                        if s.stage != HOLD
                    ]
                    raise LiveError(
                        f"batch {b.index}: not lined up after {READY_TIMEOUT:g} s: "
                        + ", ".join(late) + "\n" + procs.log(vehicle_child.name)
                    )  # fmt: skip
            # ------------------------------------------------------------ commands out
            for trk, cm in g.step_commands(tg):
                s = by_id[trk.vid]
                s.cmd_pub.put(
                    msg.encode(
                        msg.Command(
                            seq=int(g.os["cmd_seq"][trk.index]),
                            c=float(min(max(cm[0], 0.0), 100.0)),
                            p=float(cm[1]),
                            q=float(cm[2]),
                            r=float(cm[3]),
                            mocap_ok=bool(cm[4] > 0.5),
                            sent_ns=time.time_ns(),
                        )
                    ),
                    now,
                )
            for s in b.slots:
                s.cmd_pub.pump(now)
                s.upd_pub.pump(now)
            if kstep % 50 == 0:
                dead = procs.dead()
                if dead:
                    raise LiveError(
                        f"process {dead[0]} exited during batch {b.index}\n{procs.log(dead[0])}"
                    )
                if progress is not None and not math.isnan(b.T0):
                    progress(min(1.0, max(0.0, (now - b.T0) / c.duration)))
            if all(s.stage == DONE for s in b.slots):
                if math.isinf(t_end):
                    t_end = now + LINGER
                elif now >= t_end:
                    break
        for s in b.slots:
            for pub in (s.cmd_pub, s.upd_pub):
                try:
                    pub.undeclare()
                except Exception:
                    pass
        # clear what is left of this batch's faults, so the next batch starts clean
        from channels import fault_board, faults

        for fid in {s.fault_id for s in b.slots if s.fault_id}:
            fault_board.clear(self.session, self.arena, fault_id=fid, source="campaign")
            self.board.table.apply(faults.make_clear(fault_id=fid, source="campaign"))


# --------------------------------------------------------------------------------- analysis


def _euler(qw, qx, qy, qz):
    """(theta, phi) of a unit quaternion, ZYX Euler angles (eqs 8-10)."""
    theta = np.arcsin(np.clip(-2.0 * (qx * qz - qw * qy), -1.0, 1.0))
    phi = np.arctan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    return theta, phi


ENVELOPE = 101  # samples (~0.5 s of 200 Hz truth) of the sliding minimum of the clock offset


def envelope(recv: np.ndarray, t_sent: np.ndarray, width: int = ENVELOPE) -> np.ndarray:
    """Per sample, the smallest receive-minus-send offset within +-width/2 samples: the clock
    offset (ours - the vehicle's) plus the fastest transport nearby."""
    d = np.asarray(recv, float) - np.asarray(t_sent, float)
    if not len(d):
        return d
    h = width // 2
    pad = np.concatenate([np.full(h, np.inf), d, np.full(h, np.inf)])
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1).min(axis=1)


def local_offset(recv: np.ndarray, env: np.ndarray, t_wall: float) -> float:
    """Our clock minus the vehicle's around our time t_wall."""
    if not len(env):
        return 0.0
    j = int(np.clip(np.searchsorted(recv, t_wall), 0, len(env) - 1))
    return float(env[j])


def analyse(c: Campaign, b: Batch, s: Slot) -> tuple[dict, np.ndarray, float, np.ndarray]:
    """(trials.csv row, REC_FIELDS recording on the trial clock, t_onset, onset position)."""
    from arena import sim
    from arena.campaign import metrics
    from vehicle.phases import PHASES, REASONS

    F = {name: j for j, name in enumerate(sim.REC_FIELDS)}
    tru = np.array(s.truth, dtype=float).reshape(-1, 12)
    # the trial clock is the vehicle's own clock (its physics), shifted so that 0 is our T0;
    # our wall-clock events (T0, the onset) are mapped with the local offset around them, which
    # stays right when the vehicle process re-anchored its schedule after falling behind
    env = envelope(tru[:, 1], tru[:, 0])
    if len(env):
        x = (tru[:, 1] - tru[:, 0] - env) * 1e3
        s.latency_ms = (float(np.median(x)), float(np.percentile(x, 99)))
    shift = -(b.T0 - local_offset(tru[:, 1], env, b.T0))  # vehicle clock -> trial clock
    trans = sorted(
        (t + shift, PHASES.index(a), PHASES.index(d), REASONS.index(r))
        for (t, a, d, r) in s.trans
        if a in PHASES and d in PHASES and r in REASONS
    )
    tau_stop = s.tau_stop
    tau = tru[:, 0] + shift
    keep = (tau >= 0.0) & (tau <= tau_stop + 1e-9)
    tru, tau = tru[keep], tau[keep]
    final = s.tel[-1][2] if s.tel and s.tel[-1][2] >= 0 else 0
    rec = np.full((len(tau), sim.NREC), np.nan)
    rec[:, F["t"]] = tau
    rec[:, F["x"]] = tru[:, 2]
    rec[:, F["y"]] = tru[:, 3] - s.lane_y
    rec[:, F["z"]] = tru[:, 4]
    rec[:, F["vx"] : F["vx"] + 3] = tru[:, 9:12]
    th, ph = _euler(tru[:, 5], tru[:, 6], tru[:, 7], tru[:, 8])
    rec[:, F["theta"]] = th
    rec[:, F["phi"]] = ph
    rec[:, F["phase"]] = [metrics._phase_at(trans, x, final) for x in tau]
    tel = np.array(s.tel, dtype=float).reshape(-1, 12)
    if len(tel) > 1:
        tt = tel[:, 0] + shift
        for name, col, sub in (
            ("x_hat", 3, 0.0), ("y_hat", 4, s.lane_y), ("z_hat", 5, 0.0),
            ("vx_hat", 6, 0.0), ("vy_hat", 7, 0.0), ("vz_hat", 8, 0.0),
            ("phi_hat", 9, 0.0), ("theta_hat", 10, 0.0),
        ):  # fmt: skip
            rec[:, F[name]] = np.interp(tau, tt, tel[:, col] - sub)
    # the fault's onset: when it took effect
    t_on = math.nan
    f = c.case[s.trial.case_index].fault
    if not math.isnan(s.t_inject):
        t_on = s.t_inject
        if f.kind in ("mocap_outage", "occlusion"):
            pt = np.array([x for x in s.poses if x >= s.t_inject - 0.01] + [math.inf])
            gaps = np.flatnonzero(np.diff(pt) > 2.5 * FRAME_PERIOD)
            if len(gaps) and len(pt) > 1:
                t_on = max(s.t_inject, float(pt[gaps[0]]) + FRAME_PERIOD)
        t_on = t_on - local_offset(tru[:, 1], env, t_on) + shift
    why = disturbance(f, trans, t_on, tau_stop, s, b, shift, tru, env)
    if len(tel) > 1 and not math.isnan(t_on):
        tt = tel[:, 0] + shift
        w = (tt >= t_on - ONSET_WINDOW) & (tt <= t_on + ONSET_WINDOW)
        s.late_at_onset = int(tel[w, 11].max() - tel[w, 11].min()) if w.sum() > 1 else 0
        if not why and s.late_at_onset > LATE_AT_ONSET:
            why = (
                f"the vehicle process ran {s.late_at_onset} steps late within "
                f"{ONSET_WINDOW:g} s of the onset"
            )
    row = metrics.record_row(s.trial, rec, trans, int(final), t_on, tau_stop)
    onset_pos = np.array(
        [metrics._interp(rec, F[n], t_on) if not math.isnan(t_on) else math.nan
         for n in ("x", "y", "z")]
    )  # fmt: skip
    return row, rec, t_on, onset_pos, why


def disturbance(f, trans, t_on, tau_stop, s: Slot, b: Batch, shift, tru, env) -> str:
    """Why a trial did not test what it should have ("" if it did): the host, not the fail-safe,
    decided it. Such trials are flown again (``RETRIES``)."""
    from vehicle.phases import OFFBOARD

    end = tau_stop if math.isnan(t_on) else t_on
    early = [x for x in trans if x[1] == OFFBOARD and x[2] != OFFBOARD and -30.0 < x[0] < end]
    if early:
        from vehicle.phases import PHASES, REASONS

        x = early[0]
        return (
            f"left offboard control at {x[0]:.3f} s, before the fault "
            f"({PHASES[x[2]]}, {REASONS[x[3]]})"
        )
    if f is None or f.kind not in ("mocap_outage", "occlusion") or math.isnan(s.t_inject):
        return ""
    if math.isnan(t_on) or t_on == s.t_inject - b.T0:
        return "no gap in the mocap frames after the fault was injected"
    on_wall = t_on + b.T0
    held = on_wall + (math.inf if f.duration is None else f.duration) - 0.1
    stop_wall = tau_stop + b.T0
    back = [x for x in s.poses if on_wall + 0.005 < x < min(held, stop_wall)]
    if back:
        return f"mocap frames resumed {back[0] - on_wall:.3f} s after the onset (a stall)"
    return ""


# ------------------------------------------------------------------------------------ the run


@dataclass
class LiveResult:
    """Duck-types arena.campaign.runner.Result for metrics.summarize and fig5.write."""

    campaign: Campaign
    trials: list[Trial]
    rows: list[dict]
    rec: list[np.ndarray]
    batch: Any
    sim_seconds: float  # wall time flying
    info: dict


def run(
    c: Campaign,
    ideal_too: bool = False,
    connect: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
    log=sys.stderr,
    max_parallel: int = MAX_PARALLEL,
    on_processes: Callable[[list[int]], None] | None = None,
) -> LiveResult:
    """Fly every trial of ``c`` on live vehicles; ``connect`` None: spawn a private router.

    A trial the host disturbed (:func:`disturbance`) is flown again, up to ``RETRIES`` times;
    summary.json's ``live`` block lists the retries and any trial still disturbed."""
    from arena.launcher import ARENA, wait_port
    from channels import session as zs

    notes = check_campaign(c)
    for n in notes:
        print(f"arena campaign: warning: {n}", file=log, flush=True)
    trials = trials_of(c, ideal_too or c.ideal_too)
    n_first = len(plan_batches(c, trials, max_parallel))
    arena = f"campaign-{secrets.token_hex(3)}"
    logdir = Path(tempfile.mkdtemp(prefix=f"arena-{arena}-"))
    procs = Processes(logdir)
    fleet = session = None
    ok = False
    resyncs: dict[str, dict] = {}
    retried: dict[int, list[str]] = {}
    flown: dict[str, dict] = {}
    todo: list[Trial] = []
    first = 0
    rows: list[dict | None] = [None] * len(trials)
    recs: list[np.ndarray | None] = [None] * len(trials)
    onset_t = np.full(len(trials), math.nan)
    onset_pos = np.full((len(trials), 3), math.nan)
    old_term = signal.getsignal(signal.SIGTERM)

    def _on_term(signum, frame):
        raise KeyboardInterrupt

    t0 = time.perf_counter()
    try:
        signal.signal(signal.SIGTERM, _on_term)
        if connect:
            endpoints = list(connect)
        else:
            import socket

            with socket.socket() as sk:
                sk.bind(("127.0.0.1", 0))
                port = sk.getsockname()[1]
            endpoints = [f"tcp/127.0.0.1:{port}"]
            procs.start("router", [*ARENA, "router", "--listen", endpoints[0]])
            if not wait_port("127.0.0.1", port, 15.0):
                raise LiveError("the router did not open its port\n" + procs.log("router"))
        try:
            session = zs.open_session(connect=endpoints, timeout_ms=5000)
        except Exception as exc:  # zenoh.ZError: nobody answers there
            if connect:
                from channels.args import UsageError

                raise UsageError(
                    f"--connect {','.join(endpoints)}: no router answers "
                    f"({str(exc).splitlines()[0][:80]})"
                ) from None
            raise
        ep = ",".join(endpoints)
        pos_noise, att_noise = mocap_noise(c)
        noise = ["--model", f"mocap_pos_noise={pos_noise!r}"]
        noise += ["--model", f"mocap_att_noise_deg={att_noise!r}"]
        procs.start("mocap", [*ARENA, "mocap", *noise, "--connect", ep, "--arena", arena])
        fleet = Fleet(c, session, arena)
        fwp = firmware_params(c)
        todo = list(trials)
        for attempt in range(RETRIES + 1):
            if not todo:
                break
            batches = plan_batches(c, todo, max_parallel, first)
            first += len(batches)
            again: list[Trial] = []
            for b in batches:
                argv = [
                    sys.executable,
                    "-c",
                    "from arena.campaign.live import vehicle_main; vehicle_main()",
                    json.dumps(
                        {
                            "ids": [s.vid for s in b.slots],
                            "connect": endpoints,
                            "arena": arena,
                            "firmware_params": fwp,
                            "errors": vehicle_errors(c, b.slots),
                        }
                    ),
                ]
                child = procs.start(f"vehicles-{b.index}", argv)
                if on_processes is not None:
                    on_processes(procs.pids())

                k_b = b.index  # the first attempt's batches are numbered 0 .. n_first - 1

                def prog(frac, k=k_b, a=attempt):
                    if progress is not None and a == 0:
                        progress(min(0.999, (k + frac) / max(n_first, 1)))

                fleet.fly(b, procs, child, prog)
                procs.stop(child)
                m = re.search(r"(\d+) late \(([\d.]+) %\), (\d+) resyncs", procs.log(child.name))
                if m:
                    resyncs[child.name] = {
                        "late_percent": float(m.group(2)),
                        "resyncs": int(m.group(3)),
                    }
                for s in b.slots:
                    i = s.trial.index
                    rows[i], recs[i], onset_t[i], onset_pos[i], why = analyse(c, b, s)
                    flown[s.vid] = {
                        "case": s.trial.case,
                        "trial": s.trial.trial,
                        "late_steps": s.late - s.late0,
                        "late_steps_at_onset": s.late_at_onset,
                        "truth_latency_ms": [round(x, 3) for x in s.latency_ms],
                    }
                    if why:
                        retried.setdefault(i, []).append(f"{s.vid}: {why}")
                        again.append(s.trial)
                        print(
                            f"arena campaign: {s.trial.case} trial {s.trial.trial} disturbed "
                            f"({why})" + ("; flying it again" if attempt < RETRIES else ""),
                            file=log,
                            flush=True,
                        )
            todo = again
        if progress is not None:
            progress(1.0)
        ok = True
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if fleet is not None:
            fleet.close()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        procs.close()
        if ok:
            for f in logdir.iterdir():
                f.unlink()
            logdir.rmdir()
        else:
            print(f"arena campaign: live process logs kept in {logdir}", file=log, flush=True)
    from types import SimpleNamespace

    info = {
        "arena": arena,
        "connect": None if not connect else list(connect),
        "spawned_router": not connect,
        "batches": first,
        "max_parallel": max_parallel,
        "runup_s": RUNUP,
        "lane_spacing_m": LANE_SPACING,
        "mocap_timeout_s": MOCAP_TIMEOUT,
        "retries": RETRIES,
        "retried": {str(k): v for k, v in sorted(retried.items())},
        "still_disturbed": sorted(t.index for t in todo),
        "vehicle_processes": resyncs,
        "vehicles": flown,
        "ground_loop_max_gap_ms": None if fleet is None else round(1e3 * fleet.max_gap, 1),
        # what the vehicles flew: our own vehicle processes (with --connect too: the fleet's
        # vehicles, and whatever model they were started with, take no part)
        "vehicle_model": "each trial's: [vehicle] (ideal trials: the ideal vehicle) with the "
        "simulator's draws of gyro bias and thrust factors for its seed",
        "mocap_noise": dict(zip(("pos_m", "att_deg"), mocap_noise(c), strict=True)),
        "notes": notes,
    }
    return LiveResult(
        c,
        trials,
        rows,
        recs,
        SimpleNamespace(sim={"t_onset": onset_t, "onset_pos": onset_pos}),
        time.perf_counter() - t0,
        info,
    )


# -------------------------------------------------------------------------------- agreement
# How closely the per-case means of a live run agree with the simulator's on the same file: an
# absolute tolerance per column. Where they come from (measured with campaigns/live_smoke.toml,
# see bench/bench_live_campaign.py; README "Live campaigns"):
#   * the 60 Hz command phase: the emergency starts on the first command with the flag down, a
#     uniform 0-16.7 ms after the mocap timeout (the simulator's phase is the same every trial);
#   * mocap timing: the mocap service applies a fault at its next frame (<= 5 ms after the event,
#     hence t_onset) and stamps each pose with the time its truth was valid; the ground loop runs
#     every 2 ms;
#   * OS scheduling: on a loaded 2-core host the 800 Hz vehicle loop runs late (counted in
#     late_steps) and catches up in bursts; commands and updates then arrive bunched;
#   * the trial's start: live, the vehicle comes off a 2 s run-up; the simulator starts in
#     settled steady flight (arena.sim.prepare), which the run-up reaches.
# The firmware's own timers (hover 2 s, crash landing from the last height) run on the vehicle's
# clock and agree to a few steps.
# They hold for the ideal vehicle and for campaigns/paper_fig5.toml's full error model
# (campaigns/live_smoke.toml, tests/test_campaign_live TINY; 2 live runs, one of them on a loaded
# host, worst |live - sim|: speed_after_hover 0.038 m/s (live runs 0.01-0.04 high from 1 m/s),
# impact_speed 0.018 m/s, max_drift 0.047 m, climb_in_hover 0.0035 m, time_to_floor 0.005 s and
# time_offboard 0.006 s after the expected +0.03 s, t_onset 0.025 s).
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


def agreement(sim_summary: dict, live_summary: dict, tolerance: dict | None = None) -> list[dict]:
    """Per case and column: sim mean, live mean, |difference|, tolerance, within it.

    The difference of time_offboard and time_to_floor is taken after the expected offset
    ``mocap_timeout_s - SIM_MOCAP_TIMEOUT`` (the live ground station detects the outage later).

    Outcomes are compared as counts (``column`` "outcomes", tolerance 0: the same)."""
    tol = TOLERANCE if tolerance is None else tolerance
    lag = live_summary.get("live", {}).get("mocap_timeout_s", MOCAP_TIMEOUT) - SIM_MOCAP_TIMEOUT
    expected = {"time_offboard": lag, "time_to_floor": lag}  # the later detection, by design
    out = []
    for cs, cl in zip(sim_summary["cases"], live_summary["cases"], strict=True):
        out.append(
            dict(
                case=cs["name"], column="outcomes", sim=cs["outcomes"], live=cl["outcomes"],
                diff=None, tol=0, ok=cs["outcomes"] == cl["outcomes"],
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
            lines.append(f"| {r['case']} | outcomes | {f(r['sim'])} | {f(r['live'])} | | same | "
                         f"{'yes' if r['ok'] else 'NO'} |")  # fmt: skip
            continue
        g = lambda x: "-" if x is None else f"{x:.4g}"  # noqa: E731
        lines.append(
            f"| {r['case']} | {r['column']} | {g(r['sim'])} | {g(r['live'])} | {g(r['diff'])} | "
            f"{r['tol']:g} | {'yes' if r['ok'] else 'NO'} |"
        )
    return "\n".join(lines) + "\n"
