"""The deterministic lockstep simulator: M vehicles at 800 Hz with mocap, the ground station and
both radio channels modelled, on a virtual clock (docs/architecture.md, principles 1-3).

It runs the very functions the live fleet runs (vehicle.firmware, vehicle.plant, mocap.model,
arena.offboard, arena.stages, channels.link); only the transport differs: here messages wait in
small per-vehicle queues until their arrival step. Vehicles are independent, so the batch is split
across cores with ``prange`` and each vehicle carries its own random streams: the same seeds give
the same bytes whatever the thread count.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields

import numba as nb
import numpy as np

from arena import offboard, stages
from arena.stages import AT_TIME, X_CROSSES, fault_due
from channels.faults import SIM_KINDS
from channels.link import LINK, transit
from mocap.model import MOCAP_PARAMS, MOCAP_STATE, marker, measure
from vehicle import firmware, plant
from vehicle.jit import jit
from vehicle.phases import CRASH_LANDING, EMERGENCY_HOVER, OFFBOARD, SOFT_LANDING
from vehicle.records import Field, RecordSpec
from vehicle.rng import seed_state
from vehicle.rotation import euler_to_quat, quat_to_euler, quat_to_R

FAULT_KINDS = ("none", *SIM_KINDS)  # the sim's fault_kind numbers (channels.faults vocabulary)
NO_FAULT, MOCAP_OUTAGE, OCCLUSION, COMMAND_LOSS, DATA_LOSS = range(len(FAULT_KINDS))
TRIGGERS = stages.TRIGGERS
__all__ = ["AT_TIME", "X_CROSSES"]

QUEUE = 16


class Rec(enum.IntEnum):
    """The columns of a recording (M, n, NREC): true state, phase and onboard estimate."""

    t = 0
    x = 1
    y = 2
    z = 3
    vx = 4
    vy = 5
    vz = 6
    phase = 7
    x_hat = 8
    y_hat = 9
    z_hat = 10
    vx_hat = 11
    vy_hat = 12
    vz_hat = 13
    theta = 14
    phi = 15
    theta_hat = 16
    phi_hat = 17
    psi = 18
    psi_hat = 19


REC_FIELDS = tuple(c.name for c in Rec)
NREC = len(Rec)

SIM = RecordSpec(
    "sim",
    [
        Field("q_cmd", 0.0, shape=(QUEUE, 7), doc="(arrival step, seq, c, p, q, r, mocap_ok)"),
        Field("q_upd", 0.0, shape=(QUEUE, 12), doc="(arrival step, seq, x..psi, stationary)"),
        Field("q_frame", 0.0, shape=(QUEUE, 9), doc="(arrival step, capture t, pose)"),
        Field("fault_kind", 0, "i8", doc="FAULT_KINDS"),
        Field("trigger", 0, "i8", doc="arena.stages AT_TIME | X_CROSSES"),
        Field("trigger_value", 0.0),
        Field("not_before", 0.0, doc="earliest fault onset, s"),
        Field("duration", math.inf, doc="fault duration, s (inf: never clears)"),
        Field("corrupt_theta", 0.0, doc="added to theta_hat at onset, rad"),
        Field("corrupt_vx", 0.0, doc="added to v_hat_x at onset, m/s"),
        Field("fault_on", False, "?"),
        Field("t_onset", math.nan),
        Field("onset_pos", 0.0, shape=(3,)),
        Field("onset_speed", math.nan),
        Field("speed_after_hover", math.nan),
        Field("max_drift", 0.0),
        Field("phase_time", 0.0, shape=(6,), doc="s in each phase (vehicle.phases)"),
        Field("k", 0, "i8", doc="next step index"),
    ],
)


@dataclass
class Batch:
    """All records of M simulated vehicles (each field an array with leading axis M); the field
    names are the parameter names of the batch kernel, which takes them by name."""

    ps: np.ndarray  # plant state
    pp: np.ndarray  # plant parameters
    fw: np.ndarray  # firmware state
    fp: np.ndarray  # firmware parameters
    ms: np.ndarray  # mocap state
    mp: np.ndarray  # mocap parameters
    ob: np.ndarray  # ground station: offboard estimator + controller state
    op: np.ndarray  # ground station: offboard parameters
    mission: np.ndarray  # ground station: reference trajectory
    gs: np.ndarray  # ground station: stage machine state
    gp: np.ndarray  # ground station: stage machine parameters (the task)
    link_cmd: np.ndarray
    link_data: np.ndarray
    link_mocap: np.ndarray
    sim: np.ndarray  # queues in flight, the trial's fault and what the metrics accumulate

    @property
    def m(self) -> int:
        return len(self.ps)

    def records(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def new_batch(m: int, seeds: np.ndarray | int = 0) -> Batch:
    """M vehicles hovering at 1 m under offboard control, each flying a trial (task TRIAL, stage
    MISSION), every parameter at its default.

    Callers then edit fields (error model, mission, faults) before :func:`prepare`.
    """
    seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), (m,))
    b = Batch(
        ps=plant.hover_state(m, 1.0),
        pp=plant.PLANT_PARAMS.new(m),
        fw=firmware.FIRMWARE_STATE.new(m),
        fp=firmware.FIRMWARE_PARAMS.new(m),
        ms=MOCAP_STATE.new(m),
        mp=MOCAP_PARAMS.new(m),
        ob=offboard.OFFBOARD_STATE.new(m),
        op=offboard.OFFBOARD_PARAMS.new(m),
        mission=offboard.MISSION.new(m),
        gs=stages.GROUND_STATE.new(m, stage=stages.MISSION, t_heard=0.0, has_home=True),
        gp=stages.GROUND_PARAMS.new(m, task=stages.TRIAL, t_end=10.0),
        link_cmd=LINK.new(m, delay=0.005),
        link_data=LINK.new(m, delay=0.01625),
        link_mocap=LINK.new(m, delay=0.010),
        sim=SIM.new(m),
    )
    for i, s in enumerate(seeds):
        b.ps["rng"][i] = seed_state(int(s), 1)
        b.ps["accel_rng"][i] = seed_state(int(s), 6)
        b.ms["rng"][i] = seed_state(int(s), 2)
        b.link_cmd["rng"][i] = seed_state(int(s), 3)
        b.link_data["rng"][i] = seed_state(int(s), 4)
        b.link_mocap["rng"][i] = seed_state(int(s), 5)
    b.fw["phase"] = OFFBOARD
    b.fw["poweron_cal_done"] = True
    b.fp["auto_calibrate"] = False
    for q in ("q_cmd", "q_upd", "q_frame"):
        b.sim[q][:, :, 0] = -1.0
    return b


def prepare(b: Batch) -> None:
    """Put every vehicle in steady flight: at its mission's start, moving at the mission velocity
    with the trim attitude that balances drag, and every loop already where it settles, so a
    trial's fault meets the vehicle as it would after a long flight, not in a start transient:

    - the rotors give equal thrusts, plus the differential that holds off the rotor-drag moment
      (hub_height); the motor commands divide out the true thrust factors and the inflow;
    - the rate estimate (17)-(18) carries its steady offset: the residual gyro bias plus
      lambda / (1 - lambda) dt l_model / I, the model moment it credits at every step;
    - the command (c, p, q, r) is what the firmware's rate loop (26) needs to produce l_model, and
      the ground station's attitude error is the one that commands those rates;
    - the offboard integrators hold what the feed-forward misses (inflow, drag-model mismatch),
      and the vehicle flies ahead of the reference by what the mocap latency hides, so that the
      ground station's (delayed) estimate is on it.
    """
    for i in range(b.m):
        mi, pp, fw, fp, ob, op = b.mission[i], b.pp[i], b.fw[i], b.fp[i], b.ob[i], b.op[i]
        v = np.array(mi["v"], dtype=float)
        p0 = np.array(mi["p0"], dtype=float)  # where the ground station sees it
        # the newest frame is on average this old when the ground station uses it: the latency,
        # half its jitter and half a frame period
        lm = b.link_mocap[i]
        lag = float(lm["delay"]) + 0.5 * float(lm["jitter"]) + 0.5 / float(b.mp["rate_hz"][i])
        x0 = p0 + v * lag  # where it is
        theta, phi, c, inflow, (ub, vb) = _trim(pp, v)
        m, arm = float(pp["m_B"]), float(pp["l"])
        # rotor thrusts: the hub moment of rotor drag, h m (-k ub) about y and -h m (-k vb) about
        # x (vehicle.plant), is held off by l (f3 - f1) and l (f2 - f4)
        lever = float(pp["hub_height"]) * m * float(pp["rotor_drag"]) / arm
        d13, d24 = lever * ub, -lever * vb
        f = m * c / 4.0 + np.array([-d13, d24, d13, -d24]) / 2.0
        gamma = np.asarray(pp["gamma"], dtype=float)
        f_c = f / (gamma * inflow)  # what the firmware commands for the rotors to give f
        want = np.asarray(fw["gamma_hat"], dtype=float) * f_c  # what it believes they give
        c_cmd = float(want.sum()) / float(fp["m_B"])
        l_model = np.array(
            [
                float(fp["l"]) * (want[1] - want[3]),
                float(fp["l"]) * (want[2] - want[0]),
                float(fp["kappa"]) * (want[0] - want[1] + want[2] - want[3]),
            ]
        )
        inertia = np.array([fp["I_xx"], fp["I_yy"], fp["I_zz"]], dtype=float)
        lam, dt = float(fp["lambda_"]), float(fp["dt"])
        bias_left = np.asarray(pp["gyro_bias"], dtype=float) - np.asarray(fw["gyro_bias_hat"])
        rate_hat = bias_left + lam / (1.0 - lam) * dt * l_model / inertia  # (17)-(18) settled
        gains = np.array([fp["k_q"], fp["k_q"], fp["k_r"]], dtype=float)
        rate_cmd = rate_hat + l_model / (inertia * gains)  # (26) at rest: I k (w^c - w_hat) = l
        # the ground station commands rates -k e_R; e_R = -delta for R_d = R exp(delta^)
        delta = rate_cmd / np.array([op["k_att"], op["k_att"], op["k_yaw"]], dtype=float)
        qw, qx, qy, qz = euler_to_quat(-float(delta[2]), theta, phi)  # R_d keeps the mission yaw

        b.ps["pos"][i] = x0
        b.ps["vel"][i] = v
        b.ps["quat"][i] = (qw, qx, qy, qz)
        b.ps["f"][i] = f
        fw["theta_hat"], fw["phi_hat"], fw["psi_hat"] = theta, phi, -float(delta[2])
        fw["rate_hat"] = rate_hat
        fw["f_cmd"] = f_c
        fw["l_model"] = l_model
        fw["c_model"] = c_cmd
        fw["v_hat"] = v
        fw["pos_hat"] = x0
        fw["t_update"] = 0.0
        fw["t_cmd"] = 0.0
        fw["cmd_c"] = c_cmd
        fw["cmd_p"], fw["cmd_q"], fw["cmd_r"] = rate_cmd
        fw["cmd_mocap_ok"] = True
        fw["z_meas"] = x0[2]
        ob["pos"], ob["vel"] = p0, v
        ob["quat"] = (qw, qx, qy, qz)
        ob["theta"], ob["phi"], ob["psi"] = theta, phi, -float(delta[2])
        ob["n_frames"] = 1000
        ob["t_frame"] = -lag  # its last frame was captured lag ago, at p0
        ob["t_frame_rx"] = 0.0
        ob["last_c"] = c_cmd
        # integrators: at zero tracking error the controller's thrust vector must be c_cmd along
        # the current b3 and point along the desired b3_d = R exp(delta^) e3 = b3 + R (dy, -dx, 0)
        R = np.empty((3, 3))
        quat_to_R(qw, qx, qy, qz, R)
        b3d = R[:, 2] + R[:, 0] * delta[1] - R[:, 1] * delta[0]
        b3d /= np.linalg.norm(b3d)
        acc = b3d * c_cmd / float(b3d @ R[:, 2])
        ff = float(op["drag_lin"]) * v + float(op["drag_quad"]) * v * np.abs(v)
        need = acc - ff - np.array([0.0, 0.0, float(op["g"])])
        ki = np.asarray(op["ki"], dtype=float)
        lim = float(op["i_limit"])
        ob["integral"] = np.clip(np.where(ki > 0, need / np.where(ki > 0, ki, 1.0), 0.0), -lim, lim)


def _trim(pp, v: np.ndarray) -> tuple[float, float, float, float, tuple[float, float]]:
    """Pitch, roll, produced c, the inflow thrust factor and the body-frame airspeed (u, v) for
    unaccelerated flight at v (yaw 0)."""
    g = float(pp["g"])
    theta = phi = 0.0
    c = g
    inflow = 1.0
    ub = vb = 0.0
    for _ in range(50):
        # airspeed in the body frame at this attitude (yaw = 0)
        cth, sth, cph, sph = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
        R = np.array([[cth, sth * sph, sth * cph], [0.0, cph, -sph], [-sth, cth * sph, cth * cph]])
        a = v - np.array(pp["wind"], dtype=float)
        ub, vb, wb = R.T @ a
        d = np.array(
            [
                -pp["rotor_drag"] * ub - pp["frame_drag_xy"] * ub * abs(ub),
                -pp["rotor_drag"] * vb - pp["frame_drag_xy"] * vb * abs(vb),
                -pp["rotor_drag_z"] * wb - pp["frame_drag_z"] * wb * abs(wb),
            ]
        )
        need = -(R @ d) + np.array([0.0, 0.0, g])  # thrust vector that cancels drag and gravity
        c = float(np.linalg.norm(need))
        theta = math.atan2(need[0], math.hypot(need[1], need[2]))
        phi = math.atan2(-need[1], need[2])
        inflow = min(1.5, max(0.5, 1.0 - float(pp["inflow_gain"]) * wb))
    return theta, phi, c, inflow, (float(ub), float(vb))


def recording(b: Batch, t_end: float, rec_every: int) -> np.ndarray:
    """An empty (NaN) recording buffer (M, n, NREC) for a run to t_end sampled every rec_every."""
    n_steps = int(round(t_end / float(b.fp["dt"][0])))
    n_rec = n_steps // rec_every + 1 if rec_every > 0 else 1
    return np.full((b.m, n_rec, NREC), np.nan, dtype=np.float32)


def advance(b: Batch, until_step: int, rec_every: int = 0, rec: np.ndarray | None = None) -> None:
    """Step every vehicle from where it stands to step index ``until_step`` (or until its trial
    is over).

    Resumable: calling it in chunks gives the same bytes as one call, since each vehicle carries
    its own step index and random streams. ``rec`` comes from :func:`recording`.
    """
    if rec is None:
        rec = np.full((b.m, 1, NREC), np.nan, dtype=np.float32)
        rec_every = 0
    _run(**b.records(), n_steps=until_step, rec_every=rec_every, rec=rec)


def run(b: Batch, t_end: float, rec_every: int = 0) -> np.ndarray:
    """Step every vehicle to t_end (its trial ends there at the latest); return the recording
    (M, n, NREC)."""
    b.gp["t_end"] = t_end
    rec = recording(b, t_end, rec_every)
    advance(b, int(round(t_end / float(b.fp["dt"][0]))), rec_every, rec)
    return rec if rec_every > 0 else rec[:, :0]


def over(b: Batch) -> np.ndarray:
    """Which vehicles' trials are over (the stage machine's DONE)."""
    return b.gs["stage"] == stages.DONE


@jit(parallel=True)
def _run(
    ps, pp, fw, fp, ms, mp, ob, op, mission, gs, gp, link_cmd, link_data, link_mocap, sim,
    n_steps, rec_every, rec,
):  # fmt: skip
    for i in nb.prange(ps.shape[0]):
        _run_one(
            ps=ps[i], pp=pp[i], fw=fw[i], fp=fp[i], ms=ms[i], mp=mp[i], ob=ob[i], op=op[i],
            mi=mission[i], gs=gs[i], gp=gp[i], lc=link_cmd[i], ld=link_data[i], lm=link_mocap[i],
            sm=sim[i], n_steps=n_steps, rec_every=rec_every, rec=rec[i],
        )  # fmt: skip


@jit
def _run_one(ps, pp, fw, fp, ms, mp, ob, op, mi, gs, gp, lc, ld, lm, sm, n_steps, rec_every, rec):
    dt = fp.dt
    frame = np.empty(7)
    upd = np.empty(10)
    cmd = np.empty(5)
    mocap_period = max(1, int(round(1.0 / (mp.rate_hz * dt))))
    mq = marker(mp)
    sigmas = plant.noise_sigmas(pp, dt)
    k = sm.k
    # the next steps with a frame grab and a recorded row (multiples of their periods)
    next_grab = -(-k // mocap_period) * mocap_period
    next_row = -(-k // rec_every) * rec_every if rec_every > 0 else -1
    # the earliest arrival step in the queues: a queue is read only in a step something is due
    next_frame = _due(sm.q_frame)
    next_msg = min(_due(sm.q_cmd), _due(sm.q_upd))
    while k < n_steps and gs.stage != stages.DONE:
        t = k * dt
        _faults(ps, fw, ms, lc, ld, sm, t)
        if not ld.down:  # the ground station hears the vehicle over the data channel
            gs.t_heard = (k + 1) * dt
            gs.phase = fw.phase
        stages.supervise(gs, gp, ob, op, mi, t)
        # motion capture frame grab, then its trip to the ground station
        if k == next_grab:
            next_grab += mocap_period
            if measure(ms, mp, ps.pos, ps.quat, frame, mq):
                d = transit(lm)
                if d >= 0.0:
                    due = _post(sm.q_frame, k + round(d / dt), t, frame, 7)
                    next_frame = min(next_frame, due)
        # the ground station: frames in, updates and commands out
        if next_frame <= k:
            for j in range(QUEUE):
                row = sm.q_frame[j]
                if row[0] >= 0 and row[0] <= k:
                    for c in range(7):
                        frame[c] = row[2 + c]
                    row[0] = -1.0
                    if offboard.frame_received(ob, op, frame, row[1], t, upd):
                        d = transit(ld)
                        if d >= 0.0:
                            due = _post(sm.q_upd, k + round(d / dt), ob.upd_seq, upd, 10)
                            next_msg = min(next_msg, due)
            next_frame = _due(sm.q_frame)
        if offboard.command_pending(ob, t) and stages.command(gs, ob, op, mi, t, cmd):
            d = transit(lc)
            if d >= 0.0:
                next_msg = min(next_msg, _post(sm.q_cmd, k + round(d / dt), ob.cmd_seq, cmd, 5))
        # the vehicle: messages in, one firmware step, one plant step
        if next_msg <= k:
            for j in range(QUEUE):
                u = sm.q_cmd[j]
                if u[0] >= 0 and u[0] <= k:
                    firmware.receive_command(
                        fw, fp, int(u[1]), u[2], u[3], u[4], u[5], u[6] > 0.5, t
                    )  # fmt: skip
                    u[0] = -1.0
                u = sm.q_upd[j]
                if u[0] >= 0 and u[0] <= k:
                    firmware.receive_update(
                        fw, fp, int(u[1]), u[2], u[3], u[4], u[5], u[6], u[7], u[8], u[9],
                        u[10], u[11] > 0.5, t,
                    )  # fmt: skip
                    u[0] = -1.0
            next_msg = min(_due(sm.q_cmd), _due(sm.q_upd))
        before = fw.phase
        firmware.step(fw, fp, ps.gyro, ps.accel, t)
        plant.step(ps, pp, fw.f_cmd, t, dt, sigmas)
        onset = not math.isnan(sm.t_onset)
        if onset:
            _observe(ps, fw, sm, before, dt)
        if gp.task == stages.TRIAL:
            stages.trial_end(gs, gp, stages.at_rest(ps.on_floor, fw.phase), onset, t, dt)
        if k == next_row:
            next_row += rec_every
            _record(rec[k // rec_every], ps, fw, t)
        k += 1
    sm.k = k


@jit
def _due(q) -> float:
    """The earliest arrival step of the messages in flight in a queue (inf: none)."""
    due = math.inf
    for j in range(q.shape[0]):
        if q[j, 0] >= 0 and q[j, 0] < due:
            due = q[j, 0]
    return due


@jit
def _post(q, arrival: float, tag: float, msg, n: int) -> float:
    """Put a message (tag, msg[:n]) in flight until step ``arrival``; returns ``arrival``."""
    row = _slot(q)
    row[0] = arrival
    row[1] = tag
    for c in range(n):
        row[2 + c] = msg[c]
    return arrival


@jit
def _slot(q):
    """A free row of a queue (the oldest is overwritten if all are in flight)."""
    best = 0
    for j in range(q.shape[0]):
        if q[j, 0] < 0:
            return q[j]
        if q[j, 0] < q[best, 0]:
            best = j
    return q[best]


@jit
def _faults(ps, fw, ms, lc, ld, sm, t: float) -> None:
    """The trial's fault: its onset (arena.stages.fault_due), and its end after ``duration``."""
    if sm.fault_kind == NO_FAULT:
        return
    if not sm.fault_on and math.isnan(sm.t_onset):
        if fault_due(sm.trigger, sm.trigger_value, sm.not_before, t, ps.pos[0]):
            sm.fault_on = True
            sm.t_onset = t
            for j in range(3):
                sm.onset_pos[j] = ps.pos[j]
            sm.onset_speed = math.sqrt(ps.vel[0] ** 2 + ps.vel[1] ** 2 + ps.vel[2] ** 2)
            if sm.corrupt_theta != 0.0 or sm.corrupt_vx != 0.0:
                # a bad estimate at onset: drop updates still in flight, which would repair it
                # before the entry gate looks at it
                fw.theta_hat += sm.corrupt_theta
                fw.v_hat[0] += sm.corrupt_vx
                for j in range(QUEUE):
                    sm.q_upd[j, 0] = -1.0
            _set_fault(ms, lc, ld, sm.fault_kind, True)
    elif sm.fault_on and t - sm.t_onset >= sm.duration:
        sm.fault_on = False
        _set_fault(ms, lc, ld, sm.fault_kind, False)


@jit
def _set_fault(ms, lc, ld, kind: int, on: bool) -> None:
    if kind == MOCAP_OUTAGE:
        ms.outage = on
    elif kind == OCCLUSION:
        ms.visible = not on
    elif kind == COMMAND_LOSS:
        lc.down = on
    elif kind == DATA_LOSS:
        ld.down = on


@jit
def _observe(ps, fw, sm, before: int, dt: float) -> None:
    """After the onset, every step: what the trial's metrics need of the exact state
    (arena.campaign.metrics)."""
    sm.phase_time[fw.phase] += dt
    dx = ps.pos[0] - sm.onset_pos[0]
    dy = ps.pos[1] - sm.onset_pos[1]
    sm.max_drift = max(sm.max_drift, math.sqrt(dx * dx + dy * dy))
    landing = fw.phase == CRASH_LANDING or fw.phase == SOFT_LANDING
    if before == EMERGENCY_HOVER and landing and not ps.impacted:
        sm.speed_after_hover = math.sqrt(ps.vel[0] ** 2 + ps.vel[1] ** 2 + ps.vel[2] ** 2)


@jit
def _record(r, ps, fw, t: float) -> None:
    r[Rec.t] = t
    r[Rec.x] = ps.pos[0]
    r[Rec.y] = ps.pos[1]
    r[Rec.z] = ps.pos[2]
    r[Rec.vx] = ps.vel[0]
    r[Rec.vy] = ps.vel[1]
    r[Rec.vz] = ps.vel[2]
    r[Rec.phase] = fw.phase
    r[Rec.x_hat] = fw.pos_hat[0]
    r[Rec.y_hat] = fw.pos_hat[1]
    r[Rec.z_hat] = fw.pos_hat[2]
    c, s = math.cos(fw.psi_hat), math.sin(fw.psi_hat)
    r[Rec.vx_hat] = c * fw.v_hat[0] - s * fw.v_hat[1]
    r[Rec.vy_hat] = s * fw.v_hat[0] + c * fw.v_hat[1]
    r[Rec.vz_hat] = fw.v_hat[2]
    r[Rec.psi], r[Rec.theta], r[Rec.phi] = quat_to_euler(
        ps.quat[0], ps.quat[1], ps.quat[2], ps.quat[3]
    )
    r[Rec.theta_hat] = fw.theta_hat
    r[Rec.phi_hat] = fw.phi_hat
    r[Rec.psi_hat] = fw.psi_hat
